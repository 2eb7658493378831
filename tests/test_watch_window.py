"""``softlab watch --window``: the window path of the live plot, driven on matplotlib's Agg
canvas (no display here): the same figure is drawn into the window's canvas, the last seconds of
each channel in display units, and nothing is written when no PNG is asked for."""

from __future__ import annotations

import numpy as np
import pytest

from .conftest import assert_one_line_error


def test_the_window_path_draws_the_last_seconds_in_display_units(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    from softlab.plots.live import LivePlot

    shown = []
    monkeypatch.setattr(plt, "show", lambda block=True: shown.append(block))
    monkeypatch.chdir(tmp_path)
    plot = LivePlot([("length", "m"), ("angle", "rad"), ("pressure", "Pa")], "live", 2.0,
                    output=None, window=True)
    try:
        assert shown == [False]  # a window that does not block the stream
        assert plt.isinteractive()
        t = np.arange(0.0, 5.0, 0.01)
        values = np.column_stack([0.1 + 0.01 * t, np.full_like(t, np.pi / 2), 1e3 * t])
        plot.draw(t, values)
        keep = t >= t[-1] - 2.0  # the last 2 s
        x, y = plot.lines[0].get_data()
        np.testing.assert_array_equal(x, t[keep])
        np.testing.assert_allclose(y, 1e3 * values[keep, 0])  # m -> mm
        np.testing.assert_allclose(plot.lines[1].get_data()[1], 90.0)  # rad -> degrees
        np.testing.assert_allclose(plot.lines[2].get_data()[1], values[keep, 2])  # Pa as is
        assert [ax.get_ylabel() for ax in plot.axes.values()] == ["mm", "°", "Pa"]
        assert plot.axes["m"].get_xlim() == pytest.approx((t[-1] - 2.0, t[-1]))
        assert plot.draws == 1
    finally:
        plot.close()
        plt.ioff()
    assert list(tmp_path.iterdir()) == []  # a window only: no PNG written


def test_window_without_a_display_is_one_line(cli, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert_one_line_error(cli("watch", "sim://sperling-arm?clock=virtual", "--window"), 2,
                          "no display")
