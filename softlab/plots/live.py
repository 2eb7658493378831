"""``softlab watch``: the channels of a stream drawn live, one panel per unit (lengths in mm,
angles in degrees), the last seconds of each; in a matplotlib window where there is a display,
else a PNG rewritten in place (written beside it and renamed, so a viewer never reads half)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from softlab.plots.figures import DISPLAY_UNITS


def has_display() -> bool:
    """A window can open: a display is set and matplotlib has an interactive backend for it."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return False
    try:
        import matplotlib

        matplotlib.use("TkAgg", force=True)
        import matplotlib.pyplot  # noqa: F401
    except Exception:  # noqa: BLE001 - no GUI toolkit: draw PNGs instead
        return False
    return True


class LivePlot:
    """Channels (name, unit) over the last ``window_s`` seconds; :meth:`draw` redraws."""

    def __init__(self, channels, title: str, window_s: float, output: Path | None,
                 window: bool = False):
        import matplotlib

        if not window:
            matplotlib.use("Agg", force=True)
        import matplotlib.pyplot as plt

        self.plt = plt
        self.channels = list(channels)
        self.window_s = float(window_s)
        self.output = output
        self.window = window
        units = list(dict.fromkeys(u for _, u in self.channels))
        self.fig, axes = plt.subplots(len(units), 1, figsize=(9, 1.9 * len(units) + 0.8),
                                      sharex=True, squeeze=False, layout="constrained")
        self.axes = dict(zip(units, axes[:, 0], strict=True))
        self.lines = []
        for k, (name, unit) in enumerate(self.channels):
            (line,) = self.axes[unit].plot([], [], lw=0.9, color=f"C{k % 10}", label=name)
            self.lines.append(line)
        for unit, ax in self.axes.items():
            factor, shown = DISPLAY_UNITS.get(unit, (1.0, unit))
            ax.set_ylabel(shown or "value", fontsize=8)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # off the lines
        axes[-1, 0].set_xlabel("time (s)")
        self.fig.suptitle(title, fontsize=10)
        self.draws = 0
        if window:
            plt.ion()
            plt.show(block=False)

    def draw(self, t: np.ndarray, values: np.ndarray) -> None:
        """Redraw with samples ``values`` (n, C) at times ``t`` (s): the last window of each."""
        if len(t):
            keep = t >= t[-1] - self.window_s
            t, values = t[keep], values[keep]
        for k, (line, (_, unit)) in enumerate(zip(self.lines, self.channels, strict=True)):
            factor = DISPLAY_UNITS.get(unit, (1.0, unit))[0]
            line.set_data(t, values[:, k] * factor if len(t) else [])
        for ax in self.axes.values():
            ax.relim()
            ax.autoscale_view()
        if len(t) > 1 and t[-1] > t[0]:
            self.axes[next(iter(self.axes))].set_xlim(max(t[0], t[-1] - self.window_s), t[-1])
        self.draws += 1
        if self.window:
            self.fig.canvas.draw_idle()
            self.fig.canvas.flush_events()
        if self.output is not None:
            tmp = self.output.with_name(self.output.name + ".tmp.png")
            self.fig.savefig(tmp, dpi=90)
            os.replace(tmp, self.output)  # a viewer reloading it never reads half a PNG

    def close(self) -> None:
        self.plt.close(self.fig)


__all__ = ["LivePlot", "has_display"]
