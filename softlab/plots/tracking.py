"""Sperling 2018: Figs. 6.4-6.5 of a tracked move (``softlab tracking --plot``): the tip's path seen
from above with the targets, and each coordinate over time, from the EM tracker, the stretch
sensors and the counters (:func:`softlab.protocols.tracking.tracking`)."""

from __future__ import annotations

import os
from pathlib import Path

from softlab.errors import BadInput
from softlab.plots.figures import pyplot, save_png, value_text


def figures(result, folder: str | os.PathLike, *, force: bool = False) -> list[Path]:
    """Fig. 6.4 (the path from above) and Fig. 6.5 (x, y, z over time) as PNG."""
    folder = Path(folder)
    if not folder.exists():
        if not folder.parent.exists():
            raise BadInput(f"the folder '{folder.parent}' does not exist")
        folder.mkdir()
    plt = pyplot()
    mm = 1e3
    rmse = result.rmse()
    colours = {"EM tracker": "tab:red", "stretch sensors": "tab:blue", "counters": "tab:green"}
    tips = {"EM tracker": result.truth, "stretch sensors": result.stretch,
            "counters": result.counters}
    fig, ax = plt.subplots(figsize=(6, 6))
    for name, tip in tips.items():
        ax.plot(tip[:, 0] * mm, tip[:, 1] * mm, lw=1.0, color=colours[name], label=name)
    if result.targets is not None:
        ax.plot(result.targets[:, 0] * mm, result.targets[:, 1] * mm, "kx", ms=7,
                label="targets")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    slack = value_text(None if result.slack_fraction is None else 100 * result.slack_fraction,
                       "{:.0f} %")
    ax.set_title(f"tip from above (cf. Sperling 2018 Fig. 6.4)\nRMSE stretch "
                 f"{value_text(rmse['stretch']['total_m'] * mm, '{:.1f} mm')}, counters "
                 f"{value_text(rmse['counters']['total_m'] * mm, '{:.1f} mm')}; a sensor slack "
                 f"in {slack} of samples", fontsize=8)
    written = [save_png(fig, folder / "fig6-4-circle-top.png", force=force,
                        inputs=[result.path])]
    fig, axes = plt.subplots(3, 1, figsize=(8, 6.5), sharex=True)
    for k, ax in enumerate(axes):
        for name, tip in tips.items():
            wide = name == "EM tracker"  # drawn wide underneath: the counters often cover it
            ax.plot(result.t, tip[:, k] * mm, lw=2.6 if wide else 1.0, alpha=0.6 if wide else 1,
                    color=colours[name], label=name)
        ax.set_ylabel(f"tip {'xyz'[k]} (mm)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("tip over time (cf. Sperling 2018 Fig. 6.5)", fontsize=10)
    written.append(save_png(fig, folder / "fig6-5-circle-time.png", force=force,
                            inputs=[result.path]))
    return written


__all__ = ["figures"]
