"""Inverse kinematics: CC tendon arm (thesis eq 4.14) and the order-n growing robot (the
growing-robot paper)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softlab.errors import LimitError
from softlab.models import cc, continuous, ik
from softlab.rigs import load_rig

ARM = ik.TendonArm.from_rig(load_rig("sperling-arm"))
GROWING_RIG = load_rig("growing-robot")


def _configs(rng, n, max_bend=5.235987755982989):  # 300 deg
    ell = rng.uniform(0.12, 0.2, n)
    theta = rng.uniform(0.0, max_bend, n)
    phi = rng.uniform(-np.pi, np.pi, n)
    return theta / ell, phi, ell


# --- tendon arm -------------------------------------------------------------------------------
def test_tendon_ik_inverts_the_forward_model_at_every_bending_angle():
    rng = np.random.default_rng(1)
    kappa, phi, ell = _configs(rng, 5000)
    xyz = cc.tip(kappa, phi, ell)
    got_k, got_phi, got_ell, lengths = ik.tendon_lengths_from_tip(xyz, ARM.radius, ARM.angles)
    np.testing.assert_allclose(got_ell, ell, rtol=1e-9)
    np.testing.assert_allclose(got_k * got_ell, kappa * ell, atol=1e-9)  # up to 300 degrees
    want = cc.lengths_from_config(kappa, phi, ell, ARM.radius, ARM.angles)
    np.testing.assert_allclose(lengths, want, atol=1e-12)
    sol = ARM.solve(xyz, check=False)
    assert np.max(sol.residual_m) < 1e-12


def test_tendon_lengths_are_thesis_eq_4_14_and_invert_with_eqs_4_11_to_4_13():
    # Tendons at 90, 210, 330 degrees (the thesis's phi_i), delta = tendon radius.
    delta = 0.016
    angles = np.radians([90.0, 210.0, 330.0])
    kappa, phi, ell = 4.0, 0.7, 0.18
    xyz = cc.tip(kappa, phi, ell)
    _, _, _, l_i = ik.tendon_lengths_from_tip(xyz, delta, angles)
    np.testing.assert_allclose(l_i, ell * (1 - kappa * delta * np.cos(angles - phi)), atol=1e-14)
    l1, l2, l3 = l_i
    k_thesis = 2 * math.sqrt(l1**2 + l2**2 + l3**2 - l1 * l2 - l1 * l3 - l2 * l3) / (
        delta * (l1 + l2 + l3))
    # eq 4.12 as printed: atan2(l2 + l3 - 2 l1, sqrt(3) (l2 - l3)) = atan2(3 t d sin phi,
    # 3 t d cos phi) with t = kappa ell, d = delta.
    phi_thesis = math.atan2(l2 + l3 - 2 * l1, math.sqrt(3) * (l2 - l3))
    assert k_thesis == pytest.approx(kappa, rel=1e-9)
    assert phi_thesis == pytest.approx(phi, abs=1e-9)
    assert (l1 + l2 + l3) / 3 == pytest.approx(ell, rel=1e-12)


def test_beyond_90_degrees_where_the_thesis_eq_4_10_fails():
    kappa, phi, ell = 12.0, -2.0, 0.17  # 117 degrees of bending
    xyz = cc.tip(kappa, phi, ell)
    sol = ARM.solve(xyz, check=False)
    assert sol.bending_angle == pytest.approx(kappa * ell)
    assert sol.ell == pytest.approx(ell)
    # arcsin(z kappa) / kappa gives the supplementary arc, not this one.
    assert math.asin(xyz[2] * kappa) / kappa != pytest.approx(ell, rel=1e-3)


def test_counts_from_the_spool_and_counts_per_revolution():
    # 298 counts per turn of a 5 mm spool: 2 pi 5 mm of tendon.
    assert ik.counts_from_travel(2 * math.pi * 0.005, 0.005, 298.0) == pytest.approx(298.0)
    np.testing.assert_allclose(ARM.travel_per_count, 2 * math.pi * 0.005 / 298)
    xyz = cc.tip(5.0, 1.2, 0.18)
    sol = ARM.solve(xyz)
    np.testing.assert_array_equal(sol.counts, np.rint(sol.travel / ARM.travel_per_count))
    assert sol.counts.dtype == np.int64
    # The counters' resolution (0.105 mm of tendon) shows in the quantized tip, not the model.
    assert sol.residual_m < 1e-12 < sol.quantization_m < 2e-3


def test_limits_come_from_the_rig():
    np.testing.assert_allclose(ARM.travel_limits, [[0.0, 0.040]] * 3)  # narrower than 400 counts
    np.testing.assert_allclose(ARM.count_limits, [[-20.0, 400.0]] * 3)
    np.testing.assert_allclose(ARM.max_speed, 0.030)  # 6 rad/s on a 5 mm spool
    fenced = ik.TendonArm.from_rig(load_rig("sperling-arm"), max_travel_m=0.04)
    np.testing.assert_allclose(fenced.travel_limits[:, 1], 0.04)


def test_vectorized_over_leading_axes():
    rng = np.random.default_rng(2)
    kappa, phi, ell = _configs(rng, 24, max_bend=1.0)
    xyz = cc.tip(kappa, phi, ell).reshape(2, 3, 4, 3)
    sol = ARM.solve(xyz, check=False)
    assert sol.lengths.shape == (2, 3, 4, 3) and sol.counts.shape == (2, 3, 4, 3)
    assert sol.kappa.shape == (2, 3, 4) and sol.residual_m.shape == (2, 3, 4)


def test_a_tendon_cannot_push_target_above_the_slack_arm_refused_naming_it():
    with pytest.raises(LimitError, match=r"target 2 .*tendon1 would have to be 210\.0 mm long"):
        ARM.solve([[0.0, 0.0, 0.19], [0.0, 0.0, 0.21]])
    # Bending with no tendon pulled in: the outer tendons would have to lengthen.
    with pytest.raises(LimitError, match="longer than the slack arm"):
        ARM.solve(cc.tip(3.0, 0.0, 0.2))


def test_too_much_travel_is_refused_naming_target_tendon_and_limit():
    fenced = ik.TendonArm.from_rig(load_rig("sperling-arm"), max_travel_m=0.040)
    target = cc.tip(10.0, 0.0, 0.157)  # tendon1 needs 43 mm, tendon3 64 mm
    with pytest.raises(LimitError, match=r"point A .*tendon1 would have to be pulled in "
                                         r"[0-9.]+ mm, beyond its limit of 40\.0 mm"):
        fenced.check(fenced.solve(target[None], check=False), labels=["point A"])


def test_non_finite_target_is_bad_input():
    with pytest.raises(Exception, match="not a finite point"):
        ARM.solve([0.0, np.nan, 0.1])


def test_tendon_ik_solves_100k_targets_in_one_call():
    # How fast: benchmarks/bench_checks.py (vectorized against one at a time, in machine units).
    rng = np.random.default_rng(3)
    kappa, phi, ell = _configs(rng, 100_000, max_bend=1.5)
    xyz = cc.tip(kappa, phi, ell)
    sol = ARM.solve(xyz, check=False)
    assert sol.counts.shape == (100_000, 3)
    few = ARM.solve(xyz[:5], check=False)  # the batch solves each target as a lone one would
    np.testing.assert_array_equal(sol.counts[:5], few.counts)


# --- growing robot -----------------------------------------------------------------------------
def test_growing_robot_reads_eq_4_and_its_limits_from_the_rig():
    robot = ik.GrowingRobot.from_rig(GROWING_RIG)
    assert robot.order == 2 and robot.shortening_slope == 0.10
    assert robot.pull_gain == (-1.079, 0.640, 5.576)
    assert robot.length_limits == (0.5, 1.23) and robot.pull_limits == (0.0, 10.0)
    assert robot.pull_per_angle(1.0) == pytest.approx(-1.079 + 0.640 + 5.576)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_growing_ik_recovers_length_and_angle_to_1e_9(order):
    robot = ik.GrowingRobot(order=order, shortening_slope=0.1, pull_gain=(-1.079, 0.64, 5.576))
    rng = np.random.default_rng(order)
    length0 = rng.uniform(0.5, 1.2, 400)
    theta = rng.uniform(0.0, np.pi / 2, 400)
    xy = robot.forward(length0, theta)
    sol = robot.solve(xy)
    np.testing.assert_allclose(sol.theta, theta, atol=1e-9)
    np.testing.assert_allclose(sol.length0, length0, atol=1e-9)
    assert np.max(sol.residual_m) <= 1e-9
    np.testing.assert_allclose(sol.pull, robot.pull_per_angle(length0) * theta, atol=1e-8)
    np.testing.assert_allclose(sol.sharpness,
                               continuous.sharpness(order, theta, length0 - 0.1 * theta),
                               rtol=1e-7, atol=1e-9)


def test_chord_angle_derivative_matches_finite_differences():
    theta = np.linspace(0.01, np.pi / 2, 50)
    for n in (2, 3, 4):
        c_n, s_n = ik._unit_tip(n, theta)
        d_c, d_s = ik._unit_tip_derivative(n, theta, c_n, s_n)
        h = 1e-6
        c_p, s_p = ik._unit_tip(n, theta + h)
        c_m, s_m = ik._unit_tip(n, theta - h)
        np.testing.assert_allclose(d_c, (c_p - c_m) / (2 * h), atol=1e-8)
        np.testing.assert_allclose(d_s, (s_p - s_m) / (2 * h), atol=1e-8)
    # n = 2 at 90 degrees: the Fresnel integrals at z = 1, C(1)/S(1).
    assert math.degrees(ik.chord_angle(2, np.pi / 2)) == pytest.approx(29.3337, abs=1e-3)


def test_growing_ik_is_deterministic_per_target():
    # How fast one target solves: benchmarks/bench_checks.py and bench_motion.py.
    robot = ik.GrowingRobot.from_rig(GROWING_RIG)
    target = robot.forward(np.array([0.9]), np.array([1.1]))
    first = robot.solve(target)
    for _ in range(20):
        again = robot.solve(target)
        assert again.theta == first.theta and again.length0 == first.length0
    np.testing.assert_allclose(first.theta, 1.1, atol=1e-9)
    np.testing.assert_allclose(first.length0, 0.9, atol=1e-9)


def test_growing_target_outside_the_steerable_sector_is_refused():
    robot = ik.GrowingRobot.from_rig(GROWING_RIG)
    with pytest.raises(LimitError, match=r"target 1 .*45\.0 deg off the straight body.*29\.3"):
        robot.solve([0.5, 0.5])
    with pytest.raises(LimitError, match="off the straight body"):
        robot.solve([0.8, -0.1])  # steering bends toward +y only
    sol = robot.solve([0.5, 0.5], check=False)  # no silent best effort: NaN, not a guess
    assert np.isnan(sol.theta)


def test_growing_target_needing_a_longer_reel_is_refused():
    robot = ik.GrowingRobot.from_rig(GROWING_RIG)
    with pytest.raises(LimitError, match=r"L0 = 1526\.0 mm, outside the length motor's limits"):
        robot.solve([1.5, 0.1])
    with pytest.raises(LimitError, match=r"target 2 .*limits \[500, 1230\]"):
        robot.solve([[0.8, 0.2], [0.3, 0.0]])


def test_growing_paper_bound_l0_at_most_twice_the_distance():
    robot = ik.GrowingRobot(order=2, shortening_slope=0.1, pull_gain=(0.0, 0.0, 5.0))
    xy = robot.forward(np.array([0.25]), np.array([1.5]))  # short body, sharply steered
    distance = float(np.hypot(*xy[0]))
    assert 0.25 > 2 * distance
    with pytest.raises(LimitError, match=r"\|p\| <= L0 <= 2\|p\|"):
        robot.solve(xy)
