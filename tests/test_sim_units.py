"""Issue 21: the twins' physics fixes against hand calculations, and every unit a little
different (seeded unit-to-unit errors known to the plant only; ``softlab sim describe``)."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from softlab.device import open_device
from softlab.device.sim import make_board, rod
from softlab.device.sim.sperling_arm import (
    UNIT_ERRORS,
    _play_operator,
    _play_operator_varying,
    unit_geometry_errors,
)
from softlab.rigs import load_rig

from .conftest import assert_one_line_error

ARM = load_rig("sperling-arm")


def test_the_varying_play_operator_is_the_clamp_loop():
    rng = np.random.default_rng(3)
    x = np.cumsum(rng.normal(0, 1e-3, (257, 3)), axis=0)
    width = np.abs(rng.normal(1e-3, 5e-4, (257, 3)))
    y0 = np.array([0.002, -0.001, 0.0])
    expected = np.empty_like(x)
    y = y0.copy()
    for k in range(len(x)):
        y = np.clip(y, x[k] - width[k], x[k] + width[k])
        expected[k] = y
    np.testing.assert_array_equal(_play_operator_varying(x, y0, width), expected)
    # a constant width gives the run-based operator's values exactly
    np.testing.assert_array_equal(_play_operator(x, y0, np.full((257, 3), 1e-3)),
                                  _play_operator(x, y0, 1e-3))


@pytest.mark.parametrize("tendon", [0, 1, 2])
def test_capstan_friction_on_every_tendon_grows_with_its_tension(tendon):
    # Pull one tendon and hold: it rests at the edge of its dead band, so the motor's travel
    # leads the arm's by the capstan friction over the stiffness, tau (e^{mu theta} - 1) / k,
    # theta = the tube's own wrap + the arm's bend (here from an independent rod solve).
    speeds = [0.0, 0.0, 0.0]
    speeds[tendon] = 0.6
    with open_device("sim://sperling-arm?seed=1&clock=virtual&noise=0") as dev:
        plant = dev.link.transport.board.plant
        dev.start_stream(100)
        dev.set_speeds(speeds)
        while dev.clock.now() < 1.0:
            dev.read_batch(0.2)
        dev.set_speeds([0.0, 0.0, 0.0])
        while dev.clock.now() < 1.5:
            dev.read_batch(0.2)
        tau = plant.last_tensions[-1]
        lead = plant.spool_radius * plant.theta - plant.friction_state
    p = ARM.actuators[tendon].parameters
    g = ARM.geometry
    radius, e = g["diameter_m"] / 2, g["youngs_modulus_pa"]
    beam = rod.Rod(g["length_m"], e * math.pi * radius**4 / 4, axial_stiffness_n=e * math.pi
                   * radius**2, mass_per_length_kg_per_m=g["mass_per_length_kg_per_m"])
    offsets = np.array([[a.radius_m * math.cos(a.angle_rad), a.radius_m * math.sin(a.angle_rad)]
                        for a in ARM.actuators])
    shape = rod.solve(beam, tendons=rod.Tendons(offsets), tensions_n=tau,
                      gravity_m_per_s2=[0, 0, 9.81])
    bend = np.trapezoid(np.linalg.norm(shape.curvature[..., :2], axis=-1), shape.s)
    theta = p["tube_wrap_angle_rad"] + bend
    friction = tau[tendon] * (math.exp(p["tube_friction_ratio"] * theta) - 1.0)
    assert tau[tendon] > 1.0
    assert lead[tendon] == pytest.approx(friction / p["tendon_stiffness_n_per_m"], rel=0.02)
    # twice the tension, twice the dead band (Coulomb friction would keep it)
    widths = plant.friction_width(np.array([tau, 2 * tau]))
    assert widths[1, tendon] > 2 * widths[0, tendon]


def test_unit_errors_are_drawn_from_the_unit_within_the_rigs_sizes():
    g = ARM.geometry
    a, b = unit_geometry_errors(ARM, 0), unit_geometry_errors(ARM, 1)
    for name, (size, _) in UNIT_ERRORS.items():
        assert np.all(np.abs(a[name]) <= g[size]) and np.any(a[name] != b[name])
        assert np.max(np.abs(a[name])) > 0.1 * g[size]
    assert not np.any(unit_geometry_errors(ARM, 0, noise=0.0)["sensor_angle_error_rad"])
    np.testing.assert_array_equal(a["tendon_anchor_error_m"],
                                  unit_geometry_errors(ARM, 0)["tendon_anchor_error_m"])


def test_the_plant_not_the_rig_carries_the_units_geometry():
    # A sensor's true length on unit 3 is the rod's surface curve at the unit's angle and
    # radius, not the rig file's; the noise seed does not change the unit.
    with open_device("sim://sperling-arm?seed=2&unit=3&clock=virtual") as dev:
        plant = dev.link.transport.board.plant
        table = plant.describe()
        assert dev.rig.channel("stretch1").angle_rad == ARM.channel("stretch1").angle_rad
    nominal, actual, unit = table["sensor angle"]
    assert unit == "rad"
    errors = unit_geometry_errors(ARM, 3)
    np.testing.assert_allclose(actual - nominal, errors["sensor_angle_error_rad"])
    np.testing.assert_allclose(table["sensor rest length"][1],
                               ARM.geometry["sensor_rest_length_m"]
                               + errors["sensor_rest_length_error_m"])
    tau = np.array([[2.0, 0.5, 0.0]])
    radii = table["sensor radius"][1]
    offsets = np.column_stack([radii * np.cos(actual), radii * np.sin(actual)])
    ours = plant.mechanics.curve_lengths(tau, offsets)
    nominal_offsets = np.column_stack([table["sensor radius"][0] * np.cos(nominal),
                                       table["sensor radius"][0] * np.sin(nominal)])
    assert np.max(np.abs(ours - plant.mechanics.curve_lengths(tau, nominal_offsets))) > 2e-5
    np.testing.assert_allclose(plant.mechanics.curve_lengths(tau, plant.sensor_offsets), ours)


def test_sim_describe_reports_the_units_errors(cli):
    result = cli("sim", "describe", "sperling-arm?unit=3&seed=9", "--json")
    assert result.code == 0, result
    data = json.loads(result.out)
    assert (data["unit"], data["seed"]) == (3, 9)
    errors = unit_geometry_errors(ARM, 3)
    row = data["quantities"]["tendon angle"]
    np.testing.assert_allclose(np.subtract(row["actual"], row["nominal"]),
                               errors["tendon_angle_error_rad"])
    row = data["quantities"]["tendon free length"]
    np.testing.assert_allclose(np.subtract(row["actual"], row["nominal"]),
                               errors["tendon_anchor_error_m"])
    text = cli("sim", "describe", "sim://lvpcc-joint?unit=1")
    assert text.code == 0 and "P1 h, P2 h" in text.out and "mm" in text.out
    # the LVPCC unit's spans and offset are within the rig's sizes (+-1 mm, +-2 %)
    lv = json.loads(cli("sim", "describe", "lvpcc-joint?unit=1", "--json").out)["quantities"]
    spans = np.subtract(lv["P1 h, P2 h (string pots' spans)"]["actual"],
                        lv["P1 h, P2 h (string pots' spans)"]["nominal"])
    assert np.all(np.abs(spans) <= 0.001) and np.any(spans != 0)
    offset = lv["r (strings' offset)"]
    assert abs(offset["actual"][0] / offset["nominal"][0] - 1) <= 0.02
    assert_one_line_error(cli("sim", "describe", "sperling-arm?unit=-1"), 2, "unit")
    assert_one_line_error(cli("sim", "describe", "replay://x.h5"), 2, "not a simulated rig")


@pytest.mark.parametrize("rig", ["squishy", "isupport", "tensile"])
def test_sim_describe_reports_the_other_twins_unit_constants(cli, rig):
    a = json.loads(cli("sim", "describe", f"{rig}?unit=1", "--json").out)["quantities"]
    b = json.loads(cli("sim", "describe", f"{rig}?unit=2", "--json").out)["quantities"]
    assert a and a.keys() == b.keys()
    assert any(a[k]["actual"] != b[k]["actual"] for k in a)     # per unit
    for row in a.values():
        assert len(row["nominal"]) == len(row["actual"])


def test_the_growing_robots_unit_has_its_own_length_at_count_zero():
    # L0 = the unit's length at count 0 + growth x payout: a straight body's tip x is that L0
    rig = load_rig("growing-robot")
    board = make_board(rig, unit=4)
    plant = board.plant
    nominal, actual, _ = plant.describe()["body length at count 0"]
    assert 0 < abs(actual[0] - nominal[0]) <= rig.geometry["unit_length_error_m"]
    pose = plant.pose(np.array([[0.0, 0.0]]))
    assert pose[0, 3] == pytest.approx(actual[0], abs=1e-12)
    assert make_board(rig, unit=4, noise=0.0).plant.pose(np.zeros((1, 2)))[0, 3] == \
        pytest.approx(nominal[0], abs=1e-12)


def test_a_horizontally_mounted_arm_runs_and_says_how_it_is_mounted(cli, tmp_path, monkeypatch):
    """The built-in arm's rig file held horizontally, gravity toward +y: ``sim describe``
    reports its mounting; the device opened in virtual time runs the mounted statics: with
    slack tendons its tip hangs toward +y by the planar elastica's sag (test_sim_arm_table.py's
    independent solve_bvp solution), not along the axis; an angle outside [0, pi] is one line,
    exit 2 and no file. (The mounted table on a coarse grid, read at its nodes: cheap.)"""
    from softlab.device.sim import sperling_arm as sa

    monkeypatch.setattr(sa, "MOUNTED_ALONG_NODES", 5)
    monkeypatch.setattr(sa, "MOUNTED_ACROSS_NODES", 4)
    monkeypatch.setattr(sa, "MOUNTED_FORCE_NODES", 4)
    sa._mounted_table.cache_clear()
    text = ARM.path.read_text(encoding="utf-8")
    mounted = re.sub(r"(?m)^mounting_angle_rad = .*$", "mounting_angle_rad = 1.5707963267948966"
                     "\nmounting_azimuth_rad = 1.5707963267948966", text, count=1)
    assert mounted != text
    (tmp_path / "arm.toml").write_text(mounted, encoding="utf-8")
    (tmp_path / "bad.toml").write_text(mounted.replace("mounting_angle_rad = 1.57", "mounting_"
                                                       "angle_rad = 3.37"), encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    try:
        result = cli("sim", "describe", "./arm.toml?unit=1", "--json")
        assert result.code == 0, result
        rows = json.loads(result.out)["quantities"]
        assert rows["mounting angle"]["actual"] == [math.pi / 2]
        assert rows["mounting azimuth"]["actual"] == [math.pi / 2]
        with open_device("sim://./arm.toml?clock=virtual&noise=0") as dev:
            plant = dev.link.transport.board.plant
            assert isinstance(plant.mechanics, sa.MountedArmMechanics)
            tip = plant.mechanics.tip(np.zeros((1, 3)))[0]
        np.testing.assert_allclose(tip[[1, 0]], [0.10698247, 0.0], atol=1e-7)
        assert tip[2] == pytest.approx(0.16447370, abs=1e-7)
        bad = cli("record", "-d", "sim://./bad.toml?clock=virtual", "--duration", "1", "-o",
                  "bad.h5")
        assert_one_line_error(bad, 2, "mounting_angle_rad must be in [0, pi]")
        assert not (tmp_path / "bad.h5").exists()
    finally:
        sa._mounted_table.cache_clear()
