"""The simulated I-Support board: pressure dynamics, McKibben forces and the module's shape
against closed forms, slack strips, ground truth, the patterns' schedules and limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softlab.device import open_device
from softlab.errors import LimitError
from softlab.protocols import calibrate as pc
from softlab.rigs import load_rig

RIG = load_rig("isupport")
P_MAX = 400000


def _hold(commands, seconds=2.0, url="sim://isupport?seed=1&clock=virtual&noise=0", rate=100):
    with open_device(url) as dev:
        dev.start_stream(rate)
        out = []
        for cmd in commands:
            dev.set_targets(cmd)
            batches = []
            end = dev.clock.now() + seconds
            while dev.clock.now() < end - 1e-9:
                batches.append(dev.read_batch(min(0.2, end - dev.clock.now())))
                dev.keepalive()
            values = np.concatenate([b.values for b in batches])
            out.append({n: values[:, i] for i, n in enumerate(dev.channel_names)})
        plant = dev.link.transport.board.plant
    return out, plant


def test_mckibben_force_matches_tondu_lopez_closed_forms():
    from softlab.device.sim.isupport import mckibben_force

    g = RIG.geometry
    r0, a0 = g["mckibben_radius_m"], g["mckibben_braid_angle_rad"]
    p = np.array([1e5, 4e5])
    # at zero contraction: pi r0^2 P (3 cos^2 a0 - 1) / sin^2 a0 (Chou & Hannaford's form)
    zero = math.pi * r0**2 * p * (3 * math.cos(a0) ** 2 - 1) / math.sin(a0) ** 2
    np.testing.assert_allclose(mckibben_force(p, 0.0, r0, a0), zero, rtol=1e-12)
    assert np.all(zero < 0)                                # a0 > 54.7 deg: an extensor pushes
    # it stops pushing where the braid reaches 54.7 deg: (1 - c)^2 = 1 / (3 cos^2 a0)
    free = 1.0 - 1.0 / (math.sqrt(3.0) * math.cos(a0))
    assert mckibben_force(4e5, free, r0, a0) == pytest.approx(0.0, abs=1e-9)
    assert mckibben_force(4e5, free / 2, r0, a0) < 0 < mckibben_force(4e5, 0.2, r0, 0.7)


def test_one_actuator_bends_the_module_away_from_it_and_all_three_extend_it():
    (rest, one, all3), plant = _hold([[0, 0, 0], [P_MAX, 0, 0], [P_MAX, P_MAX, P_MAX]], 3.0)
    m = plant.module
    # at rest it hangs straight, stretched by its weight: z = L (1 + m g L / (2 EA))
    hang = RIG.geometry["length_m"] * (1 + 9.81 * m.mass * m.length / (2 * m.axial))
    assert rest["tip_z"][-1] == pytest.approx(hang, abs=1e-6)   # the wire's 1-um steps
    assert abs(rest["tip_x"][-1]) < 1e-6 and abs(rest["tip_y"][-1]) < 1e-6
    # Actuator 1 sits at 90 degrees and elongates: the tip swings away, toward -y, about 100 mm
    # (Table II's range), and not sideways
    assert -0.11 < one["tip_y"][-1] < -0.08 and abs(one["tip_x"][-1]) < 1e-6
    # all three extend it, straight
    assert 0.025 < all3["tip_z"][-1] - RIG.geometry["length_m"] < 0.06
    assert abs(all3["tip_x"][-1]) < 1e-6 and abs(all3["tip_y"][-1]) < 1e-6


def test_pressure_follows_its_target_through_the_valve_lag():
    with open_device("sim://isupport?clock=virtual&noise=0") as dev:
        plant = dev.link.transport.board.plant
        dev.set_targets([P_MAX, 0, 0])
        t0 = dev.clock.now()
        tau = RIG.actuators[0].parameters["time_constant_s"]
        for dt in (0.05, 0.1, 0.3):
            dev.clock.sleep(t0 + dt - dev.clock.now())
            plant.advance(dev.clock.now())
            assert plant.pressure[0] == pytest.approx(P_MAX * (1 - math.exp(-dt / tau)),
                                                      rel=1e-9)


def test_truth_paths_are_the_surface_curves_and_slack_plain_strips_read_unstrained():
    (rest, one), plant = _hold([[0, 0, 0], [P_MAX, 0, 0]], 3.0)
    # three surface curves 120 deg apart at one radius average to the centre line's length
    plain = np.mean([one[f"plain_strip_length{i}"][-1] for i in (1, 2, 3)])
    u, stretch, _, points, _ = plant.shape(np.array([[P_MAX, 0.0, 0.0]]))
    centre = np.sum(np.linalg.norm(np.diff(points[0], axis=0), axis=1))
    assert plain == pytest.approx(RIG.geometry["length_m"] * stretch[0], abs=1e-6)
    assert centre == pytest.approx(plain, rel=1e-3)
    # Strips 2 and 3 lie on the concave side: their paths are shorter than the strips ...
    for i in (2, 3):
        assert one[f"plain_strip_length{i}"][-1] < RIG.geometry["plain_rest_length_m"]
        # ... so they are slack: the resistance reads the strip's R0 (within one ADC step; at
        # rest the module's weight stretches them 0.25 %, 2.6 % below R0)
        assert one[f"plain_strip{i}"][-1] == pytest.approx(plant.r0[i - 1], rel=2e-3)
        assert rest[f"plain_strip{i}"][-1] < one[f"plain_strip{i}"][-1]
    # The stretched strip reads lower (Electrolycra's resistance falls as it stretches), and
    # the pre-stretched partners of the slack strips stay taut.
    assert one["plain_strip1"][-1] < 0.7 * rest["plain_strip1"][-1]
    for i in (2, 3):
        assert one[f"prestretched_strip_length{i}"][-1] > RIG.geometry[
            "prestretched_rest_length_m"]


def test_same_seed_same_samples_other_seed_other_noise():
    a, _ = _hold([[200000, 0, 100000]], 1.0, "sim://isupport?seed=3&clock=virtual")
    b, _ = _hold([[200000, 0, 100000]], 1.0, "sim://isupport?seed=3&clock=virtual")
    c, _ = _hold([[200000, 0, 100000]], 1.0, "sim://isupport?seed=4&clock=virtual")
    np.testing.assert_array_equal(a[0]["plain_strip1"], b[0]["plain_strip1"])
    np.testing.assert_array_equal(a[0]["tip_x"], c[0]["tip_x"])
    assert np.any(a[0]["plain_strip1"] != c[0]["plain_strip1"])


def test_pressures_beyond_the_supply_are_refused():
    with open_device("sim://isupport?clock=virtual") as dev:
        with pytest.raises(LimitError, match="outside its limits"):
            dev.set_targets([500000, 0, 0])
        with pytest.raises(LimitError):
            dev.set_targets([-1, 0, 0])


def test_pattern_schedules_follow_the_paper():
    p = pc.load_protocol("isupport-pattern1").params
    steps = pc.isupport_schedule("isupport-pattern1", p)
    # 3 repeats x (3 single actuators + all three) x (50 %, 100 %, 50 % + rest).
    assert len(steps) == 3 * 4 * 4
    assert steps[0] == ([200000, 0.0, 0.0], 2.0) and steps[1] == ([400000, 0.0, 0.0], 4.0)
    assert steps[12] == ([200000, 200000, 200000], 2.0)
    p2 = pc.load_protocol("isupport-pattern2").params
    pairs = [tuple(i for i, v in enumerate(s[0]) if v) for s in
             pc.isupport_schedule("isupport-pattern2", p2)[:12:4]]
    assert pairs == [(0, 1), (1, 2), (0, 2)]
    pb = {**pc.load_protocol("isupport-babbling").params, "duration_s": 5.0}
    babble = pc.isupport_schedule("isupport-babbling", pb)
    assert len(babble) == 50 and all(hold == 0.1 for _, hold in babble)
    values = np.array([s for s, _ in babble])
    assert values.min() >= 0 and values.max() <= P_MAX and len(np.unique(values)) > 100


def test_the_units_strips_sit_where_the_plant_says_not_where_the_rig_file_says():
    # Unit 3's strips (rest length, angle, radius) differ from the rig file's within its unit_*
    # sizes; the truth path is the surface curve at the unit's own offset: its length measured
    # here as the polyline of that curve, each rod segment cut in ten (exact points of the
    # piecewise-constant curvature), against the rig's nominal offset.
    from softlab.device.sim.isupport import STRIP_UNIT_ERRORS, strip_unit_errors
    from softlab.device.sim.squishy import integrate_backbone

    (one,), plant = _hold([[P_MAX, 0, 0]], 2.0, "sim://isupport?seed=1&unit=3&clock=virtual")
    strips = [c for c in RIG.channels if c.kind == "resistance"]
    errors = strip_unit_errors(RIG, 3, len(strips))
    g = RIG.geometry
    for name, size in STRIP_UNIT_ERRORS.items():
        assert np.all(np.abs(errors[name]) <= g[size]) and np.max(np.abs(errors[name])) > 0.2 * \
            g[size]
    table = plant.describe()
    nominal_angle = np.array([c.angle_rad for c in strips])
    np.testing.assert_allclose(table["strip angle"][0], nominal_angle)
    np.testing.assert_allclose(table["strip angle"][1], nominal_angle + errors["angle"])
    np.testing.assert_allclose(table["strip rest length"][1] - table["strip rest length"][0],
                               errors["rest"])
    assert RIG.channel("plain_strip1").angle_rad == nominal_angle[0]  # the estimators' value
    u, stretch, _, _, _ = plant.shape(np.array([[P_MAX, 0.0, 0.0]]), plant._guess)
    fine = np.repeat(u, 10, axis=1)
    frames, points = integrate_backbone(fine, np.eye(3)[None], plant.module.length / fine.shape[1])
    points = points * stretch[:, None, None]

    def polyline(angle, radius):
        offset = radius * np.array([np.cos(angle), np.sin(angle), 0.0])
        curve = points[0] + frames[0] @ offset
        return np.sum(np.linalg.norm(np.diff(curve, axis=0), axis=1))

    moved = 0.0
    for j, c in enumerate(strips):
        ours = polyline(table["strip angle"][1][j], table["strip radius"][1][j])
        truth = one[c.name.replace("strip", "strip_length")][-1]
        assert truth == pytest.approx(ours, abs=2e-6)
        moved = max(moved, abs(truth - polyline(nominal_angle[j], c.radius_m)))
    assert moved > 2e-4                      # the unit's attachment moves a bent strip's path
    # noise=0 is the ideal unit
    ideal = _hold([[0, 0, 0]], 0.1, "sim://isupport?unit=3&clock=virtual&noise=0")[1]
    np.testing.assert_array_equal(ideal.strip_angles, nominal_angle)
