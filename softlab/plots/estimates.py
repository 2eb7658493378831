"""PNG figures of shape estimates (matplotlib, Agg backend: no display needed).

After Sorensen & Killpack: estimate-vs-truth overlays of a few configurations (Fig. 5), the
mean error of each marker (Fig. 7) and the error distribution over every marker and
configuration (Fig. 8).
Rigs that track only the tip get its trajectory, estimated and true, instead of the overlay.
The functions take plain arrays (SI units; the figures label mm) and write one file each;
:func:`write_report_plots` draws all three from an ``EstimateReport``
(:mod:`softlab.protocols.estimate`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from softlab.errors import BadInput
from softlab.numerics.configurations import ConfigurationReport, pick_configurations
from softlab.plots.figures import MODEL_COLOURS, model_colour, pyplot, save_png

#: Line colours per model: the same in every figure (:data:`softlab.plots.figures.MODEL_COLOURS`).
COLOURS = MODEL_COLOURS


#: The files :func:`write_report_plots` may write (which ones depends on the report).
REPORT_FIGURES = ("overlay.png", "tip_trajectory.png", "error_per_marker.png",
                  "error_histogram.png", "configuration_boxplots.png")


def _colour(name: str, k: int = 0) -> str:
    return model_colour(name)


def overlay(path, truth, estimates, titles=None, planar=True, *, force=False):
    """Estimated centre lines against the tracked markers, one panel per configuration.

    Parameters
    ----------
    path : str or Path
        PNG file to write.
    truth : ndarray, shape (K, M, 3), metres
        True marker positions of K configurations (or samples).
    estimates : {model: ndarray (K, M, 3)}, metres
        The models' points at the same markers.
    titles : list of K str, optional
    planar : bool
        Draw (y, x) of a planar rig (the joint upright, as Sorensen & Killpack's Fig. 5); otherwise
        (x, z), the spatial rigs' bending plane seen from the side.
    """
    plt = pyplot()
    k = len(truth)
    cols = min(k, 3)
    rows = int(np.ceil(k / max(cols, 1)))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.6 * rows), squeeze=False)
    a, b = (1, 0) if planar else (0, 2)

    def line(points):
        base = np.zeros((1, 3))
        p = np.concatenate([base, points], axis=0) * 1e3
        return p[:, a], p[:, b]

    for i, ax in enumerate(axes.flat):
        if i >= k:
            ax.axis("off")
            continue
        for j, (name, pts) in enumerate(estimates.items()):
            ax.plot(*line(pts[i]), "-", color=_colour(name, j), lw=1.5, label=name)
        ax.plot(*line(truth[i]), "o", color=COLOURS["truth"], ms=3.5, label="truth")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(titles[i] if titles else f"{i}", fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=7, loc="best")
    fig.supxlabel("y (mm)" if planar else "x (mm)", fontsize=9)
    fig.supylabel("x (mm)" if planar else "z (mm)", fontsize=9)
    save_png(fig, path, force=force, dpi=110)


def trajectory(path, times, truth, estimates, note: str = "", *, force=False):
    """Tip coordinates over time, estimated and true (rigs that track only the tip).

    truth : ndarray (n, 3) m; estimates : {model: ndarray (n, 3)} m; times : ndarray (n,) s.
    """
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    for k, ax in enumerate(axes):
        ax.plot(times, truth[:, k] * 1e3, color=COLOURS["truth"], lw=2, label="truth")
        for j, (name, tip) in enumerate(estimates.items()):
            ax.plot(times, tip[:, k] * 1e3, color=_colour(name, j), lw=1, label=name)
        ax.set_ylabel(f"tip {'xyz'[k]} (mm)", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("t (s)")
    if note:
        axes[0].set_title(note, fontsize=8, color="tab:red")
    save_png(fig, path, force=force, dpi=110)


def error_per_marker(path, errors, names, note: str = "", *, force=False):
    """Mean error of each marker per model (Sorensen & Killpack Fig. 7).

    errors : {model: ndarray (M,)} metres; names : M marker names.
    """
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    x = np.arange(len(names))
    if len(names) == 1:  # a rig that tracks only the tip: one bar per model, from zero
        models = list(errors)
        heights = [float(np.asarray(errors[m]).reshape(-1)[0]) * 1e3 for m in models]
        ax.bar(np.arange(len(models)), heights, color=[model_colour(m) for m in models],
               width=0.6)
        ax.set_xticks(np.arange(len(models)), models, fontsize=8)
        ax.set_xlabel(f"model (the only tracked point: {names[0]})")
        ax.set_ylabel("mean error (mm)")
        ax.set_ylim(0, max([h for h in heights if np.isfinite(h)], default=1.0) * 1.15)
        ax.grid(alpha=0.3, axis="y")
    else:
        for j, (name, values) in enumerate(errors.items()):
            ax.plot(x, np.asarray(values) * 1e3, "o-", color=_colour(name, j), label=name)
        ax.set_xticks(x, [str(n).removeprefix("marker") for n in names], fontsize=8)
        ax.set_xlabel("marker (proximal to distal)")
        ax.set_ylabel("mean error (mm)")
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    if note:
        ax.set_title(note, fontsize=8, color="tab:red")
    save_png(fig, path, force=force, dpi=110)


def error_histogram(path, errors, bins=40, note: str = "", *, force=False):
    """Distribution of the errors of every marker and sample per model (Sorensen & Killpack Fig. 8).

    errors : {model: ndarray, any shape} metres (non-finite values ignored).
    """
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    finite = {k: np.asarray(v, float).reshape(-1) for k, v in errors.items()}
    finite = {k: v[np.isfinite(v)] * 1e3 for k, v in finite.items()}
    top = max((np.percentile(v, 99.5) for v in finite.values() if v.size), default=1.0)
    edges = np.linspace(0.0, max(top, 1e-3), bins + 1)
    for j, (name, values) in enumerate(finite.items()):
        if values.size:
            ax.hist(np.clip(values, 0, edges[-1]), bins=edges, histtype="step", lw=1.5,
                    color=_colour(name, j),
                    label=f"{name}: mean {values.mean():.2f}, median {np.median(values):.2f}")
    ax.set_xlabel("error (mm)")
    ax.set_ylabel("count")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if note:
        ax.set_title(note, fontsize=8, color="tab:red")
    save_png(fig, path, force=force, dpi=110)


def flagged_note(results, most: float = 0.5) -> str:
    """A title line for figures built mostly on flagged samples ('' when none is): the models
    whose flagged share is over ``most``, with the share."""
    parts = []
    for r in results:
        n = r.metrics.get("samples") or 0
        flagged = n - r.metrics.get("flags", {}).get("nominal", n)
        if n and flagged > most * n:
            parts.append(f"{r.model} {100.0 * flagged / n:.0f} %")
    return (f"mostly flagged samples ({', '.join(parts)} flagged): not a sound result"
            if parts else "")


def write_report_plots(report, folder: Path, panels: int = 6, *, configuration_errors=None,
                       force: bool = False) -> list[Path]:
    """The three figures of an estimate report into ``folder``; returns their paths.

    ``configuration_errors(path, models, calibration=...)``: the per-configuration errors of a
    configurations session (:func:`softlab.protocols.estimate.configuration_errors`), drawn as
    Sorensen & Killpack's Fig. 6 box plots when the report holds configurations.
    """
    folder = Path(folder)
    done = [r for r in report.results if r.skipped is None and r.errors is not None]
    if not report.has_truth or not done:
        raise BadInput(f"'{report.input}' has no ground truth to plot the estimates against")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInput(f"cannot create the plot folder '{folder}': {exc}") from None
    written = []
    names = report.point_names
    same = [r for r in done if r.point_names == names]
    if len(names) > 1:
        if report.configurations:
            count = report.configurations
            pick = np.unique(np.linspace(0, count - 1, min(panels, count)).round().astype(int))
            truth = report.truth_window_points[pick]
            ests = {r.model: r.window_points[pick] for r in same}
            titles = [f"configuration {k}" for k in pick]
        else:
            truth = report.truth_picked_points
            ests = {r.model: r.picked_points for r in same}
            titles = [f"sample {k}" for k in report.picks]
        path = folder / "overlay.png"
        overlay(path, truth, ests, titles, planar=report.planar, force=force)
        written.append(path)
    elif report.truth_tip is not None:
        path = folder / "tip_trajectory.png"
        trajectory(path, report.times - report.times[0], report.truth_tip,
                   {r.model: r.tip for r in done}, note=flagged_note(done), force=force)
        written.append(path)
    evaluate = report.evaluate
    per_marker = {}
    for r in same:
        e = r.errors[evaluate]
        ok = np.isfinite(e)
        per_marker[r.model] = np.where(ok, e, 0).sum(0) / np.maximum(ok.sum(0), 1)
    note = flagged_note(done)
    path = folder / "error_per_marker.png"
    error_per_marker(path, per_marker, names, note=note, force=force)
    written.append(path)
    path = folder / "error_histogram.png"
    error_histogram(path, {r.model: r.errors[evaluate] for r in done}, note=note, force=force)
    written.append(path)
    if report.configurations and len(names) > 1 and configuration_errors is not None:
        # Sorensen & Killpack Fig. 6, both metrics
        errors = configuration_errors(report.input, [r.model for r in same],
                                      calibration=report.calibration)
        written.append(boxplots(errors, folder / "configuration_boxplots.png", force=force))
    return written


def boxplots(report: ConfigurationReport, output: str | os.PathLike, *, shown: int = 28,
             force: bool = False) -> Path:
    """Sorensen & Killpack Fig. 6: per configuration, a box per model of its markers' errors.

    Top: marker-to-curve (the paper's Fig. 6 metric); bottom: point-to-point. Boxes: 25th-75th
    percentile (black), median (cyan), whiskers within 1.5 IQR, outliers as points.
    """
    plt = pyplot()
    pick = pick_configurations(report.configurations, shown)
    k = len(report.models)
    width = 0.8 / k
    fig, axes = plt.subplots(2, 1, figsize=(min(16.0, max(8.0, 0.3 * len(pick) * k + 2)), 7),
                             sharex=True)
    for ax, metric, title in ((axes[0], "curve", "distance from each marker to the estimated "
                               "centre line (Sorensen & Killpack Fig. 6)"),
                              (axes[1], "point", "point-to-point error of each marker")):
        for j, m in enumerate(report.models):
            errors = getattr(m, metric)[pick] * 1e3
            data = [row[np.isfinite(row)] for row in errors]
            pos = np.arange(len(pick)) + (j - (k - 1) / 2) * width
            colour = model_colour(m.model)
            ax.boxplot(data, positions=pos, widths=width * 0.85, whis=1.5, manage_ticks=False,
                       boxprops={"color": colour}, whiskerprops={"color": colour},
                       capprops={"color": colour}, medianprops={"color": "c", "lw": 1.6},
                       flierprops={"marker": ".", "markersize": 3,
                                   "markeredgecolor": colour})
            ax.plot([], [], color=colour, label=m.model)
        ax.set_ylabel("error (mm)")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=8, loc="upper right")
    axes[1].set_xticks(np.arange(len(pick)), [str(int(c)) for c in pick], fontsize=7)
    axes[1].set_xlabel("configuration")
    fig.suptitle(f"{report.input.name}: {len(pick)} of {report.configurations} configurations, "
                 "window-averaged estimates", fontsize=10)
    return save_png(fig, output, force=force, inputs=[report.input])


__all__ = ["REPORT_FIGURES", "boxplots", "error_histogram", "error_per_marker", "flagged_note",
           "overlay",
           "trajectory", "write_report_plots"]
