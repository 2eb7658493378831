"""Seed 002's Tables II and III: tip RMSE per axis, mean ± std over a pattern's repeats.

The paper runs patterns 1 and 2 three times each and reports, per pattern, the mean and the
standard deviation over the repeats of ``RMSE_x, RMSE_y, RMSE_z`` (mm) and of eq. (2)'s
normalized ``RMSE_i [%]`` (Table II); the babbling pattern once. Its generalization test
(Table III) repeats them with a new set of strips, keeping the calibration curves.

Here (``softlab pattern-errors``):

* the **repeats** of a session of ``isupport-pattern1``/``-pattern2`` are cut from its
  ``pattern`` phase and the protocol's own schedule (stored in the session's parameters): repeat
  k spans its steps' holds; a babbling session is one window;
* the estimate is the ``cc`` estimator's tip on the calibrated strip lengths, then the paper's
  **output filter** (step 3 of its pipeline: a 50th-order FIR low-pass at 0.01 normalized
  cut-off, i.e. **0.5 Hz** at 100 Hz; :func:`output_filter`, zero phase like MATLAB's filtfilt);
* the **calibration**: each session's own (the ``calibration`` group ``softlab calibrate``
  writes into it) for Table II, or one given calibration for every session — calibrate on one
  set of patterns (or strips), test on another: Table III.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from softlab.errors import BadInput
from softlab.numerics import metrics

OUTPUT_FILTER_HZ = 0.5
OUTPUT_FILTER_TAPS = 51  # "a 50th order low-pass filter"


def output_filter(values, rate_hz: float, cutoff_hz: float = OUTPUT_FILTER_HZ,
                  numtaps: int = OUTPUT_FILTER_TAPS) -> np.ndarray:
    """Zero-phase FIR low-pass of estimates along time (axis 0), as the paper's step 3.

    values : ndarray, shape (n, ...)   estimates over time (NaN bridged, kept NaN)
    rate_hz : sample rate; cutoff_hz : cut-off (0.5 Hz: 0.01 of the Nyquist rate at 100 Hz)
    returns : ndarray like ``values``; unchanged when too short for the filter
    """
    from softlab.numerics.calibration import zero_phase_lowpass

    cutoff = cutoff_hz / (0.5 * rate_hz)
    if not 0 < cutoff < 1:
        raise BadInput(f"output filter: {cutoff_hz:g} Hz must be above 0 and below half the "
                       f"sample rate ({0.5 * rate_hz:g} Hz)")
    values = np.asarray(values, dtype=float)
    flat = values.reshape(len(values), -1)
    out = np.column_stack([zero_phase_lowpass(flat[:, k], numtaps, cutoff)
                           for k in range(flat.shape[1])]) if flat.size else flat.copy()
    return out.reshape(values.shape)


def filter_estimate(est, rate_hz: float, cutoff_hz: float = OUTPUT_FILTER_HZ,
                    numtaps: int = OUTPUT_FILTER_TAPS):
    """The same Estimate with its tip and points low-passed by :func:`output_filter`."""
    est.tip = output_filter(est.tip, rate_hz, cutoff_hz, numtaps)
    if est.points is not None:
        est.points = output_filter(est.points, rate_hz, cutoff_hz, numtaps)
    est.source = (est.source + f"; output low-passed at {cutoff_hz:g} Hz "
                  f"({numtaps - 1}th-order FIR, zero phase)").lstrip("; ")
    return est


def filtered_estimator(func, times, cutoff_hz: float = OUTPUT_FILTER_HZ,
                       numtaps: int = OUTPUT_FILTER_TAPS):
    """An estimator whose output is low-passed (``softlab estimate --output-filter-hz``).

    ``times`` (n,) s: the recording's sample times, for the rate. Call it on whole recordings:
    a zero-phase filter of a block sees only that block.
    """
    if not (cutoff_hz > 0 and math.isfinite(cutoff_hz)):
        raise BadInput(f"--output-filter-hz must be more than 0, got {cutoff_hz:g}")
    rate = sample_rate(times)

    def run(rig, samples, calibration=None):
        return filter_estimate(func(rig, samples, calibration), rate, cutoff_hz, numtaps)

    return run


def sample_rate(t) -> float:
    dt = np.diff(np.asarray(t, dtype=float))
    dt = dt[np.isfinite(dt) & (dt > 0)]
    if not dt.size:
        raise BadInput("cannot tell the sample rate: fewer than two increasing sample times")
    return float(1.0 / np.median(dt))


def repeat_windows(events, params: dict[str, Any]) -> list[tuple[float, float]]:
    """(start_s, stop_s) of each repeat of an I-Support pattern session (one for babbling)."""
    from softlab.protocols import calibrate as pc

    phases = [(t, info) for t, kind, info in events if kind == "phase"]
    starts = [t for t, info in phases if info.get("name") == "pattern"]
    if not starts:
        raise BadInput("the session has no 'pattern' phase: record it with softlab calibrate "
                       "-p isupport-pattern1 (or -pattern2, -babbling)")
    start = starts[0]
    later = [t for t, _ in phases if t > start]
    end = min(later) if later else math.inf
    name = str(params.get("protocol", ""))
    if name not in ("isupport-pattern1", "isupport-pattern2"):
        return [(start, end)]
    full = {k: v.default for k, v in pc.PROTOCOLS[name].params.items()}
    full.update({k: v for k, v in params.items() if k in full})
    steps = pc.isupport_schedule(name, full)
    repeats = int(full["repeats"])
    per = len(steps) // repeats
    holds = np.array([hold for _, hold in steps])
    edges = start + np.r_[0.0, np.cumsum(holds)]
    return [(float(edges[k * per]), float(edges[(k + 1) * per])) for k in range(repeats)]


@dataclass
class SessionErrors:
    """One session's tip errors per repeat: arrays (K, 3), SI (m) and percent."""

    path: Path
    pattern: str
    calibration: str
    rmse_m: np.ndarray
    nrmse_percent: np.ndarray
    windows: list[tuple[float, float]]
    filter_hz: float | None

    def mean_std(self) -> dict[str, Any]:
        """Mean and (population, as over 3 repeats) std over the repeats."""
        return {"rmse_m": {"mean": self.rmse_m.mean(axis=0).tolist(),
                           "std": self.rmse_m.std(axis=0).tolist()},
                "nrmse_percent": {"mean": self.nrmse_percent.mean(axis=0).tolist(),
                                  "std": self.nrmse_percent.std(axis=0).tolist()}}

    def to_json(self) -> dict[str, Any]:
        return {"session": str(self.path), "pattern": self.pattern,
                "calibration": self.calibration, "repeats": len(self.windows),
                "windows_s": [list(w) for w in self.windows], "output_filter_hz": self.filter_hz,
                "per_repeat": {"rmse_m": self.rmse_m.tolist(),
                               "nrmse_percent": self.nrmse_percent.tolist()},
                **self.mean_std()}


def session_errors(path: str | os.PathLike, calibration: str | os.PathLike | None = None,
                   filter_hz: float | None = OUTPUT_FILTER_HZ, model: str = "cc"
                   ) -> SessionErrors:
    """Tip RMSE per axis and eq. (2)'s % per repeat of one I-Support session."""
    from softlab.estimators import get
    from softlab.formats.calibration import load_calibration
    from softlab.store import SessionReader

    path = Path(path)
    with SessionReader(path) as reader:
        rig = reader.rig()
        params = reader.json_attr("protocol_params", {}) or {}
        events = reader.events()
        if not {"tip_x", "tip_y", "tip_z"} <= set(reader.channel_names("truth")):
            raise BadInput(f"'{path}' has no tracked tip (truth tip_x, tip_y, tip_z)")
        n = min(reader.stream_length("samples"), reader.stream_length("truth"))
        samples = reader.stream("samples", stop=n)
        truth = reader.stream("truth", ["tip_x", "tip_y", "tip_z"], stop=n)
    source = calibration if calibration is not None else path
    cal = load_calibration(source)
    cal.check_rig(rig)
    est = get(model)(rig, samples, cal)
    if filter_hz:
        est = filter_estimate(est, sample_rate(samples["t"]), filter_hz)
    true = np.column_stack([truth[f"tip_{a}"] for a in "xyz"])
    windows = repeat_windows(events, params)
    t = samples["t"]
    rmse, pct = [], []
    for lo, hi in windows:
        sel = (t >= lo) & (t < hi)
        if not sel.any():
            raise BadInput(f"'{path}': no samples in the repeat {lo:g}-{hi:g} s")
        rmse.append(metrics.rmse_per_axis(est.tip[sel], true[sel]))
        pct.append(metrics.normalized_rmse_percent(est.tip[sel], true[sel]))
    return SessionErrors(path, str(params.get("protocol", "")), str(source), np.array(rmse),
                         np.array(pct), windows, filter_hz or None)


def table(rows: list[SessionErrors], title: str):
    """Tables II / III's form: per session, mean (± std) of RMSE_x,y,z in mm and in %."""
    from rich.table import Table

    t = Table(title=title)
    t.add_column("session", style="bold")
    t.add_column("repeats", justify="right")
    for head in ("RMSE_x mm", "RMSE_y mm", "RMSE_z mm", "RMSE_x %", "RMSE_y %", "RMSE_z %"):
        t.add_column(head, justify="right")

    def cell(mean, std, scale, many):
        if not np.isfinite(mean):
            return "—"
        return f"{mean * scale:.1f} (±{std * scale:.1f})" if many else f"{mean * scale:.1f}"

    for r in rows:
        many = len(r.windows) > 1
        m, s = r.rmse_m.mean(0), r.rmse_m.std(0)
        pm, ps = r.nrmse_percent.mean(0), r.nrmse_percent.std(0)
        label = r.pattern.removeprefix("isupport-") or r.path.name
        t.add_row(f"{label} ({r.path.name})", str(len(r.windows)),
                  *(cell(m[k], s[k], 1e3, many) for k in range(3)),
                  *(cell(pm[k], ps[k], 1.0, many) for k in range(3)))
    return t




# --- the generalization protocol ----------------------------------------------------------
GENERALIZATION = "isupport-generalization"
_GEN_KEYS = {"protocol", "rig", "title", "description", "calibrate_on", "test_on",
             "output_filter_hz", "overrides"}


@dataclass
class GeneralizationSpec:
    calibrate_on: str
    test_on: list[str]
    output_filter_hz: float | None = OUTPUT_FILTER_HZ
    overrides: dict[str, dict[str, Any]] | None = None
    source: str = ""


def load_generalization(path: str | os.PathLike) -> GeneralizationSpec:
    """Read ``protocols/isupport-generalization.toml``; one-line errors name the key."""
    from softlab.protocols import calibrate as pc
    from softlab.protocols.files import read

    path, data = read(path)
    where = str(path)
    if data.get("protocol") != GENERALIZATION:
        raise BadInput(f"{where}: not a {GENERALIZATION} protocol (protocol = "
                       f"{data.get('protocol')!r})")
    unknown = sorted(set(data) - _GEN_KEYS)
    if unknown:
        raise BadInput(f"{where}: unknown key '{unknown[0]}'")
    patterns = [data.get("calibrate_on"), *(data.get("test_on") or [])]
    if not data.get("test_on") or not isinstance(data["test_on"], list):
        raise BadInput(f"{where}: 'test_on' must list the patterns to test on")
    for name in patterns:
        if name not in ("isupport-pattern1", "isupport-pattern2", "isupport-babbling"):
            raise BadInput(f"{where}: '{name}' is not an I-Support pattern (isupport-pattern1, "
                           "isupport-pattern2, isupport-babbling)")
    overrides = data.get("overrides") or {}
    for name, table in overrides.items():
        if name not in pc.PROTOCOLS or not isinstance(table, dict):
            raise BadInput(f"{where}: overrides.{name}: not a protocol's parameter table")
    hz = data.get("output_filter_hz", OUTPUT_FILTER_HZ)
    return GeneralizationSpec(str(data["calibrate_on"]), [str(n) for n in data["test_on"]],
                              float(hz) if hz else None, overrides, where)


@dataclass
class GeneralizationReport:
    calibrate_session: Path
    own: list[SessionErrors]        # each test session with its own calibration
    cross: list[SessionErrors]      # with the calibrate_on session's calibration

    def to_json(self) -> dict[str, Any]:
        return {"calibrate_session": str(self.calibrate_session),
                "own_calibration": [r.to_json() for r in self.own],
                "calibrated_on_first": [r.to_json() for r in self.cross]}


def generalize(spec: GeneralizationSpec, device: str, test_device: str | None,
               folder: str | os.PathLike, material: str, force: bool = False,
               overrides: dict[str, dict[str, Any]] | None = None,
               on_session=None) -> GeneralizationReport:
    """Record the calibration pattern and the test patterns, then score both ways."""
    from softlab.device import open_device
    from softlab.protocols import calibrate as pc
    from softlab.store import check_output

    folder = Path(folder)
    if not folder.exists():
        if not folder.parent.exists():
            raise BadInput(f"the folder '{folder.parent}' does not exist")
        folder.mkdir()
    merged = {k: dict(v) for k, v in (spec.overrides or {}).items()}
    for name, table_ in (overrides or {}).items():
        merged.setdefault(name, {}).update(table_)
    runs = [("calibrate", spec.calibrate_on, device)] + [
        (f"test{k + 1}", name, test_device or device) for k, name in enumerate(spec.test_on)]
    paths = [folder / f"{tag}-{name.removeprefix('isupport-')}.h5" for tag, name, _ in runs]
    for path in paths:
        check_output(path, force)
    protocols = [pc.load_protocol(name, merged.get(name)) for _, name, _ in runs]
    for (tag, name, url), path, proto in zip(runs, paths, protocols, strict=True):
        with open_device(url) as dev:
            outcome = pc.run(dev, proto, path, force=force, material=material)
        if outcome.result.exit_status != "ok":
            raise BadInput(f"{name} on {url} did not complete ({outcome.result.reason}); "
                           f"its data are in {path}")
        if outcome.error is not None:
            raise outcome.error
        if on_session is not None:
            on_session(tag, name, path)
    first = paths[0]
    own = [session_errors(p, None, spec.output_filter_hz) for p in paths[1:]]
    cross = [session_errors(p, first, spec.output_filter_hz) for p in paths[1:]]
    return GeneralizationReport(first, own, cross)


__all__ = ["GENERALIZATION", "OUTPUT_FILTER_HZ", "GeneralizationReport", "GeneralizationSpec",
           "SessionErrors", "filter_estimate", "filtered_estimator", "generalize",
           "load_generalization", "output_filter",
           "repeat_windows", "sample_rate", "session_errors", "table"]
