"""The growing-robot paper's figures of a static-steering fit: Fig. 3 (tip paths, L(theta),
c(theta) per length, lengths in mm) and Fig. 4 (the steering motor's angle P against the tip
angle)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from softlab.errors import BadInput
from softlab.models import continuous
from softlab.numerics.growing_fit import SteeringFit
from softlab.plots.figures import pyplot, save_png

# --- figures ------------------------------------------------------------------------------
MM = 1e3  # the figures draw lengths in mm (docs/growing.md); files and fits stay in m


def write_figures(result: SteeringFit, folder: str | os.PathLike, *, force: bool = False,
                  inputs=()) -> list[Path]:
    """Fig. 3 (tip paths, L(theta), c(theta) per length) and Fig. 4 (P vs theta) as PNG."""
    folder = Path(folder)
    if not folder.exists():
        if not folder.parent.exists():
            raise BadInput(f"the folder '{folder.parent}' does not exist")
        folder.mkdir()
    plt = pyplot()
    groups = result.groups
    cols = len(groups)
    fig, axes = plt.subplots(3, cols, figsize=(3.4 * cols, 9.6), squeeze=False)
    for j, g in enumerate(groups):
        best = g.best
        ax = axes[0, j]
        # The paper's frame: the straight robot hangs down to (0, -L0): (x_fig, y_fig) = (y, -x).
        ax.plot(g.xy[:, 1] * MM, -g.xy[:, 0] * MM, "o", color="tab:red", ms=4,
                label="measured")
        grid = np.linspace(0, float(g.theta.max()), 60)
        for n, f in g.fits.items():
            lengths = f.length0 - f.K * grid
            tip = continuous.tip(n, continuous.sharpness(n, grid, lengths), lengths)
            ax.plot(tip[:, 1] * MM, -tip[:, 0] * MM, "-", lw=2.0 if n == best else 0.8,
                    color=f"C{n - 1}", label=f"n = {n} ({f.percent:.2f} %)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"L0 = {g.length0_measured * MM:.0f} mm (best n = {best})", fontsize=9)
        ax.set_xlabel("x (mm)", fontsize=8)
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
        f = g.fits[best]
        unit = continuous.tip(best, continuous.sharpness(best, g.theta, 1.0), 1.0)[:, :2]
        implied = np.linalg.norm(g.xy, axis=1) / np.linalg.norm(unit, axis=1)
        ax = axes[1, j]
        ax.plot(np.degrees(g.theta), implied * MM, "o", color="tab:red", ms=4,
                label="|tip| / |unit tip|")
        ax.plot(np.degrees(grid), (f.length0 - f.K * grid) * MM, "-", color="k",
                label=f"L0 - K θ, K = {f.K * 1e3:.1f} mm/rad")
        ax.set_xlabel("tip angle θ (°)", fontsize=8)
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
        ax = axes[2, j]
        c = g.sharpness(best)
        ax.plot(np.degrees(g.theta), c, "o", color="tab:red", ms=4, label="c per pose")
        if len(g.theta) > 1:
            slope, icpt = np.polyfit(g.theta, c, 1)
            ax.plot(np.degrees(grid), slope * grid + icpt, "-", color="k",
                    label=f"linear: {slope:.3g} θ + {icpt:.3g}")
        ax.set_xlabel("tip angle θ (°)", fontsize=8)
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("y (mm), the paper's frame", fontsize=8)
    axes[1, 0].set_ylabel("body length L (mm)", fontsize=8)
    axes[2, 0].set_ylabel("sharpness c (rad/m^n), best n", fontsize=8)
    fig.suptitle("growing-robot paper, Fig. 3: tip positions, L(θ) and c(θ) per length",
                 fontsize=10)
    written = [save_png(fig, folder / "fig3-steering-fit.png", force=force, inputs=inputs)]
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    p = result.pull_coefficients
    for k, g in enumerate(groups):
        ax.plot(np.degrees(g.theta), g.pull, "o", ms=4, color=f"C{k}",
                label=f"L0 = {g.length0_measured:.3f} m")
        grid = np.linspace(0, float(g.theta.max()), 30)
        L0 = g.length0_measured
        ax.plot(np.degrees(grid), (p["a"] * L0**2 + p["b"] * L0 + p["g"]) * grid, "-",
                color=f"C{k}", lw=1)
    ax.set_xlabel("tip angle θ (°)")
    ax.set_ylabel("steering motor angle P (rad)")
    ax.set_title(f"eq. (4): P = ({p['a']:.3f} L0² + {p['b']:.3f} L0 + {p['g']:.3f}) θ, "
                 f"RMS {result.pull_rms_rad:.3f} rad", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    written.append(save_png(fig, folder / "fig4-cable-pull.png", force=force, inputs=inputs))
    return written


__all__ = ["write_figures"]
