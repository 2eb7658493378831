"""The simulated growing robot: motors in closed form, an inflated-beam elastica, a tracker."""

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


def _plant(noise=0.0):
    from softlab.device.sim.growing_robot import GrowingRobot

    return GrowingRobot(RIG, np.random.default_rng(0), noise=noise)


def test_without_friction_the_body_bends_into_the_beam_theory_arc():
    """No bench or pocket friction, uniform EI: a constant moment T r, a circular arc of tip
    angle T r L / EI, shortened to L = L0 (1 - T / EA) (Euler-Bernoulli, exact for large angles)."""
    from softlab.device.sim.growing_robot import BodyParameters, solve_body

    body = BodyParameters(cable_offset=0.03, stiffness=0.05, base_stiffening=0.0,
                          base_length=0.1, bench_friction=0.0, pocket_friction=0.0,
                          axial_stiffness=120.0, max_tension=5.0)
    length0 = np.array([0.5, 1.0])
    tension = np.linspace(0.0, 3.0, 7)
    tips, lengths = solve_body(length0, tension, body, nodes=200)
    length = length0[:, None] * (1.0 - tension / 120.0)
    np.testing.assert_allclose(lengths, length, rtol=1e-12)
    theta = tension * 0.03 * length / 0.05
    np.testing.assert_allclose(tips[..., 2], theta, rtol=1e-6, atol=1e-12)
    safe = np.where(theta == 0, 1.0, theta)
    x = np.where(theta == 0, length, length * np.sin(theta) / safe)
    y = np.where(theta == 0, 0.0, length * (1.0 - np.cos(theta)) / safe)
    np.testing.assert_allclose(tips[..., 0], x, atol=2e-5 * length.max())
    np.testing.assert_allclose(tips[..., 1], y, atol=2e-5 * length.max())


def _sweep(plant, length0, count=20):
    """Tip (x, y, theta, L0) of ``count`` cable pulls from straight to 90 deg at a length L0."""
    grow = (length0 - G["length_at_zero_count_m"]) / (
        GROW["growth_per_payout_ratio"] * GROW["spool_radius_m"])
    motor = np.linspace(0.0, 12.0, 400)
    pose = plant.pose(np.column_stack([motor, np.full(400, grow)]))
    top = motor[np.argmax(pose[:, 2] >= math.pi / 2)]
    motor = np.linspace(0.0, top, count)
    return plant.pose(np.column_stack([motor, np.full(count, grow)]))


def test_the_papers_fit_on_the_twin_shows_table_i_best_order_per_length():
    """The growing-robot paper's method (continuous.fit, orders 1-3, 20 poses from 0 to 90 deg per
    length): order 1 best at 0.526 m, order 2 at 0.792, 0.987 and 1.23 m (Table I), with the best
    order's error 1-10 % of L0 (the paper: 2.88, 5.00, 1.42, 3.42 %)."""
    plant = _plant()
    best, errors = [], []
    for length0 in G["test_lengths_m"]:
        pose = _sweep(plant, length0)
        assert pose[-1, 2] == pytest.approx(math.pi / 2, abs=0.02)
        fit = continuous.fit(pose[:, :3], orders=(1, 2, 3))
        best.append(fit.order)
        errors.append(fit.relative_error)
        # the body shortens as it steers, about linearly (Fig. 3 f-i): K > 0
        assert 0.01 < fit.K < 0.08
    assert best == [int(n) for n in G["best_order_per_length_count"]]
    assert all(0.01 < e < 0.10 for e in errors), errors


def test_growing_then_steering_the_tracker_shows_the_bodys_pose():
    data = _stream("sim://growing-robot?clock=virtual&noise=0",
                   [("set_speeds", [0.0, 1.0], 3.0), ("set_speeds", [0.6, 0.0], 2.0),
                    ("set_speeds", [0.0, 0.0], 1.0)])
    # Growth: full speed for 3 s (the lag lost when starting is regained coasting to a stop).
    theta = GROW["max_speed_rad_per_s"] * 3.0
    expected = theta * GROW["counts_per_rev"] / (2 * math.pi)
    assert data["length_count"][-1] == pytest.approx(expected, abs=3)
    counts = np.array([[data["steering_count"][-1], data["length_count"][-1]]])
    pose = _plant().pose(counts * 2 * math.pi / STEER["counts_per_rev"])[0]
    # Still: the tracker shows the body's pose (to the counters' quantization).
    assert data["tip_x"][-1] == pytest.approx(pose[0], abs=2e-4)
    assert data["tip_y"][-1] == pytest.approx(pose[1], abs=2e-4)
    assert data["tip_theta"][-1] == pytest.approx(pose[2], abs=1e-3)
    assert 0.5 < pose[2] < math.pi / 2   # a real bend, within the paper's tested 0-90 deg
    # The body shortens as it steers: the tip is inside the L0 circle.
    assert math.hypot(pose[0], pose[1]) < pose[3] - 0.01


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


def test_released_the_bench_friction_turns_round_by_twice_its_moment():
    """Pulled to 10 N and released to T, the body is more bent than pulled to T: at the base
    the friction's moment changes sign, EI (kappa_released - kappa_pulled) = M_pulled +
    M_released, and on a sideways-sliding arc of tip angle phi, M = q (1 - cos phi) L^2 / phi^2
    (q L^2 / 2 when straight). No pocket friction: the cable's moment is T r on both."""
    from dataclasses import replace

    from softlab.device.sim.growing_robot import body_parameters, solve_body

    body = replace(body_parameters(RIG), pocket_friction=0.0)
    length0 = np.array([0.5])
    tension = np.linspace(0.0, 10.0, 121)
    tips, lengths, kappa = solve_body(length0, tension, body, states=True)
    down = np.linspace(10.0, 3.0, 43)[None, :]
    back, back_lengths, kappa_back = solve_body(length0, down, body, start=kappa[:, -1],
                                                states=True)
    pulled = int(np.argmin(np.abs(tension - 3.0)))
    assert tension[pulled] == pytest.approx(3.0) and back_lengths[0, -1] == pytest.approx(
        lengths[0, pulled], rel=1e-12)
    length = lengths[0, pulled]
    s0 = 0.5 * length / 80                        # the first node's midpoint
    ei0 = body.stiffness * (1.0 + body.base_stiffening * math.exp(-s0 / body.base_length))

    def moment(phi):
        return body.bench_friction * (1.0 - math.cos(phi)) * length**2 / phi**2

    phi_pulled, phi_released = tips[0, pulled, 2], back[0, -1, 2]
    assert phi_released > phi_pulled + 0.1        # hysteresis: more bent on the way back
    gap = ei0 * (kappa_back[0, -1, 0] - kappa[0, pulled, 0])
    assert gap == pytest.approx(moment(phi_pulled) + moment(phi_released), rel=0.03)
    # about twice q L^2 / 2 (the arcs are 0.5-0.7 rad: within 4 %)
    assert gap == pytest.approx(body.bench_friction * length**2, rel=0.06)
    # the base slides back (it does not stick at 10 N's curvature)
    assert kappa_back[0, -1, 0] < 0.9 * kappa[0, -1, 0]


def test_the_tracker_shows_the_pull_release_hysteresis():
    """Pulled, then released to the same count: the tip is elsewhere (more bent near the base),
    and the pose is continuous through the turn."""
    plant = _plant()
    grow = (0.526 - G["length_at_zero_count_m"]) / (GROW["growth_per_payout_ratio"]
                                                    * GROW["spool_radius_m"])
    motor = np.r_[np.linspace(0.0, 9.0, 91), np.linspace(9.0, 0.0, 91)[1:]]
    angles = np.column_stack([motor, np.full(len(motor), grow)])
    pulled = STEER["spool_radius_m"] * motor
    pose = plant.pose(angles, np.maximum.accumulate(pulled))
    loading = plant.pose(angles)
    np.testing.assert_array_equal(pose[:91], loading[:91])       # pulled: the pulled branch
    back = slice(91, None)
    gap = pose[back, 1] - loading[back, 1]          # released: more bent, the more released
    assert np.all(gap[:-1] > 0) and np.all(gap[20:-1] > 0.005) and gap.max() > 0.02
    assert np.max(np.abs(np.diff(pose[85:97, :3], axis=0))) < 0.02    # no jump at the turn
    assert pose[-1, 2] > 0.03                     # the bench friction holds a residual bend
    # pulled again from slack: from the residual bend back to the pulled branch at the turn
    again = np.linspace(0.0, 9.0, 91)
    angles = np.column_stack([again, np.full(91, grow)])
    reload = plant.pose(angles, np.full(91, pulled.max()), np.zeros(91))
    np.testing.assert_allclose(reload[0], pose[-1], atol=1e-12)
    np.testing.assert_allclose(reload[-1], loading[90], atol=1e-12)
    between = np.abs(reload[1:-1, 1] - loading[1:90, 1])
    assert np.all(between <= np.abs(pose[-1, 1] - loading[0, 1]) + 1e-12)


def test_the_trackers_history_is_the_loop_over_its_frames():
    """The tracker's turn (most cable pulled at this length) and low (least since) are the
    plain loop's, across batches, restarting when the body grows."""
    plant = _plant()
    hz = G["truth_rate_hz"]
    rng = np.random.default_rng(5)
    frames = np.arange(240)
    steer = np.abs(np.cumsum(rng.normal(0.0, 0.4, 240)))
    grow = np.where(frames < 150, 300.0, 420.0)
    table = np.column_stack([steer, grow])
    plant.motor_angles = lambda t: table[np.round(np.asarray(t) * hz).astype(int)]
    got = np.concatenate([plant._tracker(frames[:100] / hz), plant._tracker(frames[100:] / hz)])
    turn, low, length = [], [], None
    for s, g in zip(steer * STEER["spool_radius_m"], grow, strict=True):
        if g != length:
            top, least, length = s, s, g
        if s > top:
            top, least = s, s
        least = min(least, s)
        turn.append(top)
        low.append(least)
    expected = plant.pose(table, np.array(turn), np.array(low))[:, :3]
    names = [c.name for c in RIG.truth]
    for j, name in enumerate(("tip_x", "tip_y", "tip_theta")):
        np.testing.assert_allclose(got[:, names.index(name)], expected[:, j], atol=1e-12)
