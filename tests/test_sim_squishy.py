"""The simulated Squishy: pressure, shape, light, IMUs, tracker rate, contacts, commands."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softlab.device import open_device
from softlab.device.sim.squishy import (
    SEGMENTS,
    Squishy,
    euler_zyx,
    integrate_backbone,
    planar_backbone,
)
from softlab.errors import ProtocolError
from softlab.models import cc, discs
from softlab.numerics.contact import DIRECTION_ANGLES, FEATURES
from softlab.protocols.contact import wire_targets
from softlab.rigs import load_rig

RIG = load_rig("squishy")
P0, PMAX = 6894.757, 20684.271
L = RIG.geometry["length_m"]


def _run(url, steps, rate=5):
    """Stream while executing (targets or None, seconds) steps with keepalives; dict of arrays."""
    with open_device(url) as dev:
        dev.start_stream(rate)
        batches = []
        for targets, seconds in steps:
            if targets is not None:
                dev.set_targets(targets)
            t = 0.0
            while t < seconds - 1e-9:
                batches.append(dev.read_batch(min(0.2, seconds - t)))
                dev.keepalive()
                t += 0.2
        names = dev.channel_names
        plant = dev.link.transport.board.plant
    values = np.concatenate([b.values for b in batches])
    out = {n: values[:, i] for i, n in enumerate(names)}
    out["board_time"] = np.concatenate([b.board_time for b in batches])
    return out, plant


def test_same_seed_same_samples_other_seed_other_noise_same_shape():
    steps = [(wire_targets(RIG, 13789.514), 2.0),
             (wire_targets(RIG, 13789.514, 3, DIRECTION_ANGLES["W"], 0.012), 2.0)]
    a, _ = _run("sim://squishy?seed=4&clock=virtual", steps)
    b, _ = _run("sim://squishy?seed=4&clock=virtual", steps)
    c, _ = _run("sim://squishy?seed=5&clock=virtual", steps)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    np.testing.assert_array_equal(a["disc2_z"][:10], c["disc2_z"][:10])  # free space: same
    assert np.any(a["photocell3"] != c["photocell3"])  # noise differs
    assert np.any(a["disc4_y"][-5:] != c["disc4_y"][-5:])  # so does where the push lands


def test_free_space_follows_the_tuned_rod_not_quite_the_discs_model():
    data, plant = _run("sim://squishy?seed=1&clock=virtual&noise=0",
                       [(None, 1.0), (wire_targets(RIG, PMAX), 4.0)])
    # boots at the initial state, then the chamber approaches its target (tau = 0.3 s)
    assert data["chamber_pressure"][0] == pytest.approx(P0, abs=130)
    assert data["chamber_pressure"][-1] == pytest.approx(PMAX, abs=130)
    # the ADC's 10-bit steps of the 0.5-4.5 V sensor: 122.2 Pa
    step = 5.0 / 1023 * 100000.0 / 4.0
    np.testing.assert_allclose((data["chamber_pressure"] + 12500.0) / step,
                               np.round((data["chamber_pressure"] + 12500.0) / step), atol=1e-3)
    r, a = data["curve_radius"], data["turning_angle"]
    # the rod's parameters are tuned to R0 = 0.140 m, alpha0 = 1.5 deg at 1 psi and R = 0.160 m,
    # alpha = 9.5 deg at 3 psi (the arc from the base through disc 4; the rig file)
    assert r[0] == pytest.approx(0.140, abs=2e-4) and a[0] == pytest.approx(math.radians(1.5),
                                                                            abs=2e-4)
    assert r[-1] == pytest.approx(0.160, rel=1e-3) and a[-1] == pytest.approx(math.radians(9.5),
                                                                              rel=1e-3)
    # the true discs are not the PCC discs of (R, alpha): the weight and the twist bend the
    # body off the arc by 0.8-4.3 mm (the paper's own errors are 1.7-2.4 mm; disc 3 at 1 psi
    # was > 2 mm before issue 21's geometric pressure arm and 10x stiffer wall, which sags less)
    ideal = discs.disc_centres(r, a, L)
    gaps = []
    for i in range(4):
        true = np.column_stack([data[f"disc{i + 1}_{k}"] for k in "xyz"])
        gaps.append(np.linalg.norm(true - ideal[:, i], axis=1))
    gaps = np.array(gaps)
    assert gaps.max() < 0.005 and gaps[2].min() > 0.0005
    assert np.linalg.norm([data["disc1_x"], data["disc1_y"], data["disc1_z"]]) == 0.0


def test_the_tracker_reports_at_5_hz():
    data, _ = _run("sim://squishy?seed=1&clock=virtual", [(None, 2.0)], rate=20)
    finite = np.isfinite(data["disc4_x"])
    assert np.all(np.isfinite(data["photocell1"]))
    # the first sample of each 0.2-s tracker frame carries it, the others NaN
    frames = np.floor(data["board_time"] * 5 + 1e-9)
    first = np.r_[True, np.diff(frames) > 0]
    np.testing.assert_array_equal(finite, first)
    assert 10 <= finite.sum() <= 11 and len(finite) == 40
    every, _ = _run("sim://squishy?seed=1&clock=virtual", [(None, 2.0)], rate=5)
    assert np.all(np.isfinite(every["disc4_x"]))


def test_imus_roll_pitch_stable_yaw_drifts_imu2_pitch_mirrors_imu1_roll():
    data, plant = _run("sim://squishy?seed=3&clock=virtual", [(None, 120.0)], rate=2)
    # free space: IMU 1's pitch is the tip tangent's elevation (its bending past 90 deg)
    frames, _, _ = plant.shape(np.array([P0]), np.zeros(1), None)
    expected_pitch = -math.asin(frames[0, -1, 2, 2])   # the tip tangent's elevation
    assert np.median(data["imu1_pitch"]) == pytest.approx(expected_pitch, abs=math.radians(1.0))
    # its roll is the cap's twist seen about the tangent (2 deg here), to its mount error
    _, _, roll = euler_zyx(frames[:, -1] @ plant.imu1_in_tip)
    assert np.median(data["imu1_roll"]) == pytest.approx(roll[0], abs=math.radians(0.5))
    assert math.radians(0.5) < abs(roll[0]) < math.radians(4.0)
    # 1/16 deg steps
    lsb = math.pi / 2880
    np.testing.assert_allclose(data["imu1_roll"] / lsb, np.round(data["imu1_roll"] / lsb),
                               atol=1e-3)
    # yaw drifts 0.5-2 deg/min; roll and pitch do not
    span = data["board_time"][-1] - data["board_time"][0]
    rate = abs(np.polyfit(data["board_time"], np.unwrap(data["imu1_yaw"]), 1)[0]) * 60
    assert math.radians(0.3) < rate < math.radians(2.5)
    # (a fitted trend over 2 min of 0.8-deg noise is 0.18 deg rms: the bound was 0.2 deg at
    # 0.1-deg noise)
    assert abs(np.polyfit(data["board_time"], data["imu1_pitch"], 1)[0]) * span < math.radians(
        0.6)
    # IMU 2 sits 90 deg about IMU 1's z: its pitch reads minus IMU 1's roll (to mount errors)
    pushed, _ = _run("sim://squishy?seed=3&clock=virtual",
                     [(wire_targets(RIG, P0, 2, DIRECTION_ANGLES["E"], 0.009), 3.0)])
    last = slice(-5, None)
    np.testing.assert_allclose(pushed["imu2_pitch"][last], -pushed["imu1_roll"][last],
                               atol=math.radians(1.2))
    assert abs(pushed["imu1_roll"][-1] - roll[0]) > math.radians(3)   # the push rolls the cap


def test_a_push_moves_the_disc_toward_its_centre_by_about_the_bending_depth():
    rig_disc = 3
    for direction in "EWSN":
        angle = DIRECTION_ANGLES[direction]
        data, plant = _run("sim://squishy?seed=7&clock=virtual&noise=0",
                           [(wire_targets(RIG, PMAX), 3.0),
                            (wire_targets(RIG, PMAX, rig_disc, angle, 0.010), 2.0)])
        before = np.array([data[f"disc3_{k}"][14] for k in "xyz"])
        after = np.array([data[f"disc3_{k}"][-1] for k in "xyz"])
        # the free disc frame at disc 3: column 0 South, column 1 West
        frame = discs.disc_frames(data["curve_radius"][14], data["turning_angle"][14], L)[2]
        inward = -(math.cos(angle) * frame[:3, 0] + math.sin(angle) * frame[:3, 1])
        moved = after - before
        contact = plant.contact
        s_c, actual = contact[2], contact[3]
        # the push lands near disc 3 (jitter: a few mm, a few degrees)
        assert abs(s_c - plant.disc_s[2]) <= 0.0201 and abs(actual - angle) < math.radians(30)
        along = moved @ inward
        assert along > 0.0
        # the share of the depth not spent denting the wall bends the body (at 20.68 kPa the
        # dent takes ~10 %); the disc moves about that much (linear statics, exact kinematics)
        assert 0.5 * 0.009 < np.linalg.norm(moved) < 1.6 * 0.009


def test_each_label_changes_the_features_its_own_way():
    """Mean feature change of each label, two trials each: far apart compared to the spread."""
    signatures = {}
    for label_disc in (2, 3, 4):
        for direction in "EWSN":
            trials = []
            for seed in (11, 12):
                data, _ = _run(f"sim://squishy?seed={seed}&clock=virtual",
                               [(wire_targets(RIG, 13789.514), 3.0),
                                (wire_targets(RIG, 13789.514, label_disc,
                                              DIRECTION_ANGLES[direction], 0.004 * label_disc),
                                 2.0)])
                x = np.column_stack([data[f] for f in FEATURES])
                trials.append(x[-4:].mean(axis=0) - x[10:14].mean(axis=0))
            signatures[f"{label_disc}{direction}"] = np.array(trials)
    scale = np.std(np.concatenate(list(signatures.values())), axis=0)
    means = {k: v.mean(axis=0) / scale for k, v in signatures.items()}
    labels = list(means)
    nearest = min(np.linalg.norm(means[a] - means[b]) for i, a in enumerate(labels)
                  for b in labels[i + 1:])
    spread = max(np.linalg.norm((v[0] - v[1]) / scale) for v in signatures.values())
    assert nearest > 0.1
    assert spread > 0.0  # the trials differ: the task is not trivially separable


def test_commands_out_of_range_are_refused_by_the_board():
    with open_device("sim://squishy?clock=virtual") as dev:
        with pytest.raises(ProtocolError, match="error 3"):
            dev.set_targets([30000, 0, 0, 0])          # above 3 psi
        with pytest.raises(ProtocolError, match="error 3"):
            dev.set_targets([10000, 1, 0, 100])        # disc 1 is the bench
        with pytest.raises(ProtocolError, match="error 2"):
            dev.set_targets([10000, 2])                # one value or four
        with pytest.raises(ProtocolError, match="error 1"):
            dev.set_speeds([0.5, 0, 0, 0])             # no speed-controlled actuator
        dev.set_targets([10000])                       # the chamber alone is fine


def test_watchdog_and_stop_all_vent_the_chamber_and_retract_the_pusher():
    with open_device("sim://squishy?clock=virtual&noise=0") as dev:
        dev.start_stream(5)
        dev.set_targets(wire_targets(RIG, PMAX, 4, 0.0, 0.015))
        batches = [dev.read_batch(0.5) for _ in range(8)]   # 4 s without a command
        plant = dev.link.transport.board.plant
        assert dev.stats.alerts and "watchdog" in dev.stats.alerts[0][1]
        assert plant.p < 200.0 and plant.depth < 1e-4
        dev.set_targets(wire_targets(RIG, P0, 2, 0.0, 0.01))
        dev.stop_all()
        assert plant.p_target == 0.0 and plant.depth_target == 0.0 and not plant.moving
    pressure = np.concatenate([b.values[:, 10] for b in batches])
    assert pressure.max() > 15000 and pressure[-1] < 500


def test_shape_integration_against_the_cc_model_and_the_planar_closed_form():
    rng = np.random.default_rng(0)
    n = 6
    kappa = rng.uniform(3.0, 9.0, n)
    turning = rng.uniform(-0.3, 0.3, n)
    step = L / SEGMENTS
    curvature = np.zeros((n, SEGMENTS, 3))
    curvature[..., 1] = kappa[:, None]
    from softlab.device.sim.squishy import _rot_z

    frames, points = integrate_backbone(curvature, _rot_z(turning), step)
    np.testing.assert_allclose(points[:, -1], cc.tip(kappa, turning, np.full(n, L)), atol=1e-14)
    np.testing.assert_allclose(frames[:, -1], cc.frame(kappa, turning, np.full(n, L))[..., :3, :3]
                               @ _rot_z(turning), atol=1e-13)
    f2, p2 = planar_backbone(curvature[..., 1], turning, step)
    np.testing.assert_allclose(p2, points, atol=1e-15)
    np.testing.assert_allclose(f2, frames, atol=1e-14)
    # a general 3-D curvature keeps the frames orthonormal
    curvature = rng.normal(0, 5, (n, SEGMENTS, 3))
    frames, _ = integrate_backbone(curvature, _rot_z(turning), step)
    np.testing.assert_allclose(frames @ np.swapaxes(frames, -1, -2),
                               np.broadcast_to(np.eye(3), frames.shape), atol=1e-12)
    yaw, pitch, roll = euler_zyx(_rot_z(np.array([0.3])) @ frames[:1, 0])
    assert yaw[0] == pytest.approx(0.3 + turning[0])


def test_the_plant_is_registered_for_the_rig():
    from softlab.device.sim import plant_class

    assert plant_class(RIG.simulator) is Squishy


def test_photocell_light_falls_as_the_inverse_square_with_cosine_emission_and_incidence():
    from softlab.device.sim.squishy import Light, illuminance

    light = Light(exponent=4.8, reference_distance=0.8, ring_radius=0.0, albedo=0.0,
                  ambient=0.0, leak=0.0)
    led, axis = np.zeros(3), np.array([0.0, 0.0, 1.0])
    frames = np.broadcast_to(np.eye(3), (3, 3, 3))   # the cap faces straight back at the LED
    points = np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.2], [0.06, 0.0, 0.08]])
    e = illuminance(light, led, axis, np.zeros(1), frames, points)[:, 0]
    assert e[0] == pytest.approx((0.8 / 0.1) ** 2, rel=1e-12)
    assert e[0] / e[1] == pytest.approx(4.0, rel=1e-12)               # twice as far: a quarter
    cos = 0.08 / 0.1                                                    # 0.1 m away, 36.9 deg off
    assert e[2] == pytest.approx(64.0 * cos**4.8 * cos, rel=1e-12)     # cos^m out, cos in
    behind = illuminance(light, led, axis, np.zeros(1), frames[:1], np.array([[0, 0, -0.1]]))
    assert behind[0, 0] == 0.0


def test_photocell_voltage_falls_with_the_leds_distance_on_the_simulated_robot():
    # On a nearly straight body (the direct ray inside the bore; on the bent robot the wall
    # blocks it, below) the cap 2 cm further along its axis reads less light.
    plant = Squishy(RIG, np.random.default_rng(0), noise=0.0)
    p = np.full(2, P0)
    frames, points = planar_backbone(np.full((2, SEGMENTS), 0.5), np.zeros(2), plant.step)
    points = points.copy()
    points[1, -1] += 0.02 * frames[1, -1, :, 2]          # the cap 2 cm further along its axis
    v = plant.photocells(p, p, frames, points, np.zeros(2), None, np.zeros((2, 5)))
    assert np.all(v[1] < v[0])


def _arc(kappa, length, segments):
    """A planar arc bending toward +x: points (1, N + 1, 3) of its backbone."""
    phi = np.linspace(0.0, kappa * length, segments + 1)
    return np.column_stack([(1.0 - np.cos(phi)) / kappa, np.zeros_like(phi),
                            np.sin(phi) / kappa])[None]


def test_the_direct_ray_passes_a_straight_bore_and_is_blocked_where_the_chord_leaves_it():
    from softlab.device.sim.squishy import RAY_SAMPLES, ray_clearance, visibility

    bore = np.array([0.025])
    # straight: the ray from the base's centre to a cell 15 mm off the cap's centre is at most
    # 15 mm x t from the axis, t = 15/16 at the last of the 15 points tested
    straight = np.column_stack([np.zeros(25), np.zeros(25), np.linspace(0, L, 25)])[None]
    cell = np.array([[[0.015, 0.0, L]]])
    clear = ray_clearance(straight, bore, np.zeros(3), cell)
    assert RAY_SAMPLES == 15
    assert clear[0, 0] == pytest.approx(0.025 - 0.015 * 15 / 16, abs=1e-12)
    assert visibility(clear)[0, 0] == 1.0
    # an arc of radius R over the body's length: the chord from base to tip is farthest from
    # the arc at its middle, by the sagitta R (1 - cos(phi / 2)) (a fine polyline of the arc)
    for radius, passes in ((1.0, True), (0.14, False)):
        arc = _arc(1.0 / radius, L, 240)
        sagitta = radius * (1.0 - math.cos(0.5 * L / radius))
        clear = ray_clearance(arc, bore, np.zeros(3), arc[:, -1:])
        assert clear[0, 0] == pytest.approx(0.025 - sagitta, abs=1e-6)
        assert visibility(clear)[0, 0] == (1.0 if passes else 0.0)
    assert 0.14 * (1 - math.cos(0.5 * L / 0.14)) > 0.045   # 46.7 mm against a 25 mm bore


def test_the_bent_robots_cells_see_only_the_bounce_off_the_wall_and_the_room():
    # At 1 and 3 psi the body is bent 84-96 deg: every direct ray runs through the wall, so
    # each cell reads the LED's light bounced once off the wall (less the leak through the
    # swelling wall) plus the ambient light, x its gain.
    plant = Squishy(RIG, np.random.default_rng(0), noise=0.0)
    p = np.array([P0, PMAX])
    frames, points, dents = plant.shape(p, np.zeros(2), None)
    v = plant.photocells(p, p, frames, points, dents, None, np.zeros((2, 5)))
    light = plant.light
    bounce = plant.bounce(frames, points, 0.5 * plant.diameter(p), p)
    assert np.all(bounce > 0.3)                 # 0.45-0.76 of the reference lux
    lux = bounce * (1.0 - light.leak * (plant.diameter(p) / plant.d0 - 1.0))[:, None] \
        + light.ambient
    expected = plant._loglux_to_volts(np.log(lux * plant.cell_gain))
    np.testing.assert_allclose(v, expected, rtol=1e-12)
    # the same cap on a straight body gets the direct light as well
    straight = planar_backbone(np.full((2, SEGMENTS), 1e-3), np.zeros(2), plant.step)
    assert np.all(plant.photocells(p, p, *straight, dents, None, np.zeros((2, 5))) > 1.2 * v)


def _bounce_light(albedo=0.5, exponent=4.8):
    from softlab.device.sim.squishy import Light

    return Light(exponent=exponent, reference_distance=0.8, ring_radius=0.0, albedo=albedo,
                 ambient=0.0, leak=0.0)


def test_one_bounce_off_a_single_patch_facing_the_led_and_the_cell():
    from softlab.device.sim.squishy import one_bounce

    # LED at (-a, 0, 0) looking up, cell at (a, 0, 0) facing up, a patch of area A at (0, 0, h)
    # facing down: E = (d_ref / d)^2 (h / d)^m (h / d), then rho E / pi (h / d)(h / d) A / d^2,
    # d = sqrt(a^2 + h^2). By hand: a = 0.03, h = 0.04, d = 0.05, cos = 0.8, A = 1e-4 m^2.
    light = _bounce_light(albedo=0.5)
    patches = np.array([[[0.0, 0.0, 0.04]]])
    normals = np.array([[[0.0, 0.0, -1.0]]])
    areas = np.array([[1e-4]])
    cells = np.array([[[0.03, 0.0, 0.0]]])
    facing = np.array([[0.0, 0.0, 1.0]])
    e = (0.8 / 0.05) ** 2 * 0.8**4.8 * 0.8                      # 256 x 0.8^5.8
    expected = 0.5 / math.pi * e * 0.8 * 0.8 * 1e-4 / 0.05**2
    got = one_bounce(light, np.array([-0.03, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), patches,
                     normals, areas, cells, facing)
    assert got[0, 0] == pytest.approx(expected, rel=1e-12)
    # by hand: 0.8^5.8 = e^(5.8 ln 0.8) = 0.27411, E = 70.17, x 0.5 / pi x 0.64 x 1e-4 / 25e-4
    assert expected == pytest.approx(0.2859, abs=1e-4)
    # the visible shares multiply it; a patch facing away (or a cell facing away) gives nothing
    half = one_bounce(light, np.array([-0.03, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), patches,
                      normals, areas, cells, facing, lit=np.array([[0.5]]),
                      seen=np.array([[[0.4]]]))
    assert half[0, 0] == pytest.approx(0.2 * expected, rel=1e-12)
    for n_, f_ in ((-normals, facing), (normals, -facing)):
        assert one_bounce(light, np.array([-0.03, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]),
                          patches, n_, areas, cells, f_)[0, 0] == 0.0


def _straight_tube(length, stations):
    """A straight backbone along z of 2 x stations segments: frames, points (1, ...)."""
    z = np.linspace(0.0, length, 2 * stations + 1)
    points = np.column_stack([np.zeros_like(z), np.zeros_like(z), z])[None]
    return np.broadcast_to(np.eye(3), (1, len(z), 3, 3)).copy(), points


def test_one_bounce_in_a_straight_bore_against_the_quadrature_of_its_wall():
    from scipy.integrate import quad

    from softlab.device.sim.squishy import (
        BOUNCE_ANGLES,
        BOUNCE_STATIONS,
        bore_patches,
        bounce_visibility,
        one_bounce,
    )

    # LED on the axis at the base looking along it, one cell on the axis at the cap facing
    # back; the wall (radius r) at height z gets E = (d_ref / d1)^2 (z / d1)^m (r / d1) and
    # sends rho E / pi (r / d2) ((L - z) / d2) / d2^2 per area: integrated over the wall,
    # 2 pi r dz, d1 = sqrt(r^2 + z^2), d2 = sqrt(r^2 + (L - z)^2); quadrature by scipy.
    light, r, m = _bounce_light(albedo=0.25), 0.025, 4.8

    def integrand(z):
        d1, d2 = math.hypot(r, z), math.hypot(r, L - z)
        e = (0.8 / d1) ** 2 * (z / d1) ** m * (r / d1)
        return 2 * math.pi * r * 0.25 / math.pi * e * (r / d2) * ((L - z) / d2) / d2**2

    reference = quad(integrand, 0.0, L, epsabs=0.0, epsrel=1e-11, limit=200)[0]
    assert reference == pytest.approx(0.8, abs=0.2)  # the order of the direct light's 0.3-1

    def bounce(stations, angles):
        frames, points = _straight_tube(L, stations)
        patches, normals, areas = bore_patches(frames, points, np.array([r]), stations, angles)
        cells = points[:, -1:]
        return one_bounce(light, np.zeros(3), np.array([0.0, 0.0, 1.0]), patches, normals,
                          areas, cells, -frames[:, -1, :, 2])[0, 0], (frames, points)

    fine, _ = bounce(400, 16)
    assert fine == pytest.approx(reference, rel=1e-4)       # measured +2.0e-5 (midpoint, h^2)
    coarse, (frames, points) = bounce(BOUNCE_STATIONS, BOUNCE_ANGLES)
    assert coarse == pytest.approx(reference, rel=0.03)     # the twin's 12 x 8: +2.9 %
    # and in a straight bore every patch is lit and seen in full (the wall is no obstacle)
    lit, seen = bounce_visibility(light, np.zeros(3), np.zeros(1), frames, points,
                                  np.array([r]))
    assert np.all(lit == 1.0) and np.all(seen == 1.0)


def test_the_bent_bores_patches_cover_its_wall_shorter_on_the_inner_side():
    from softlab.device.sim.squishy import bore_patches

    # an arc of radius R: the ring's patches sum to the tube's 2 pi r L (Pappus), the one
    # nearest the centre of curvature (theta = 22.5 deg off it) has 1 - r cos(22.5 deg) / R
    radius, r = 0.14, 0.025
    frames, points = planar_backbone(np.full((1, SEGMENTS), 1.0 / radius), np.zeros(1),
                                     L / SEGMENTS)
    patches, normals, areas = bore_patches(frames, points, np.array([r]))
    assert areas.sum() == pytest.approx(2 * math.pi * r * L, rel=1e-3)
    band = 2 * math.pi * r / 8 * 2 * L / SEGMENTS
    ring = areas[0, :8] / band
    assert ring[0] == pytest.approx(1 - r * math.cos(math.pi / 8) / radius, rel=1e-3)
    assert ring[3] == pytest.approx(1 + r * math.cos(math.pi / 8) / radius, rel=1e-3)
    # patches on the wall, normals pointing back at the backbone
    centres = points[:, 1::2]
    offsets = patches.reshape(1, 12, 8, 3) - centres[:, :, None]
    np.testing.assert_allclose(np.linalg.norm(offsets, axis=-1), r, rtol=1e-12)
    np.testing.assert_allclose(normals.reshape(1, 12, 8, 3), -offsets / r, atol=1e-12)


def test_the_bounce_grows_as_the_bent_body_straightens():
    from softlab.device.sim.squishy import (
        bore_patches,
        bounce_visibility,
        cell_positions,
        one_bounce,
    )

    # The built-in unit's LED and cells in arcs of radius 0.12-0.30 m (the bore held at D0):
    # the less bent, the more of the lit wall each cell sees (V_b and R rise together: eq 7
    # with a positive beta_b). Visibility by the ray tests on each arc itself.
    plant = Squishy(RIG, np.random.default_rng(0), noise=0.0)
    radii = np.array([0.12, 0.14, 0.16, 0.20, 0.30])
    frames, points = planar_backbone(1.0 / radii[:, None] * np.ones((1, SEGMENTS)),
                                     np.zeros(5), plant.step)
    r = np.full(5, 0.5 * plant.d0)
    lit, seen = bounce_visibility(plant.light, plant.led_pos, plant.cell_angles, frames,
                                  points, r)
    patches, normals, areas = bore_patches(frames, points, r)
    cells = cell_positions(plant.light, plant.cell_angles, frames[:, -1], points[:, -1])
    light = one_bounce(plant.light, plant.led_pos, plant.led_axis, patches, normals, areas,
                       cells, -frames[:, -1, :, 2], lit, seen)
    assert np.all(np.diff(light, axis=0) > 0)
    vb = np.log(light[:, 2] * plant.cell_gain[2]) + np.log(light[:, 3] * plant.cell_gain[3])
    assert np.all(np.diff(vb) > 0)
    # on the plant's own steady sweep (the wall swelling too), V3 + V4 rises with R
    p = np.linspace(P0, PMAX, 8)
    frames, points, dents = plant.shape(p, np.zeros(8), None)
    v = plant.photocells(p, p, frames, points, dents, None, np.zeros((8, 5)))
    assert np.all(np.diff(v[:, 2] + v[:, 3]) > 0)


def test_the_free_body_is_an_arc_without_weight_and_twist_and_pressure_straightens_it():
    from dataclasses import replace

    from softlab.device.sim.squishy import pcc_of_tip

    plant = Squishy(RIG, np.random.default_rng(0), noise=0.0)
    body = replace(plant.body, body_mass=0.0, cap_mass=0.0, twist_low=0.0, twist_high=0.0)
    p = np.array([0.0, P0, PMAX])
    u, frames, points = body.curvature(p)
    # about the fabric on its wall: 3 E t pi r^3 (parallel axis); the arm is the bore's D / 2
    assert body.stiffness == pytest.approx(3 * RIG.geometry["wall_membrane_stiffness_n_per_m"]
                                           * math.pi * 0.025**3, rel=1e-12)
    area = 0.25 * math.pi * body.diameter(p) ** 2
    kappa = body.rest_curvature - p * area * 0.5 * body.diameter(p) / (
        body.stiffness * (1.0 + p / body.stiffening_pa))
    np.testing.assert_allclose(u[..., 1], np.broadcast_to(kappa[:, None], u[..., 1].shape),
                               rtol=1e-12)
    phi = L * kappa
    tip = np.column_stack([(1.0 - np.cos(phi)) / kappa, np.zeros(3), np.sin(phi) / kappa])
    np.testing.assert_allclose(points[:, -1], tip, atol=1e-12)
    radius, turning = pcc_of_tip(points[:, -1])
    np.testing.assert_allclose(radius, 1.0 / kappa, rtol=1e-9)
    assert np.all(np.diff(radius) > 0)                    # inflating straightens it
    # with its weight: bent more near the base (a longer lever) than near the tip
    u, _, _ = plant.body.curvature(p[1:2])
    assert u[0, 0, 1] > u[0, -1, 1] > 0
