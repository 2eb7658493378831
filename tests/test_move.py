"""``softlab move`` on the simulators in virtual time: the open-loop circle, refusals before
any motion, safe stops (Ctrl-C, lost device, watchdog, exceptions), the growing robot."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest

from softlab.device import open_device
from softlab.errors import LimitError
from softlab.protocols import move as mv
from softlab.protocols.runner import Runner
from softlab.rigs import load_rig
from softlab.store import SessionReader

from .conftest import ROOT, assert_one_line_error

SIM = "sim://sperling-arm?seed=3&clock=virtual"
CIRCLE = ROOT / "protocols" / "circle.toml"


def _read(path):
    with SessionReader(path) as r:
        return r.summary(), r.stream("move"), r.events(), r.wire_chunks("tx")


def _commands(tx):
    return [chunk[:1] for _, chunk in tx]


def test_open_loop_circle_tracks_ground_truth(tmp_path, cli):
    path = tmp_path / "circle.h5"
    res = cli("move", "--device", SIM, "--trajectory", CIRCLE, "-o", path, "--json")
    assert res.code == 0, res
    s = json.loads(res.out)
    assert s["targets"] == 12 and s["reached"] == 12 and s["model"] == "cc-tendon"
    # The rod twin (gravity, tendon stretch and friction; issue 14) falls short of the CC
    # inverse kinematics' circle by ~25 %: 17.6 mm RMSE (0.47 mm on the old CC-exact twin).
    assert 0.010 < s["tracking_rmse_m"] < 0.025
    assert s["model_residual_m"] < 1e-12 and s["solve_time_s"] > 0  # how fast: benchmarks
    errors = [p["tracking_error_m"] for p in s["points"]]
    assert len(errors) == 12 and max(errors) < 0.03
    summary, rows, events, tx = _read(path)
    assert summary["exit_status"] == "ok" and summary["truth"][:3] == ["tip_x", "tip_y", "tip_z"]
    assert len(rows["t"]) == 12 and np.all(rows["reached"] == 1)
    np.testing.assert_allclose(np.hypot(rows["target_x"], rows["target_y"]), 0.069, rtol=1e-9)
    np.testing.assert_allclose(rows["error"], errors)
    # Homing first (c: pull to the stop), the release (t to 0), then one t per point.
    cmds = _commands(tx)
    assert cmds.count(b"c") == 1 and cmds.count(b"t") == 13 and cmds.index(b"c") < cmds.index(b"t")
    kinds = [k for _, k, _ in events]
    assert kinds.count("point") == 12 and kinds.count("settled") == 14
    phases = [d["name"] for _, k, d in events if k == "phase"]
    assert phases == ["move", "home", "trajectory"]
    # Pretension (thesis ch. 4): every stretch sensor stays taut, homing included.
    with SessionReader(path) as r:
        truth = r.stream("truth")
    rest = load_rig("sperling-arm").geometry["sensor_rest_length_m"]
    for i in (1, 2, 3):
        assert truth[f"sensor_length{i}"].min() > rest + 0.002


def test_single_target_move(tmp_path, cli):
    res = cli("move", "--device", SIM, "--to", "0.04,0.02,0.185", "-o", tmp_path / "one.h5",
              "--json")
    assert res.code == 0, res
    s = json.loads(res.out)
    # 9.1 mm on the rod twin (0.2 mm on the old CC-exact twin): the arm is not CC.
    assert s["reached"] == 1 and 0.004 < s["tracking_rmse_m"] < 0.015


def test_unreachable_target_is_refused_before_any_motion(tmp_path, cli):
    with open_device(SIM) as dev:
        with pytest.raises(LimitError, match="longer than the slack arm"):
            mv.move(dev, tmp_path / "no.h5", mv.single_target([0.0, 0.0, 0.21]))
        sent = _commands(dev.wire.tx)
        plant = dev.link.transport.board.plant
        assert b"s" not in sent and b"t" not in sent and b"c" not in sent
        assert not plant.moving and np.all(plant.theta == 0)
    assert not (tmp_path / "no.h5").exists()  # no session for a move that never started
    res = cli("move", "--device", SIM, "--to", "0.1,0,0.09", "-o", tmp_path / "no.h5")
    assert_one_line_error(res, 2, "target (100.0, 0.0, 90.0 mm) is out of reach",
                          "tendon1", "beyond its limit of 40.0 mm")
    assert not (tmp_path / "no.h5").exists()


def test_one_bad_point_refuses_the_whole_trajectory(tmp_path, cli):
    traj = tmp_path / "three.toml"
    traj.write_text("""
protocol = "move"
[home]
enabled = false
[[points]]
xyz_m = [0.03, 0.0, 0.19]
[[points]]
xyz_m = [0.0, 0.2, 0.05]
label = "the far one"
[[points]]
xyz_m = [0.0, 0.03, 0.19]
""")
    res = cli("move", "--device", SIM, "--trajectory", traj, "-o", tmp_path / "t.h5")
    assert_one_line_error(res, 2, "the far one", "out of reach")
    assert not (tmp_path / "t.h5").exists()


def test_a_trajectory_too_fast_for_the_motors_is_refused(tmp_path):
    tr = mv.single_target([0.0, 0.06, 0.17], point_time_s=0.3)
    with pytest.raises(LimitError, match=r"tendon1' must move 2[0-9.]+ mm within 0.3 s .*"
                                         r"faster than its motor's 30.0 mm/s"):
        mv.plan_move(load_rig("sperling-arm"), tr)


def test_dry_run_solves_and_checks_without_a_device(tmp_path, cli):
    res = cli("move", "--device", "sim://sperling-arm", "--trajectory", CIRCLE, "--dry-run",
              "--json")
    assert res.code == 0, res
    s = json.loads(res.out)
    assert s["targets"] == 12 and len(s["counts"]) == 12 and s["model_residual_m"] < 1e-12
    res = cli("move", "--rig", "growing-robot", "--to", "0.6,0.25", "--dry-run")
    assert res.code == 0 and "68.7" in res.out  # the tip angle, degrees


def test_trajectory_file_errors_name_the_file_and_key(tmp_path, cli):
    bad = tmp_path / "bad.toml"
    bad.write_text("[circle]\nradius_m = 0.05\nheight_m = 0.17\npoints_count = 4\nspin = 1\n")
    res = cli("move", "--device", SIM, "--trajectory", bad, "--dry-run")
    assert_one_line_error(res, 2, "bad.toml", "unknown key 'circle.spin'")
    bad.write_text("[motion]\ndwell_s = 'long'\n[circle]\nradius_m = 0.05\nheight_m = 0.17\n"
                   "points_count = 4\n")
    res = cli("move", "--device", SIM, "--trajectory", bad, "--dry-run")
    assert_one_line_error(res, 2, "motion.dwell_s", "a finite number")
    res = cli("move", "--device", SIM, "-o", tmp_path / "x.h5")
    assert_one_line_error(res, 2, "--to X,Y,Z or --trajectory")


def test_ctrl_c_during_a_move_stops_the_motors_within_100_ms(tmp_path):
    fired = {}

    def interrupt(batch, state):
        if not fired and state.elapsed_s >= 3.0:  # pulling toward the stop while homing
            fired["t"] = state.elapsed_s
            os.kill(os.getpid(), signal.SIGINT)

    with open_device(SIM) as dev:
        result = mv.move(dev, tmp_path / "int.h5", mv.load_trajectory(CIRCLE),
                         subscribers=[interrupt])
        plant = dev.link.transport.board.plant
        assert not plant.moving and np.all(plant.omega == 0)
    assert result.run.exit_status == "interrupted"
    summary, rows, events, tx = _read(tmp_path / "int.h5")
    assert summary["exit_status"] == "interrupted" and summary["complete"]
    stop = min(t for t, chunk in tx if chunk.startswith(b"x") and t >= fired["t"])
    assert stop - fired["t"] <= 0.100
    with SessionReader(tmp_path / "int.h5") as r:
        samples = r.stream()
    moving = np.flatnonzero(np.any(np.diff(np.column_stack(
        [samples[f"count{i}"] for i in (1, 2, 3)]), axis=0) != 0, axis=1))
    assert samples["t"][moving[-1] + 1] <= fired["t"] + 0.100  # the encoders stopped too


def test_lost_device_during_a_move_fails_cleanly(tmp_path, cli):
    path = tmp_path / "lost.h5"
    res = cli("move", "--device", "sim://sperling-arm?clock=virtual&disconnect_after=2",
              "--trajectory", CIRCLE, "-o", path)
    assert res.code == 3 and "Traceback" not in res.err
    assert "lost the device" in res.err.strip().splitlines()[-1]
    summary, *_ = _read(path)
    assert summary["exit_status"] == "failed" and "simulated disconnect" in summary["stop_reason"]


def test_a_watchdog_trip_fails_the_move_and_the_board_stops_the_motors(tmp_path, monkeypatch):
    monkeypatch.setattr(Runner, "_keepalive", lambda self: None)  # a silent host
    tr = mv.single_target([0.0, 0.06, 0.17], point_time_s=3.0)
    with open_device(SIM) as dev:
        result = mv.move(dev, tmp_path / "wd.h5", tr)
        plant = dev.link.transport.board.plant
        assert not plant.moving
    assert result.run.exit_status == "failed" and "watchdog" in result.run.reason
    summary, _, events, _ = _read(tmp_path / "wd.h5")
    assert summary["exit_status"] == "failed"
    assert any(k == "alert" and "E5" in d["message"] for _, k, d in events)


def test_an_exception_in_a_move_sends_stop_all(tmp_path):
    def broken(batch, state):
        if state.elapsed_s > 1.0:
            raise RuntimeError("subscriber bug")

    with open_device(SIM) as dev:
        result = mv.move(dev, tmp_path / "bug.h5", mv.load_trajectory(CIRCLE),
                         subscribers=[broken])
        assert not dev.link.transport.board.plant.moving
    assert result.run.exit_status == "failed" and "subscriber bug" in result.run.reason
    _, _, _, tx = _read(tmp_path / "bug.h5")
    assert b"x" in _commands(tx)


def test_growing_robot_move_on_its_simulator(tmp_path, cli):
    res = cli("move", "--device", "sim://growing-robot?clock=virtual&noise=0",
              "--to", "0.6,0.25", "-o", tmp_path / "g.h5", "--json")
    assert res.code == 0, res
    s = json.loads(res.out)
    assert s["model"] == "growing" and s["reached"] == 1
    assert s["model_residual_m"] <= 1e-9
    # The twin is an inflated-beam elastica, not the IK's order-2 model with eq (4): open loop
    # it misses the target by 10.7 cm (was < 1 mm on the old model-exact twin); the paper's
    # own open-loop IK checks missed by 3.2, 8.6 and 3.5 cm (sec. IV-C).
    assert 0.02 < s["tracking_rmse_m"] < 0.15
    res = cli("move", "--device", "sim://growing-robot?clock=virtual", "--to", "0.3,0.3",
              "-o", tmp_path / "g2.h5")
    assert_one_line_error(res, 2, "off the straight body")

