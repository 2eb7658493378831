"""Figures a person looks at: any session over time, a move, calibration hysteresis loops.

* :func:`session_timeseries` (``softlab plot FILE.h5 [CHANNELS]``): channels of any stream group
  over time, one panel per unit and kind, the protocol's phases marked;
* :func:`move_figure` (``softlab move --plot``): the targets, the tip the reached counters give
  (forward model) and the tracked tip, in space (3-D, or the plane of a planar robot) and over
  time;
* :func:`hysteresis_loops`: a stretch-sensor calibration's readings against the reference length,
  one loop per cycle, pulling and releasing marked (Sperling 2018 Fig. 6.1-6.2's data as loops).

Every figure goes through :func:`save_png`: matplotlib's Agg backend (imported lazily, no
display), the text of every title, label, legend and annotation cleaned of ``nan``/``inf``
(:func:`guard_text`; a value that does not exist prints as "—" or says why), and the file written
beside its target and renamed when complete (:func:`softlab.store.atomic_output`). Data are SI;
the figures label lengths in mm and angles in degrees.
"""

from __future__ import annotations

import fnmatch
import math
import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from softlab.errors import BadInput
from softlab.store import SessionReader, atomic_output

#: SI unit -> (factor, unit shown) for the axes a person reads.
DISPLAY_UNITS = {"m": (1e3, "mm"), "rad": (180.0 / math.pi, "°")}
MISSING = "—"
_NONFINITE = re.compile(r"(?<![A-Za-z])[+-]?(nan|inf)(?![A-Za-z])", re.IGNORECASE)


#: One fixed colour per model in every figure (the paper's where it has one: CC green, LVPCC
#: black, truth red); each model its own, never shared, whatever else a figure draws.
MODEL_COLOURS = {"truth": "tab:red", "cc": "tab:green", "lvpcc": "black", "poly": "tab:blue",
                 "continuous": "tab:purple", "discs": "tab:orange", "rod": "tab:brown",
                 "cc-tendon": "tab:green"}
#: For a model not listed: a colour none of the listed ones uses, by its name (not its place).
SPARE_COLOURS = ("tab:pink", "tab:olive", "tab:cyan", "tab:gray")


def model_colour(name: str) -> str:
    """The colour of ``name`` in every figure (stable across figures and runs)."""
    if name in MODEL_COLOURS:
        return MODEL_COLOURS[name]
    return SPARE_COLOURS[sum(name.encode()) % len(SPARE_COLOURS)]


def pyplot():
    """matplotlib.pyplot with the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def value_text(value: Any, fmt: str = "{:.2f}", missing: str = MISSING) -> str:
    """``fmt.format(value)``, or ``missing`` when the value is None, NaN or infinite."""
    if value is None:
        return missing
    try:
        v = float(value)
    except (TypeError, ValueError):
        return missing
    return fmt.format(v) if math.isfinite(v) else missing


def clean_text(text: str) -> str:
    """``text`` with every stand-alone ``nan``/``inf`` (``-inf``, ``NaN``) replaced by "—"."""
    return _NONFINITE.sub(MISSING, text)


def figure_texts(fig) -> list[str]:
    """Every non-empty string drawn in ``fig`` (titles, labels, legends, ticks, annotations)."""
    from matplotlib.text import Text

    return [t.get_text() for t in fig.findobj(Text) if t.get_text()]


def guard_text(fig) -> int:
    """Replace ``nan``/``inf`` in every text of ``fig`` by "—"; returns how many were fixed."""
    from matplotlib.text import Text

    fixed = 0
    for t in fig.findobj(Text):
        text = t.get_text()
        if text and _NONFINITE.search(text):
            t.set_text(clean_text(text))
            fixed += 1
    return fixed


def save_png(fig, path: str | os.PathLike, *, force: bool = False,
             inputs: Iterable[str | os.PathLike] = (), dpi: int = 110) -> Path:
    """Guard the figure's text, write it as PNG and close it: the output rule of every file
    (:func:`softlab.store.atomic_output`: an existing file only with ``force``, never an input
    of the command, a link replaced and never followed, written to the partial file created
    exclusively and renamed into place)."""
    plt = pyplot()
    path = Path(path)
    try:
        guard_text(fig)
        fig.tight_layout()
        with atomic_output(path, force=force, inputs=inputs) as tmp:
            fig.savefig(tmp, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    return path


def check_figures(folder: str | os.PathLike, names: Iterable[str], force: bool) -> None:
    """The output rule for the figures a command will write into ``folder``, checked before
    its work starts (so a run is not lost to a figure refused at its end)."""
    from softlab.store import check_output

    folder = Path(folder)
    if folder.is_dir():
        for name in names:
            check_output(folder / name, force)


def _display(unit: str) -> tuple[float, str]:
    return DISPLAY_UNITS.get(unit, (1.0, unit))


# --- any session over time ------------------------------------------------------------------
def resolve_channels(reader: SessionReader, patterns: Sequence[str]) -> list[tuple[str, str]]:
    """(group, channel) pairs named by ``patterns``.

    A pattern is a channel (``stretch1``: looked up in ``samples``, then ``truth``, then the other
    stream groups), ``GROUP/CHANNEL``, a whole group (``truth``), or a glob of either
    (``stretch*``, ``truth/tip_*``). No pattern: every channel of ``samples`` and ``truth``.
    """
    groups = reader.stream_groups()
    order = sorted(groups, key=lambda g: (g != "samples", g != "truth", groups.index(g)))
    if not patterns:
        found = [(g, c) for g in order if g in ("samples", "truth")
                 for c in reader.channel_names(g)]
        if not found:
            raise BadInput(f"'{reader.path}' has no samples or truth channels to plot")
        return found
    found: list[tuple[str, str]] = []
    for pattern in patterns:
        hits: list[tuple[str, str]] = []
        if pattern in groups:
            hits = [(pattern, c) for c in reader.channel_names(pattern)]
        elif "/" in pattern:
            head, _, tail = pattern.rpartition("/")
            for g in order:
                if fnmatch.fnmatchcase(g, head):
                    hits += [(g, c) for c in reader.channel_names(g)
                             if fnmatch.fnmatchcase(c, tail)]
        else:
            for g in order:
                hits = [(g, c) for c in reader.channel_names(g) if fnmatch.fnmatchcase(c, pattern)]
                if hits:
                    break
        if not hits:
            names = sorted({c for g in groups for c in reader.channel_names(g)})
            raise BadInput(f"'{reader.path}' has no channel '{pattern}' (channels: "
                           f"{', '.join(names[:12])}{', ...' if len(names) > 12 else ''}; "
                           f"groups: {', '.join(groups)})")
        found += [h for h in hits if h not in found]
    return found


def session_timeseries(path: str | os.PathLike, channels: Sequence[str] = (),
                       output: str | os.PathLike | None = None, *, force: bool = False,
                       start_s: float | None = None, stop_s: float | None = None) -> Path:
    """``softlab plot``: the channels over time, one panel per (unit, kind), phases marked.

    path : the session file; channels : patterns (:func:`resolve_channels`); output : PNG
    (default ``RUN-plot.png`` beside the session); start_s, stop_s : time window, s.
    """
    path = Path(path)
    output = Path(output) if output is not None else path.with_name(f"{path.stem}-plot.png")
    with SessionReader(path) as reader:
        picked = resolve_channels(reader, channels)
        panels: dict[tuple[str, str], list[tuple[str, str, np.ndarray, np.ndarray]]] = {}
        for group in dict.fromkeys(g for g, _ in picked):
            names = [c for g, c in picked if g == group]
            data = reader.stream(group, ["t", *names])
            units = reader.units(group)
            t = data["t"]
            keep = np.ones(t.shape, bool)
            if start_s is not None:
                keep &= t >= start_s
            if stop_s is not None:
                keep &= t <= stop_s
            for c in names:
                kind = str(reader.attrs(f"{group}/{c}").get("kind", ""))
                label = c if group == "samples" else f"{group}/{c}"
                panels.setdefault((units.get(c, ""), kind), []).append(
                    (label, units.get(c, ""), t[keep], data[c][keep]))
        phases = [(t, info.get("name", "")) for t, kind, info in reader.events()
                  if kind == "phase"]
        title = (f"{path.name}: {reader.attr('rig_name', '')} · {reader.attr('protocol', '')}"
                 f"{'' if reader.complete else ' · incomplete run'}")
    if not any(len(t) for lines in panels.values() for _, _, t, _ in lines):
        raise BadInput(f"'{path}' has no samples in the time window asked for")
    plt = pyplot()
    n = len(panels)
    fig, axes = plt.subplots(n, 1, figsize=(9, 1.2 + 2.1 * n), sharex=True, squeeze=False)
    for ax, ((unit, kind), lines) in zip(axes[:, 0], panels.items(), strict=True):
        factor, shown = _display(unit)
        for k, (label, _, t, y) in enumerate(lines):
            y = np.asarray(y, dtype=float)
            finite = int(np.isfinite(y).sum())
            ax.plot(t, y * factor, lw=0.9, color=f"C{k % 10}",
                    label=label if finite else f"{label} (no values)")
        ax.set_ylabel(f"{kind or 'value'}" + (f" ({shown})" if shown and shown != "1" else ""),
                      fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right", ncol=max(1, math.ceil(len(lines) / 8)))
        lo, hi = ax.get_xlim()
        for t_phase, _name in phases:
            if lo <= t_phase <= hi:
                ax.axvline(t_phase, color="0.6", lw=0.6, ls=":")
    top = axes[0, 0]
    lo, hi = top.get_xlim()
    shown_phases = [(t, name) for t, name in phases if lo <= t <= hi]
    if len(shown_phases) <= 24:
        for t_phase, name in shown_phases:
            top.annotate(str(name), (t_phase, 1.0), xycoords=("data", "axes fraction"),
                         fontsize=6, rotation=90, va="top", ha="right", color="0.4")
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(title, fontsize=10)
    return save_png(fig, output, force=force, inputs=[path])


# --- a move ---------------------------------------------------------------------------------
def move_figure(path: str | os.PathLike, output: str | os.PathLike, *,
                force: bool = False) -> Path:
    """Targets, reached (the forward model's tip from the reached counters) and tracked tip of
    a ``softlab move`` session: in space and each coordinate over time."""
    path = Path(path)
    with SessionReader(path) as reader:
        if not reader.has_stream("move"):
            raise BadInput(f"'{path}' is not a move session (no 'move' group)")
        rows = reader.stream("move")
        axes_names = [c.removeprefix("target_") for c in reader.channel_names("move")
                      if c.startswith("target_")]
        truth_names = reader.channel_names("truth")
        tip_cols = [f"tip_{a}" for a in axes_names]
        track = (reader.stream("truth", ["t", *tip_cols])
                 if tip_cols and all(c in truth_names for c in tip_cols) else None)
    target = np.stack([rows[f"target_{a}"] for a in axes_names], axis=-1)
    reached = np.stack([rows[f"model_{a}"] for a in axes_names], axis=-1)
    tip = np.stack([rows[f"tip_{a}"] for a in axes_names], axis=-1)
    ok = rows["reached"] > 0.5
    plt = pyplot()
    dims = len(axes_names)
    fig = plt.figure(figsize=(11, 1.2 + 2.0 * max(dims, 2)))
    grid = fig.add_gridspec(dims, 2, width_ratios=[1.1, 1.0])
    space = fig.add_subplot(grid[:, 0], projection="3d" if dims == 3 else None)
    mm = 1e3

    def draw(ax, pts, *style, **kw):
        ax.plot(*(pts[:, k] * mm for k in range(dims)), *style, **kw)

    if track is not None:
        path_pts = np.stack([track[c] for c in tip_cols], axis=-1)
        draw(space, path_pts, "-", color="0.6", lw=0.8, label="tracked tip (all samples)")
    draw(space, target, "x", color="tab:blue", ms=7, label="target")
    draw(space, reached[ok], "o", color="tab:green", ms=4, mfc="none",
         label="reached (model from counters)")
    if (~ok).any():
        draw(space, target[~ok], "s", color="tab:red", ms=9, mfc="none", label="not reached")
    if np.isfinite(tip).any():
        draw(space, tip, "+", color="black", ms=8, label="tracked tip at the point")
    for k, label in enumerate(("x", "y", "z")[:dims]):
        getattr(space, f"set_{label}label")(f"{axes_names[k]} (mm)", fontsize=8)
    if dims == 2:
        space.set_aspect("equal", adjustable="datalim")
        space.grid(alpha=0.3)
    space.legend(fontsize=7, loc="best")
    rmse = None
    errors = np.linalg.norm(tip - target, axis=-1)
    if errors.size and np.isfinite(errors).all():
        rmse = float(np.sqrt(np.mean(errors**2)))
    space.set_title(f"{path.name}: reached {int(ok.sum())}/{len(ok)}, tracking RMSE "
                    f"{value_text(None if rmse is None else rmse * mm, '{:.2f} mm')}",
                    fontsize=9)
    first = None
    for k, name in enumerate(axes_names):
        ax = fig.add_subplot(grid[k, 1], sharex=first)
        first = first or ax
        if track is not None:
            ax.plot(track["t"], track[f"tip_{name}"] * mm, "-", color="0.6", lw=0.8,
                    label="tracked tip")
        ax.step(rows["t"], target[:, k] * mm, "x--", where="pre", color="tab:blue", ms=6,
                lw=0.7, label="target")
        ax.plot(rows["t"], reached[:, k] * mm, "o", color="tab:green", ms=4, mfc="none",
                label="reached (model)")
        ax.set_ylabel(f"{name} (mm)", fontsize=8)
        ax.grid(alpha=0.3)
        if k == 0:
            ax.legend(fontsize=7, loc="best")
    ax.set_xlabel("time (s)")
    return save_png(fig, output, force=force, inputs=[path])


# --- calibration hysteresis ------------------------------------------------------------------
def hysteresis_loops(cal, output: str | os.PathLike, *, force: bool = False) -> Path | None:
    """A calibration's reading against reference length, one loop per cycle and sensor.

    ``cal`` is a :class:`softlab.calibration.Calibration` whose ``points`` hold, per sensor,
    ``resistance_ohm``, ``length_m``, ``cycle`` and ``direction`` (-1 pulling, +1 releasing),
    as the sperling-cycles protocol stores them. Returns None when it has no cycles.
    """
    sensors = [s for s, p in (cal.points or {}).items()
               if {"resistance_ohm", "length_m", "cycle"} <= set(p)]
    if not sensors:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, len(sensors), figsize=(4.2 * len(sensors), 4.2), squeeze=False,
                             sharey=True)
    for ax, s in zip(axes[0], sensors, strict=True):
        p = cal.points[s]
        r = np.asarray(p["resistance_ohm"], float)
        length = np.asarray(p["length_m"], float) * 1e3
        cycle = np.asarray(p["cycle"]).astype(int)
        direction = np.asarray(p.get("direction", np.zeros_like(cycle)))
        used = np.asarray(p.get("used", np.ones_like(cycle))).astype(bool)
        for c in np.unique(cycle):
            sel = cycle == c
            colour = f"C{c % 10}"
            tag = "" if used[sel].all() else " (discarded)"
            ax.plot(length[sel], r[sel], color=colour, lw=1.0, alpha=0.8,
                    ls="-" if used[sel].all() else ":", label=f"cycle {c}{tag}")
            pull = sel & (direction < 0)
            release = sel & (direction > 0)
            ax.plot(length[pull], r[pull], "v", color=colour, ms=4)
            ax.plot(length[release], r[release], "^", color=colour, ms=4, mfc="none")
        ax.set_title(f"{s}: ▼ pulling, △ releasing", fontsize=9)
        ax.set_xlabel("reference length (mm)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0, 0].set_ylabel("resistance (Ω)")
    fig.suptitle("hysteresis loop of each calibration cycle", fontsize=10)
    return save_png(fig, output, force=force)


__all__ = ["clean_text", "figure_texts", "guard_text", "hysteresis_loops", "move_figure",
           "pyplot", "resolve_channels", "save_png", "session_timeseries", "value_text"]
