"""The figures of a calibration (``softlab calibrate --plot``): Sperling 2018 Figs. 6.1-6.2 and the
hysteresis loops for a polynomial calibration, Maselli et al.'s Fig. 4 for the tensile material."""

from __future__ import annotations

import math
from pathlib import Path

#: The files :func:`write_plots` may write (which ones depends on the calibration).
FIGURES = ("calibration-process.png", "calibration-fit.png", "hysteresis-loops.png",
           "load-unload.png", "strip-lengths.png")


def write_plots(directory: Path, cal, rec, *, force: bool = False) -> list[Path]:
    """PNG figures of the calibration (Fig. 6.1 / 6.2 of Sperling 2018; Fig. 4 of Maselli et al.).

    cal : the Calibration; rec : its session's recording
    (:func:`softlab.protocols.calibrate.read_recording`).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from softlab.plots.figures import save_png

    directory.mkdir(parents=True, exist_ok=True)
    files = []
    if cal.kind == "poly":
        fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        for s in cal.sensors:
            axes[0].plot(rec.t, rec.columns[s.sensor], lw=0.6, label=s.sensor)
            if s.reference:
                axes[1].plot(rec.t, rec.columns[s.reference] * 1000, lw=0.8, label=s.reference)
        axes[0].set_ylabel("resistance (Ω)")
        axes[1].set_ylabel("sensor length (mm)")
        axes[1].set_xlabel("time (s)")
        for ax in axes:
            ax.legend(fontsize=7)
        fig.suptitle("calibration process (cf. Sperling 2018 Fig. 6.1)")
        files.append(directory / "calibration-process.png")
        save_png(fig, files[-1], force=force, dpi=120)
        fig, ax = plt.subplots(figsize=(7, 5))
        for s in cal.sensors:
            pts = cal.points.get(s.sensor, {})
            r, length = pts.get("resistance_ohm"), pts.get("length_m")
            if r is None:
                continue
            used = np.asarray(pts.get("used", np.ones(len(r)))).astype(bool)
            line = ax.plot(r[used], length[used] * 1000, "o", ms=3, label=f"{s.sensor}")[0]
            ax.plot(r[~used], length[~used] * 1000, "x", ms=3, color=line.get_color(),
                    alpha=0.5)
            grid = np.linspace(*s.curve.domain, 200)
            ax.plot(grid, s.curve(grid) * 1000, "-", color=line.get_color(),
                    label=f"{s.sensor} fit (R² {s.quality.get('r2', math.nan):.4f})")
        ax.set_xlabel("resistance (Ω)")
        ax.set_ylabel("length (mm)")
        ax.set_title("3rd-order regression of the calibration data (cf. Sperling 2018 Fig. 6.2); "
                     "x: discarded first cycle", fontsize=9)
        ax.legend(fontsize=7)
        files.append(directory / "calibration-fit.png")
        save_png(fig, files[-1], force=force, dpi=120)
        from softlab.plots.figures import hysteresis_loops

        loops = hysteresis_loops(cal, directory / "hysteresis-loops.png", force=force)
        files += [loops] if loops is not None else []
    elif cal.protocol == "electrolycra-load-unload":
        m = cal.extras.get("material", {})
        fig, ax = plt.subplots(figsize=(7, 5))
        grid = np.asarray(m.get("grid_strain", []))
        ax.plot(np.asarray(m.get("load_x_ratio", [])), grid, ".", ms=3, label="load (averaged)")
        ax.plot(np.asarray(m.get("unload_x_ratio", [])), grid, ".", ms=3,
                label="unload (averaged)")
        s = cal.sensors[0]
        for name, curve in (("load fit", s.load), ("unload fit", s.unload)):
            if curve is not None:
                x = np.linspace(*curve.domain, 200)
                ax.plot(x, curve(x), "-", label=name)
        ax.set_xlabel("R / R0")
        ax.set_ylabel("strain")
        ax.set_title("Electrolycra load and unload curves (cf. Maselli et al. Fig. 4, Table I)",
                     fontsize=9)
        ax.legend(fontsize=7)
        files.append(directory / "load-unload.png")
        save_png(fig, files[-1], force=force, dpi=120)
    else:
        res = cal.apply(rec.columns)
        fig, axes = plt.subplots(len(cal.sensors), 1, figsize=(9, 1.6 * len(cal.sensors)),
                                 sharex=True, squeeze=False)
        for ax, s in zip(axes[:, 0], cal.sensors, strict=True):
            if s.reference:
                ax.plot(rec.t, rec.columns[s.reference] * 1000, lw=0.8, label="tracker")
            ax.plot(rec.t, res.lengths[s.sensor] * 1000, lw=0.6, label="calibrated")
            ax.set_ylabel(f"{s.sensor}\n(mm)", fontsize=7)
        axes[0, 0].legend(fontsize=7)
        axes[-1, 0].set_xlabel("time (s)")
        files.append(directory / "strip-lengths.png")
        save_png(fig, files[-1], force=force, dpi=110)
    return files


__all__ = ["FIGURES", "write_plots"]
