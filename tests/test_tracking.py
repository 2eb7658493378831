"""Sperling 2018: the working-space calibration (tendons alone and in pairs) and the circle's tip
from the EM tracker, the stretch sensors and the counters (Figs. 6.4-6.5), in virtual time."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from softlab.cli import main
from softlab.errors import BadInput
from softlab.protocols import calibrate as pc
from softlab.protocols.calibrate import parse_groups, taut_reads
from softlab.protocols.runner import check_limits
from softlab.rigs import load_rig

from .conftest import ROOT, assert_one_line_error

SIM = "sim://sperling-arm?seed=1&clock=virtual"
SMALL = ["--steps", "2", "--settle", "1", "--set", "read_s=0.5"]


@pytest.fixture(scope="module")
def workspace_cal(tmp_path_factory):
    out = tmp_path_factory.mktemp("ws") / "ws.h5"
    assert main(["calibrate", "-d", SIM, "-p", "sperling-workspace", *SMALL, "-o",
                 str(out)]) == 0
    return out


def test_groups_and_the_plan_step_tendons_alone_and_in_pairs():
    assert parse_groups(["1", "2+3"], 3) == [[0], [1, 2]]
    with pytest.raises(BadInput, match="outside 1..3"):
        parse_groups(["4"], 3)
    rig = load_rig("sperling-arm")
    proto = pc.load_protocol("sperling-workspace", {"steps": 2})
    steps = list(pc.plan(proto, rig))
    check_limits(steps, rig)  # the one plan-wide limit check (runner)
    targets = [tuple(m.args["values"]) for m in steps
               if m.kind == "command" and m.args["name"] == "targets"]
    # Group 2+3 of the first cycle: 0, 85, 170 counts up, then 85, 0 back, tendon 1 released.
    assert targets[20:25] == [(0, 0, 0), (0, 85, 85), (0, 170, 170), (0, 85, 85), (0, 0, 0)]
    reads = [m.args for m in steps if m.kind == "phase" and m.args["name"] == "read"]
    assert len(reads) == 2 * 6 * 5 and {r["group"] for r in reads} == {"1", "2", "3", "1+2",
                                                                       "2+3", "1+3"}
    rest = rig.geometry["sensor_rest_length_m"]
    np.testing.assert_array_equal(taut_reads([rest, rest + 0.0006, 0.2], 0.0, rig),
                                  [False, True, True])  # slack below the rest length + 0.5 mm


def test_workspace_calibration_reaches_lengths_the_straight_cycles_cannot(workspace_cal):
    from softlab.formats.calibration import load_calibration

    cal = load_calibration(workspace_cal)
    rest = load_rig("sperling-arm").geometry["sensor_rest_length_m"]
    for s in cal.sensors:
        lo, hi = s.range["length_m"]
        # Measured on the rod twin (seed 1), the reference lengths from the tracked tip through
        # the CC kinematics (as the thesis): 182.7-200.9, 184.0-199.2, 183.1-199.9 mm, R²
        # 0.959-0.975 with the test's short settle (against the twin's exact lengths, which no
        # protocol reads: 182.5-201.4, 183.8-199.6, 182.9-200.6 mm, R² 0.967-0.986).
        assert hi > 0.199           # the outer sensors of a bent arm reach the straight arm's
        assert lo < 0.1855          # the inner ones: shorter than the straight cycles' 186 mm
        assert lo > rest + 0.0005   # and no slack reads in the fit
        assert s.quality["r2"] > 0.95


def test_tracking_the_taut_circle_and_the_wide_one(workspace_cal, tmp_path, cli):
    taut = tmp_path / "taut.h5"
    assert cli("move", "--device", "sim://sperling-arm?seed=3&clock=virtual", "--trajectory",
               ROOT / "protocols" / "circle-taut.toml", "-o", taut).code == 0
    res = cli("tracking", taut, "--calibration", workspace_cal, "--json", "--plot",
              tmp_path / "figs")
    assert res.code == 0, res
    data = json.loads(res.out)
    assert data["slack_fraction"] == 0.0
    # On the rod twin the counters' CC forward model misses the tendons' stretch and friction
    # (11.9 mm, seed 3) while the taut stretch sensors see the shape (4.7 mm), as in the thesis.
    assert 0.005 < data["rmse"]["counters"]["total_m"] < 0.02
    assert data["rmse"]["stretch"]["total_m"] < 0.008
    assert sorted(p.rsplit("/", 1)[-1] for p in data["plots"]) == [
        "fig6-4-circle-top.png", "fig6-5-circle-time.png"]
    # Independently: softlab estimate's cc tip over the same trajectory phase.
    est = tmp_path / "est.h5"
    assert cli("estimate", taut, "--calibration", workspace_cal, "--model", "cc", "-o",
               est).code == 0
    with h5py.File(est) as f:
        t = f["samples/t"][:]
        tip = f["estimates/cc/tip"][:]
        true = np.column_stack([f[f"truth/tip_{a}"][:] for a in "xyz"])
        kinds = [k.decode() for k in f["events/kind"][:]]
        details = [json.loads(d) for d in f["events/detail"][:]]
    start = next(f_t for f_t, k, d in zip(h5py.File(est)["events/t"][:], kinds, details,
                                          strict=True)
                 if k == "phase" and d.get("name") == "trajectory")
    sel = t >= start
    rmse = np.sqrt(np.mean((tip[sel] - true[sel]) ** 2, axis=0))
    got = data["rmse"]["stretch"]
    np.testing.assert_allclose([got["x_m"], got["y_m"], got["z_m"]], rmse, rtol=1e-9)
    # The 45-degree circle: on the rod twin the pre-tensioned sensors stay taut there too (the
    # thesis's do); the bend goes past the calibrated range, so the stretch estimate is coarser
    # (10.9 mm, seed 3), still closer than the counters (17.1 mm).
    wide = tmp_path / "circle.h5"
    assert cli("move", "--device", "sim://sperling-arm?seed=3&clock=virtual", "--trajectory",
               ROOT / "protocols" / "circle.toml", "-o", wide).code == 0
    data = json.loads(cli("tracking", wide, "--calibration", workspace_cal, "--json").out)
    assert data["slack_fraction"] == 0.0
    assert 0.005 < data["rmse"]["stretch"]["total_m"] < data["rmse"]["counters"]["total_m"]
    assert_one_line_error(cli("tracking", ROOT / "data" / "replays" / "sperling-arm-pull.h5",
                              "--calibration", workspace_cal), 2, "trajectory")
