"""The simulated growing robot: motors in closed form, seed 004's model, a 120 Hz tracker."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softlab.device import open_device
from softlab.models import continuous
from softlab.rigs import load_rig

RIG = load_rig("growing-robot")
G = RIG.geometry
STEER = RIG.actuator("steering").parameters
GROW = RIG.actuator("length").parameters


def _stream(url, steps, rate=100):
    """Stream while executing (method, args, seconds) steps; returns a dict of columns."""
    with open_device(url) as dev:
        dev.start_stream(rate)
        batches = []
        for method, args, seconds in steps:
            if method is not None:
                getattr(dev, method)(args)
            end = dev.clock.now() + seconds
            while dev.clock.now() < end - 1e-9:
                batches.append(dev.read_batch(min(0.2, end - dev.clock.now())))
                dev.keepalive()
        names = dev.channel_names
        dev.stop_all()
    values = np.concatenate([b.values for b in batches])
    out = {n: values[:, i] for i, n in enumerate(names)}
    out["t"] = np.concatenate([b.board_time for b in batches])
    return out


def _model_pose(steer_counts, length_counts):
    """Seed 004's chain by hand: counters -> L0, eq (4) -> theta, L(theta), c, tip."""
    length0 = G["length_at_zero_count_m"] + GROW["growth_per_payout_ratio"] * (
        length_counts * 2 * math.pi * GROW["spool_radius_m"] / GROW["counts_per_rev"])
    motor = steer_counts * 2 * math.pi / STEER["counts_per_rev"]
    gain = (G["cable_pull_gain_quadratic_per_m2"] * length0**2
            + G["cable_pull_gain_linear_per_m"] * length0 + G["cable_pull_gain_ratio"])
    theta = np.maximum(motor, 0) / gain
    length = length0 - G["shortening_slope_m_per_rad"] * theta
    n = int(G["curvature_order_count"])
    return continuous.tip(n, math.factorial(n) * theta / length**n, length)


def test_growing_then_steering_follows_the_order_n_model_with_eq_4():
    data = _stream("sim://growing-robot?clock=virtual&noise=0",
                   [("set_speeds", [0.0, 1.0], 3.0), ("set_speeds", [0.6, 0.0], 2.0),
                    ("set_speeds", [0.0, 0.0], 1.0)])
    # Growth: full speed for 3 s (the lag lost when starting is regained coasting to a stop).
    theta = GROW["max_speed_rad_per_s"] * 3.0
    expected = theta * GROW["counts_per_rev"] / (2 * math.pi)
    assert data["length_count"][-1] == pytest.approx(expected, abs=3)
    pose = _model_pose(data["steering_count"][-1], data["length_count"][-1])
    # Still: the tracker shows the model's pose (to the counters' quantization).
    assert data["tip_x"][-1] == pytest.approx(pose[0], abs=2e-4)
    assert data["tip_y"][-1] == pytest.approx(pose[1], abs=2e-4)
    assert data["tip_theta"][-1] == pytest.approx(pose[2], abs=1e-3)
    assert 0.5 < pose[2] < math.pi / 2   # a real bend, within the model's tested 0-90 deg
    # The body shortens as it steers: L = L0 - K theta (the tip is inside the L0 circle).
    length0 = G["length_at_zero_count_m"] + GROW["growth_per_payout_ratio"] * GROW[
        "spool_radius_m"] * data["length_count"][-1] * 2 * math.pi / GROW["counts_per_rev"]
    assert math.hypot(pose[0], pose[1]) < length0 - G["shortening_slope_m_per_rad"] * pose[2] + 1e-9


def test_tracker_frames_arrive_at_120_hz_whatever_the_sample_rate():
    data = _stream("sim://growing-robot?clock=virtual&noise=0",
                   [("set_speeds", [0.0, 1.0], 1.0)], rate=600)
    changes = np.flatnonzero(np.diff(data["tip_x"]) != 0) + 1
    # While growing, tip_x changes exactly at tracker frames: once per 1/120 s, not per sample.
    assert len(changes) == pytest.approx(120 * 1.0, abs=3)
    frames = np.floor(data["t"] * 120 + 1e-3)   # board times are rounded to 1 us
    assert np.all(np.diff(frames)[changes - 1] >= 1)


def test_length_stops_at_its_limit_and_targets_are_reached():
    data = _stream("sim://growing-robot?clock=virtual&noise=0",
                   [("set_speeds", [0.0, 1.0], 25.0)])
    top = RIG.actuator("length").limits["length_m"][1]
    assert data["tip_x"][-1] == pytest.approx(top, abs=1e-4)
    data = _stream("sim://growing-robot?clock=virtual&noise=0",
                   [("set_targets", [1500, 8000], 4.0)])
    assert data["steering_count"][-1] == pytest.approx(1500, abs=2)
    assert data["length_count"][-1] == pytest.approx(8000, abs=2)


def test_same_seed_same_samples_noise_only_on_the_tracker():
    steps = [("set_speeds", [0.3, 0.5], 1.0)]
    a = _stream("sim://growing-robot?clock=virtual&seed=3", steps)
    b = _stream("sim://growing-robot?clock=virtual&seed=3", steps)
    c = _stream("sim://growing-robot?clock=virtual&noise=0", steps)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    np.testing.assert_array_equal(a["steering_count"], c["steering_count"])
    noise = a["tip_x"] - c["tip_x"]
    assert 0.5e-4 < np.std(noise) < 4e-4
