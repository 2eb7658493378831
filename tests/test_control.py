"""PI controller, filter and step metrics against closed forms; ``softlab control`` on the
simulated arm in virtual time: targets, measurements, safe stops."""

from __future__ import annotations

import json
import math
import os
import signal
from types import SimpleNamespace

import numpy as np
import pytest

from softlab.device import open_device
from softlab.errors import LimitError
from softlab.models import ik
from softlab.numerics import control as ctl
from softlab.protocols import control as pc
from softlab.store import SessionReader

from .conftest import ROOT, assert_one_line_error

SIM = "sim://sperling-arm?seed=2&clock=virtual"


# --- moving average -----------------------------------------------------------------------------
def test_moving_average_is_the_windowed_mean_whatever_the_batching():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 2))
    a = ctl.MovingAverage(5, 2)
    one = np.array([a.update(row) for row in x])
    b = ctl.MovingAverage(5, 2)
    chunks, out, start = [1, 7, 3, 12, 2, 175], [], 0
    for n in chunks:
        out.append(b.update(x[start:start + n]))
        start += n
    kernel = np.ones(5) / 5
    full = np.column_stack([np.convolve(x[:, j], kernel, mode="valid") for j in range(2)])
    np.testing.assert_allclose(one[4:], full, atol=1e-12)
    np.testing.assert_allclose(one[:4], np.cumsum(x[:4], 0) / np.arange(1, 5)[:, None])
    np.testing.assert_allclose(out[-1], full[-1], atol=1e-12)
    assert np.isnan(ctl.MovingAverage(3, 1).value).all()


# --- step metrics against closed forms ---------------------------------------------------------
def test_step_metrics_of_a_first_order_response():
    tau = 0.2
    t = np.linspace(0.0, 3.0, 300_001)
    y = 0.19 + (0.20 - 0.19) * np.exp(-t / tau)  # a 10 mm fall from 0.20 m, to 0.19 m
    m = ctl.step_metrics(t, y, 0.19)
    assert m.rise_time_s == pytest.approx(tau * math.log(9), rel=1e-5)
    assert m.settling_time_s == pytest.approx(tau * math.log(50), rel=1e-5)
    assert m.overshoot == 0.0
    tail = y[-30_000:].mean() - 0.19
    assert m.steady_state_error == pytest.approx(tail, rel=1e-9)


def test_step_metrics_of_second_order_responses_vectorized():
    t = np.linspace(0.0, 20.0, 200_001)
    zeta = np.array([0.2, 0.5, 0.7])
    wn = 2.0
    wd = wn * np.sqrt(1 - zeta**2)
    phase = np.arccos(zeta)
    y = 1 - np.exp(-zeta[:, None] * wn * t) / np.sqrt(1 - zeta[:, None] ** 2) * np.sin(
        wd[:, None] * t + phase[:, None])
    m = ctl.step_metrics(t, y, 1.0, 0.0)
    np.testing.assert_allclose(m.overshoot, np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2)),
                               rtol=1e-6)
    assert m.rise_time_s.shape == (3,) and np.all(np.diff(m.rise_time_s) > 0)
    # Settling (2 %) within the envelope bound 4/(zeta wn) and after the peak.
    assert np.all(m.settling_time_s <= np.log(50 / np.sqrt(1 - zeta**2)) / (zeta * wn) + 1e-6)
    assert np.all(m.settling_time_s > np.pi / wd)


def test_step_metrics_never_rising_or_settling_are_nan():
    t = np.linspace(0, 1, 101)
    m = ctl.step_metrics(t, np.zeros(101), 1.0, 0.0)
    assert np.isnan(m.rise_time_s) and np.isnan(m.settling_time_s)
    osc = 1 + 0.5 * np.sin(40 * t)
    m = ctl.step_metrics(t, osc, 1.0, 0.0)
    assert np.isnan(m.settling_time_s) and m.overshoot == pytest.approx(0.5, abs=1e-3)


# --- the PI controller ---------------------------------------------------------------------------
def _integrator_loop(pi, r, y0, v, h, n):
    """A motor pulling a tendon: dy/dt = -v u, u held over each period h (exact)."""
    y = np.empty(n)
    u = np.empty(n)
    state = y0
    for k in range(n):
        y[k] = state
        u[k] = pi.update(r, state)[0]
        state = state - v * h * u[k]
    return y, u


def test_p_control_of_an_integrator_is_the_closed_form_first_order():
    v, h, kp = 0.03, 0.001, 200.0  # 30 mm/s at full speed, 1 kHz
    pi = ctl.PIController(kp, 0.0, h, u_min=-1e9, u_max=1e9, sign=-1.0)
    y, _ = _integrator_loop(pi, 0.19, 0.20, v, h, 4000)
    a = 1 - v * h * kp  # exact discrete pole
    k = np.arange(4000)
    np.testing.assert_allclose(y, 0.19 + 0.01 * a**k, atol=1e-15)
    tau = -h / math.log(a)  # ~ 1 / (v kp) = 0.1667 s
    m = ctl.step_metrics(k * h, y, 0.19)
    assert tau == pytest.approx(1 / (v * kp), rel=1e-2)
    assert m.rise_time_s == pytest.approx(tau * math.log(9), abs=h)
    assert m.settling_time_s == pytest.approx(tau * math.log(50), abs=h)
    assert m.overshoot == 0.0


def test_saturation_and_anti_windup():
    v, h = 0.03, 0.01
    clamped = ctl.PIController(200.0, 400.0, h, sign=-1.0)
    y, u = _integrator_loop(clamped, 0.19, 0.20, v, h, 400)
    assert np.all(np.abs(u) <= 1.0) and u[0] == 1.0  # saturated at the start, never beyond
    # A windup-prone PI (same gains, integral always accumulating) overshoots far more.

    class Windup(ctl.PIController):
        def update(self, reference, measurement):
            e = reference - measurement
            self.integral = self.integral + e * self.period_s
            return np.clip(self.sign * (self.kp * e + self.ki * self.integral), -1, 1)

    y_w, _ = _integrator_loop(Windup(200.0, 400.0, h, sign=-1.0), 0.19, 0.20, v, h, 400)
    over = ctl.step_metrics(np.arange(400) * h, np.vstack([y, y_w]), 0.19).overshoot
    assert over[0] < 0.5 * over[1] and over[1] > 0.2


def test_integral_band_and_missing_measurements():
    pi = ctl.PIController(1.0, 10.0, 0.01, integral_band=0.002)
    pi.update(0.0, 0.01)  # |e| = 10 mm > 2 mm: no integration
    assert pi.integral[0] == 0.0
    pi.update(0.0, 0.001)
    assert pi.integral[0] == pytest.approx(-0.001 * 0.01)
    before = pi.integral.copy()
    assert pi.update(0.0, np.nan)[0] == 0.0  # no reading yet: no action, no state change
    np.testing.assert_array_equal(pi.integral, before)


def test_pi_vectorized_over_channels():
    pi = ctl.PIController([1.0, 2.0, 3.0], 0.0, 0.01, channels=3, sign=-1.0)
    np.testing.assert_allclose(pi.update([0.0, 0.0, 0.0], [0.1, 0.1, 0.1]), [0.1, 0.2, 0.3])


def test_jitter_of_tick_times():
    t = np.cumsum(np.r_[0.0, np.full(99, 0.01)])
    t[50:] += 0.002  # one late tick
    j = ctl.jitter(t, 0.01)
    assert j["max_s"] == pytest.approx(0.002) and j["p50_s"] == pytest.approx(0.0, abs=1e-12)


# --- softlab control on the simulated arm ------------------------------------------------------
def _read(path):
    with SessionReader(path) as r:
        return (r.summary(), r.stream("control"), r.events(), r.wire_chunks("tx"),
                r.file["control"].attrs.get("measurement"), r.stream("truth"))


def test_a_10_mm_step_meets_the_targets_and_is_recorded(tmp_path, cli):
    path = tmp_path / "ctl.h5"
    res = cli("control", "--device", SIM, "--tendon", "1", "--step", "-0.010",
              "--duration", "3", "-o", path, "--json")
    assert res.code == 0, res
    s = json.loads(res.out)
    assert s["settling_time_s"] <= 2.0 and s["overshoot"] <= 0.10
    # The counters see the motor, not the arm: on the rod twin the true tendon length is off
    # by the tendon's stretch and the tube's friction, 1.3 mm (0.5 mm bound on the old twin).
    assert s["steady_state_error_m"] <= 0.0005 and s["truth_steady_state_error_m"] <= 0.0025
    assert 0 < s["rise_time_s"] < s["settling_time_s"]
    assert s["period_jitter_p99_s"] < 1e-9 and s["clock"] == "virtual"
    assert s["measurement"] == "counters" and "counters" in s["measurement_label"]
    assert s["steps"][0]["step_m"] == pytest.approx(-0.010)
    assert (tmp_path / "ctl.png").stat().st_size > 10_000  # the Fig. 6.8-like plot
    summary, control, events, tx, measurement, truth = _read(path)
    assert summary["exit_status"] == "ok" and measurement == "counters"
    assert len(control["t"]) == 300  # 3 s at 100 Hz
    np.testing.assert_allclose(np.diff(control["t"]), 0.01, atol=1e-9)
    assert control["speed_tendon1"].max() == 1.0  # saturated, never beyond
    assert control["target_tendon1"][-1] == pytest.approx(0.19)
    kinds = [k for _, k, _ in events]
    assert "control" in kinds and "control_result" in kinds
    assert sum(chunk.startswith(b"s") for _, chunk in tx) >= 300  # every tick's speeds
    assert len(truth["tip_y"]) == summary["samples"] > 0


def test_three_tendons_and_a_sequence(tmp_path, cli):
    res = cli("control", "--device", SIM, "--tendon", "1,2,3", "--targets", "0.195,0.190",
              "--hold", "1.5", "-o", tmp_path / "seq.h5", "--json", "--no-plot")
    assert res.code == 0, res
    s = json.loads(res.out)
    assert s["tendons"] == ["tendon1", "tendon2", "tendon3"]
    assert len(s["steps"]) == 6  # 200 -> 195 -> 190 mm, each tendon
    assert s["steady_state_error_m"] <= 0.0005 and s["overshoot"] <= 0.10
    _, control, *_ = _read(tmp_path / "seq.h5")
    for n in (1, 2, 3):
        assert control[f"measured_tendon{n}"][-1] == pytest.approx(0.190, abs=5e-4)


def test_targets_from_a_file_and_gains_from_the_protocol_file(tmp_path, cli):
    targets = tmp_path / "targets.csv"
    targets.write_text("t_s,length_m\n0,0.200\n0.3,0.194\n1.5,0.197\n")
    res = cli("control", "--device", SIM, "--targets-file", targets, "--duration", "2.5",
              "--protocol", ROOT / "protocols" / "pi-step.toml", "--kp", "150",
              "-o", tmp_path / "f.h5", "--json", "--no-plot")
    assert res.code == 0, res
    s = json.loads(res.out)
    assert [round(x["target_m"], 3) for x in s["steps"]] == [0.194, 0.197]
    with SessionReader(tmp_path / "f.h5") as r:
        params = r.json_attr("protocol_params")
    assert params["kp_per_m"] == 150.0 and params["ki_per_m_s"] == 20.0  # option > file
    res = cli("control", "--device", SIM, "--protocol", ROOT / "protocols" / "pi-step.toml",
              "--duration", "2", "-o", tmp_path / "p.h5", "--json", "--no-plot")
    assert res.code == 0 and json.loads(res.out)["steps"][0]["step_m"] == pytest.approx(-0.01)


def test_truth_measurement_is_labelled_as_simulator_only(tmp_path, cli):
    # An absolute target: the hanging arm's true length starts above the slack 200 mm (its
    # weight stretches it), which a relative --step would ask to hold first.
    res = cli("control", "--device", SIM, "--targets", "0.195", "--duration", "1.5",
              "--measure", "truth", "-o", tmp_path / "t.h5", "--json", "--no-plot")
    assert res.code == 0, res
    s = json.loads(res.out)
    assert s["measurement"] == "truth" and "SIMULATOR GROUND TRUTH" in s["measurement_label"]
    assert _read(tmp_path / "t.h5")[4] == "truth"


class FakeCalibration:
    """A calibration with the softlab.numerics.calibration contract: per-sensor cubic length(R)."""

    def __init__(self, polys):
        self.polys = polys
        self.calls = 0

    def check_rig(self, rig):
        pass

    def apply(self, samples):
        self.calls += 1
        return SimpleNamespace(lengths={k: np.polyval(p, np.asarray(samples[k], float))
                                        for k, p in self.polys.items()})


def _fit_fake_calibration():
    """Cubic fits of the true sensor lengths to the resistances over a pull-release cycle."""
    with open_device("sim://sperling-arm?seed=7&clock=virtual") as dev:
        names = dev.channel_names
        dev.start_stream(100)
        rows = []
        for speeds in ([0.4, 0, 0], [-0.4, 0, 0], [0.4, 0, 0], [-0.4, 0, 0]):
            dev.set_speeds(speeds)
            for _ in range(5):
                rows.append(dev.read_batch(0.2).values)
                dev.keepalive()
        dev.stop_all()
    v = np.concatenate(rows)
    col = {n: v[:, i] for i, n in enumerate(names)}
    return FakeCalibration({f"stretch{i}": np.polyfit(col[f"stretch{i}"],
                                                      col[f"sensor_length{i}"], 3)
                            for i in (1, 2, 3)})


def test_stretch_sensor_measurement_through_a_calibration(tmp_path):
    cal = _fit_fake_calibration()
    with open_device("sim://sperling-arm?seed=8&clock=virtual") as dev:
        arm = ik.TendonArm.from_rig(dev.rig)
        meas = pc.make_measurement(None, dev.rig, arm, cal, "fake.h5")  # stretch by default
        assert meas.kind == "stretch" and "fake.h5" in meas.label
        initial = pc.initial_lengths(dev, meas, [0])
        assert initial[0] == pytest.approx(0.200, abs=0.002)
        spec = pc.make_spec(dev.rig, [0], pc.step_schedule(initial, -0.006, None, 0.3),
                            duration_s=2.5, gains=pc.Gains(), measurement=meas, arm=arm)
        result = pc.run_control(dev, tmp_path / "s.h5", spec, calibration="fake.h5")
    s = result.summary
    assert cal.calls > 100 and s["measurement"] == "stretch"
    # The controller reaches its measured target; the sensors' hysteresis shows against truth.
    assert s["steady_state_error_m"] < 0.0005
    assert s["truth_steady_state_error_m"] < 0.002
    with SessionReader(tmp_path / "s.h5") as r:
        assert r.attr("calibration") == "fake.h5"


def test_unreachable_target_is_refused_before_anything_moves(tmp_path, cli):
    with open_device(SIM) as dev:
        arm = ik.TendonArm.from_rig(dev.rig)
        meas = pc.make_measurement("counters", dev.rig, arm)
        initial = pc.initial_lengths(dev, meas, [1])
        with pytest.raises(LimitError, match=r"target 2 \(210\.00 mm at 0\.5 s\) for tendon2"):
            pc.make_spec(dev.rig, [1], pc.step_schedule(initial, 0.010, None, 0.5),
                         duration_s=2, gains=pc.Gains(), measurement=meas, arm=arm)
        sent = b"".join(chunk for _, chunk in dev.wire.tx)
        plant = dev.link.transport.board.plant
        assert b"\ns" not in b"\n" + sent and b"\nt" not in b"\n" + sent  # no s, no t
        assert not plant.moving and np.all(plant.theta == 0)
    res = cli("control", "--device", SIM, "--step", "-0.08", "-o", tmp_path / "no.h5")
    assert_one_line_error(res, 2, "80.0 mm of tendon travel, beyond the limit 40.0 mm")
    assert not (tmp_path / "no.h5").exists()
    res = cli("control", "--device", SIM, "--tendon", "4", "--step", "-0.01",
              "-o", tmp_path / "no.h5")
    assert_one_line_error(res, 2, "--tendon 4")


def _first_stop_after(tx, t0):
    return min(t for t, chunk in tx if chunk.startswith(b"x") and t >= t0)


def test_the_control_steps_result_comes_back_as_its_reply(tmp_path):
    """The plan gets the loop's log and figures from the step's reply; the run's result is the
    same, and the runner keeps none of it."""
    from softlab.protocols.runner import Runner
    from softlab.protocols.session import create_session

    with open_device(SIM) as dev:
        arm = ik.TendonArm.from_rig(dev.rig)
        meas = pc.make_measurement("counters", dev.rig, arm)
        spec = pc.make_spec(dev.rig, [0], pc.step_schedule(
            pc.initial_lengths(dev, meas, [0]), -0.005, None, 0.2), duration_s=1.0,
            gains=pc.Gains(), measurement=meas, arm=arm)
        replies = []

        def plan():
            for msg in pc.plan(spec):
                reply = yield msg
                if msg.kind == "control":
                    replies.append(reply)

        session = create_session(dev, tmp_path / "r.h5", "control", spec.describe())
        session.add_stream("control", pc.control_stream_specs(spec.names))
        runner = Runner(dev, session)
        loop = pc.ControlLoop().install(runner)
        assert runner.run(plan()).exit_status == "ok"
        assert not hasattr(runner, "outputs")
    (reply,) = replies
    assert reply["results"] == loop.results and reply["results"]["ticks"] == 100
    np.testing.assert_array_equal(reply["log"]["t"], loop.log["t"])
    with SessionReader(tmp_path / "r.h5") as r:
        assert len(r.stream("control")["t"]) == len(loop.log["t"]) == 100  # 1 s at 100 Hz


def test_ctrl_c_stops_the_motors_within_100_ms(tmp_path):
    fired = {}

    def interrupt(batch, state):
        if not fired and state.elapsed_s >= 1.0:
            fired["t"] = state.elapsed_s
            os.kill(os.getpid(), signal.SIGINT)

    with open_device(SIM) as dev:
        arm = ik.TendonArm.from_rig(dev.rig)
        meas = pc.make_measurement("counters", dev.rig, arm)
        spec = pc.make_spec(dev.rig, [0], pc.step_schedule(
            pc.initial_lengths(dev, meas, [0]), -0.03, None, 0.5), duration_s=5,
            gains=pc.Gains(), measurement=meas, arm=arm)
        result = pc.run_control(dev, tmp_path / "int.h5", spec, subscribers=[interrupt])
        plant = dev.link.transport.board.plant
        assert not plant.moving and np.all(plant.omega == 0)  # stopped, not coasting
    assert result.run.exit_status == "interrupted"
    summary, control, events, tx, *_ = _read(tmp_path / "int.h5")
    assert summary["exit_status"] == "interrupted"
    assert control["speed_tendon1"][-1] > 0.5  # it was pulling hard when interrupted
    assert _first_stop_after(tx, fired["t"]) - fired["t"] <= 0.100


def test_lost_device_fails_with_exit_3_and_a_closed_session(tmp_path, cli):
    path = tmp_path / "lost.h5"
    res = cli("control", "--device", "sim://sperling-arm?clock=virtual&disconnect_after=1.2",
              "--step", "-0.02", "--duration", "3", "-o", path, "--no-plot")
    assert res.code == 3 and "Traceback" not in res.err
    assert "lost the device" in res.err.strip().splitlines()[-1]
    summary, control, *_ = _read(path)
    assert summary["exit_status"] == "failed" and summary["complete"]
    assert 0 < len(control["t"]) < 300


def test_an_exception_sends_stop_all_and_fails_the_session(tmp_path):
    def broken(batch, state):
        if state.elapsed_s > 0.8:
            raise RuntimeError("display crashed")

    with open_device(SIM) as dev:
        arm = ik.TendonArm.from_rig(dev.rig)
        meas = pc.make_measurement("counters", dev.rig, arm)
        spec = pc.make_spec(dev.rig, [0], pc.step_schedule(
            pc.initial_lengths(dev, meas, [0]), -0.03, None, 0.5), duration_s=3,
            gains=pc.Gains(), measurement=meas, arm=arm)
        result = pc.run_control(dev, tmp_path / "x.h5", spec, subscribers=[broken])
        assert not dev.link.transport.board.plant.moving
    assert result.run.exit_status == "failed" and "display crashed" in result.run.reason
    summary, _, _, tx, *_ = _read(tmp_path / "x.h5")
    assert summary["exit_status"] == "failed"
    assert any(chunk.startswith(b"x") for _, chunk in tx)


def test_protocol_file_errors_name_the_key(tmp_path, cli):
    bad = tmp_path / "bad.toml"
    bad.write_text('[controller]\nkp_per_m = "fast"\n')
    res = cli("control", "--device", SIM, "--protocol", bad, "--step", "-0.01",
              "-o", tmp_path / "b.h5")
    assert_one_line_error(res, 2, "controller.kp_per_m", "a finite number")
    bad.write_text("[controller]\nkp = 3.0\n")
    res = cli("control", "--device", SIM, "--protocol", bad, "--step", "-0.01",
              "-o", tmp_path / "b.h5")
    assert_one_line_error(res, 2, "unknown key 'controller.kp'")
