"""Figures: ``softlab plot`` of any session, ``move --plot``, calibration hysteresis loops, and
no "nan" in any figure's text. Each saved figure is intercepted (its lines and texts recorded)
so the tests check what is drawn against the stored data, not only that a PNG exists."""

from __future__ import annotations

import math
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from softlab.plots.figures import clean_text, figure_texts, guard_text, hysteresis_loops, pyplot

from .conftest import REPLAYS, assert_one_line_error

PULL = REPLAYS / "sperling-arm-pull.h5"
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def drawn(monkeypatch):
    """Every figure saved during the test: {"texts": [...], "lines": {label: (x, y)}}."""
    pyplot()
    from matplotlib.figure import Figure

    saved = []
    original = Figure.savefig

    def spy(self, *args, **kwargs):
        lines = {}
        for ax in self.axes:
            for line in ax.get_lines():
                if line.get_label().startswith("_"):
                    continue  # unlabelled guides (phase markers)
                lines.setdefault(line.get_label(), []).append(
                    (np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float)))
        saved.append({"texts": figure_texts(self), "lines": lines,
                      "titles": [ax.get_title() for ax in self.axes]})
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", spy)
    return saved


def _no_nan(figure):
    for text in figure["texts"]:
        assert not any(w in text.lower().replace("-", " ").split() for w in ("nan", "inf")), text


def test_plot_draws_the_stored_channels_in_display_units(tmp_path, cli, drawn):
    out = tmp_path / "pull.png"
    res = cli("plot", PULL, "-o", out)
    assert res.code == 0, res
    assert out.read_bytes()[:8] == PNG
    (fig,) = drawn
    with h5py.File(PULL) as f:
        t = f["samples/t"][:]
        stretch1 = f["samples/stretch1"][:]
        length1 = f["truth/sensor_length1"][:]
    ((x, y),) = fig["lines"]["stretch1"]
    np.testing.assert_array_equal(x, t)
    np.testing.assert_array_equal(y, stretch1)                 # ohm as stored
    ((x, y),) = fig["lines"]["truth/sensor_length1"]
    np.testing.assert_allclose(y, length1 * 1e3, rtol=1e-12)   # m shown as mm
    assert {"resistance (ohm)", "length (mm)", "position (mm)"} <= set(fig["texts"])
    assert {"pull", "release", "still"} <= set(fig["texts"])   # the phases are marked
    _no_nan(fig)


def test_plot_channel_patterns_and_time_window(tmp_path, cli, drawn):
    out = tmp_path / "some.png"
    res = cli("plot", PULL, "stretch*", "truth/tip_z", "--start", "1", "--stop", "2", "-o", out)
    assert res.code == 0, res
    lines = drawn[0]["lines"]
    assert sorted(lines) == ["stretch1", "stretch2", "stretch3", "truth/tip_z"]
    x = lines["truth/tip_z"][0][0]
    assert x.min() >= 1.0 and x.max() <= 2.0 and len(x) == 101  # 100 Hz, both ends included
    assert_one_line_error(cli("plot", PULL, "nope", "-o", tmp_path / "n.png"), 2,
                          "no channel 'nope'", "stretch1")
    assert_one_line_error(cli("plot", PULL, "-o", out), 2, "already exists")
    assert_one_line_error(cli("plot", PULL, "--start", "99", "-o", tmp_path / "w.png"), 2,
                          "time window")


def test_guard_text_replaces_only_stand_alone_nan_and_inf():
    assert clean_text("settling nan s, SSE -inf mm") == "settling — s, SSE — mm"
    assert clean_text("NaN") == "—"
    for keep in ("nanometre", "infinite", "Finance", "banana", "inflow", "span 3 nm"):
        assert clean_text(keep) == keep
    plt = pyplot()
    fig, ax = plt.subplots()
    ax.set_title(f"settling {math.nan:.2f} s")
    ax.plot([0, 1], [0, 1], label=f"{math.inf} mm")
    ax.legend()
    assert guard_text(fig) == 2  # the title and the legend's entry
    assert ax.get_title() == "settling — s"
    assert ax.get_legend().get_texts()[0].get_text() == "— mm"
    plt.close(fig)


def test_step_response_title_says_never_settled_not_nan(tmp_path, drawn):
    from softlab.plots.control import plot_step_response

    t = np.linspace(0, 3, 301)
    never = 0.195 - 0.004 * (1 - np.exp(-t))  # heads for 0.191 m, never reaches 0.185 m
    spec = SimpleNamespace(names=["tendon1"], measurement=SimpleNamespace(kind="counters"))
    results = {"rise_time_s": 1.25, "overshoot": 0.0, "settling_time_s": None,
               "steady_state_error_m": 0.0061}  # the run's figures (ControlResult.results)
    log = {"t": t, "target": np.full((301, 1), 0.185), "measured": never[:, None],
           "speed": np.ones((301, 1))}
    path = plot_step_response(SimpleNamespace(log=log, spec=spec, results=results),
                              tmp_path / "step.png")
    assert path.read_bytes()[:8] == PNG
    (title,) = [x for x in drawn[0]["titles"] if x]
    assert title == ("rise 1.25 s, overshoot 0.0 %, settling never (not settled), "
                     "SSE 6.10 mm")
    _no_nan(drawn[0])


def test_move_plot_draws_targets_reached_and_truth(tmp_path, cli, drawn):
    session, png = tmp_path / "move.h5", tmp_path / "move.png"
    res = cli("move", "--device", "sim://sperling-arm?seed=3&clock=virtual", "--to",
              "0.04,0.02,0.185", "-o", session, "--plot", png)
    assert res.code == 0, res
    assert png.read_bytes()[:8] == PNG
    (fig,) = drawn
    lines = fig["lines"]
    with h5py.File(session) as f:
        target = np.array([f[f"move/target_{a}"][0] for a in "xyz"])
        model = np.array([f[f"move/model_{a}"][0] for a in "xyz"])
        tip_z = f["truth/tip_z"][:]
    # 3-D panel: x, y data of the target marker (z is in the 3-D artist) ...
    space_target = lines["target"][0]
    np.testing.assert_allclose([space_target[0][0], space_target[1][0]], target[:2] * 1e3)
    # ... and the over-time panels: target z and the tracked tip z, in mm.
    over_time = [xy for xy in lines["target"][1:]]
    np.testing.assert_allclose(over_time[2][1], target[2] * 1e3)
    np.testing.assert_allclose(lines["tracked tip"][2][1], tip_z * 1e3)
    np.testing.assert_allclose(lines["reached (model)"][0][1], model[0] * 1e3)
    assert any(t.startswith("move.h5: reached 1/1, tracking RMSE ") and t.endswith(" mm")
               for t in fig["texts"])
    _no_nan(fig)


def test_move_plot_without_a_tracker_has_no_nan(tmp_path, cli, drawn):
    from softlab.plots.figures import move_figure

    session = tmp_path / "move.h5"
    assert cli("move", "--device", "sim://sperling-arm?seed=3&clock=virtual", "--to",
               "0.04,0.02,0.185", "-o", session).code == 0
    with h5py.File(session, "r+") as f:  # as if there were no tracker: NaN truth at the point
        for a in "xyz":
            f[f"move/tip_{a}"][:] = np.nan
            f[f"move/model_{a}"][:] = np.nan
    move_figure(session, tmp_path / "m.png")
    assert any(t.endswith("tracking RMSE —") for t in drawn[0]["texts"])
    _no_nan(drawn[0])


def test_hysteresis_loops_one_per_cycle(tmp_path, drawn):
    levels = np.r_[np.linspace(0.200, 0.185, 5), np.linspace(0.185, 0.200, 5)]
    cycle = np.repeat([0, 1, 2], 10)
    length = np.tile(levels, 3)
    direction = np.tile(np.r_[-np.ones(5), np.ones(5)], 3)
    resistance = 3000 + 40_000 * (length - 0.185) + 15 * direction + 30 * (cycle == 0)
    cal = SimpleNamespace(points={"stretch1": {
        "resistance_ohm": resistance, "length_m": length, "cycle": cycle,
        "direction": direction, "used": (cycle >= 1).astype(np.int8)}})
    path = hysteresis_loops(cal, tmp_path / "loops.png")
    assert path.read_bytes()[:8] == PNG
    lines = drawn[0]["lines"]
    assert ["cycle 0 (discarded)", "cycle 1", "cycle 2"] == [k for k in lines if
                                                             k.startswith("cycle")]
    x, y = lines["cycle 1"][0]
    np.testing.assert_allclose(x, levels * 1e3)
    np.testing.assert_allclose(y, resistance[10:20])
    # The loop is open: pulling and releasing differ by the 30 ohm hysteresis at each length.
    np.testing.assert_allclose(y[5:][::-1] - y[:5], 30.0)
    assert hysteresis_loops(SimpleNamespace(points={}), tmp_path / "none.png") is None
