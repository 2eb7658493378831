"""The sperling-arm twin's (|M|, F) rod table: shipped for the built-in rig, computed (and cached)
for any other, evaluated without scipy exactly as scipy's FITPACK does."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from softlab.device.sim import sperling_arm as sa
from softlab.device.sim import tables
from softlab.rigs import load_rig

RIG = load_rig("sperling-arm")
INPUTS = sa.mechanics_inputs(RIG)


@pytest.fixture
def computed(monkeypatch, tmp_path):
    """An empty user cache folder, the in-process table cache cleared, and the list of the
    tables computed (really computed: about 1 s each)."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    calls = []
    real = sa.compute_table

    def counting(*args):
        calls.append(args)
        return real(*args)

    monkeypatch.setattr(sa, "compute_table", counting)
    sa._arm_table.cache_clear()
    yield calls
    sa._arm_table.cache_clear()


@pytest.fixture
def faked(computed, monkeypatch):
    """As ``computed``, but a computation returns the shipped arrays under the asked key."""
    shipped = dict(np.load(sa.TABLE_PATH))

    def fake(*args):
        computed.append(args)
        return {**shipped, "key": np.array(sa.table_key(*args))}

    monkeypatch.setattr(sa, "compute_table", fake)
    return computed


def test_shipped_table_is_the_builtin_rigs():
    data = tables.read_table(sa.TABLE_PATH, sa.table_key(*INPUTS))
    assert data is not None, "the shipped table's key does not match the built-in rig: run " \
                             "`make sim-tables`"
    assert data["values"].shape == (4, sa.TABLE_MOMENT_NODES, sa.TABLE_FORCE_NODES)


def test_shipped_table_equals_a_fresh_computation():
    """The rod solves (about 1 s, one batch) and the splines fitted to them, recomputed."""
    from scipy.interpolate import RectBivariateSpline

    shipped = tables.read_table(sa.TABLE_PATH, sa.table_key(*INPUTS))
    fresh = sa.compute_table(*INPUTS)
    np.testing.assert_array_equal(fresh["moments"], shipped["moments"])
    np.testing.assert_array_equal(fresh["forces"], shipped["forces"])
    # The rod solves iterate to a residual (models/rod.py TOLERANCE), so their last bits depend
    # on the CPU's numpy kernels (sin/cos, summation order): agreement to 1e-7 of each
    # quantity's range (20 nm on the 0.2 m arm), far inside the twin's 10-bit ADC readout.
    for name in ("values", "c"):
        for got, want in zip(fresh[name], shipped[name], strict=True):  # one quantity each
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-7 * np.abs(want).max())
    # The shipped coefficients are the interpolating splines of the shipped values.
    for v, c in zip(shipped["values"], shipped["c"], strict=True):
        tck = RectBivariateSpline(shipped["moments"], shipped["forces"], v, kx=3, ky=3).tck
        np.testing.assert_array_equal(tck[0], shipped["tx"][0])
        np.testing.assert_allclose(tck[2], c, rtol=1e-12, atol=1e-15)


def test_evaluation_equals_scipy_bit_for_bit():
    """Both paths (plain floats for a few points, numpy for batches), inside and outside the
    grid (clamped), on the nodes and between them."""
    from scipy.interpolate import RectBivariateSpline

    data = tables.read_table(sa.TABLE_PATH, sa.table_key(*INPUTS))
    table = sa.BicubicTable(data["tx"], data["ty"], data["c"])
    ref = [RectBivariateSpline(data["moments"], data["forces"], v, kx=3, ky=3)
           for v in data["values"]]
    rng = np.random.default_rng(7)
    m = np.concatenate([rng.uniform(-0.05, 0.45, 3000), data["moments"], [0.0]])
    f = np.concatenate([rng.uniform(-5.0, 65.0, 3000), np.resize(data["forces"], 41), [0.0]])
    for n in (1, 3, table.SCALAR_POINTS, table.SCALAR_POINTS + 1, len(m)):
        for which in ((0, 1), (2, 3), (0, 1, 2, 3)):
            got = table.ev(m[:n], f[:n], which)
            want = np.stack([ref[w].ev(m[:n], f[:n]) for w in which])
            np.testing.assert_array_equal(got, want)


def test_a_user_rig_computes_its_table_once_and_caches_it(computed, tmp_path):
    """A rig file of the arm's kind with its own geometry: another key, its table computed
    (the real rod solves) and cached; a new process reads it from the user's cache."""
    rig = dataclasses.replace(RIG, geometry={**RIG.geometry, "youngs_modulus_pa": 1.2e5})
    assert sa.table_key(*sa.mechanics_inputs(rig)) != sa.table_key(*INPUTS)

    def run():
        arm = sa.SperlingArm(rig, np.random.default_rng(0), noise=0.0)
        arm.speeds([0.5, 0.0, 0.0])
        return arm.outputs(np.array([0.1, 0.2]))

    first = run()
    assert np.all(np.isfinite(first)) and len(computed) == 1
    cached = list((tmp_path / "cache" / "softlab").iterdir())
    assert [p.suffix for p in cached] == [".npz"]  # no temporary file left beside it
    sa._arm_table.cache_clear()                  # as in a new process
    np.testing.assert_array_equal(run(), first)
    assert len(computed) == 1
    sa.SperlingArm(RIG, np.random.default_rng(0))  # the built-in rig: the shipped table
    assert len(computed) == 1


def test_a_damaged_or_stale_cache_file_is_recomputed(faked, tmp_path):
    other = (*INPUTS[:3], INPUTS[3] * 1.1, INPUTS[4])
    sa._arm_table(*other)
    (path,) = (tmp_path / "cache" / "softlab").iterdir()
    sa._arm_table.cache_clear()
    sa._arm_table(*other)
    assert len(faked) == 1                       # read back
    path.write_bytes(b"not a zip file")
    sa._arm_table.cache_clear()
    sa._arm_table(*other)
    assert len(faked) == 2
    # A file under the right name but made for another key is not used either.
    data = dict(np.load(path))
    data["key"] = np.array("0" * 64)
    np.savez(path, **data)
    sa._arm_table.cache_clear()
    sa._arm_table(*other)
    assert len(faked) == 3


def test_an_unwritable_cache_folder_only_means_no_cache(monkeypatch, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))   # mkdir under a file: OSError
    small = {"key": np.array("k"), "format": np.array(sa.TABLE_FORMAT)}
    assert tables.write_table(tables.cache_dir() / "t.npz", small) is False
    assert tables.write_table(tmp_path / "ok" / "t.npz", small) is True
    assert [p.name for p in (tmp_path / "ok").iterdir()] == ["t.npz"]


def test_the_table_ships_as_package_data():
    """pyproject.toml's package data takes the table into the wheel (tests/test_packaging.py
    records from the installed wheel; without the file it would compute the table instead)."""
    import fnmatch
    import tomllib
    from pathlib import Path

    pyproject = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml")
                              .read_text())
    patterns = pyproject["tool"]["setuptools"]["package-data"].get("softlab.device.sim", [])
    assert any(fnmatch.fnmatch(sa.TABLE_PATH.name, p) for p in patterns), patterns


def test_an_upright_arm_is_shortened_by_its_weight_and_bends_more(computed):
    """Mounted upright (mounting_angle_rad = pi) gravity runs down the arm's axis: unloaded it
    is shortened by its weight, L (1 - w L / (2 EA)), as hanging it is stretched,
    L (1 + w L / (2 EA)) (N(s) = w (L - s), w = m g); pulled, its weight adds to the bending,
    as a direct rod solve under the reversed gravity says. Angles outside [0, pi] are refused
    (any angle between is simulated: the tests below)."""
    import math

    from softlab.device.sim import rod
    from softlab.errors import RigError

    upright = dataclasses.replace(RIG, geometry={**RIG.geometry, "mounting_angle_rad": math.pi})
    assert sa.axial_gravity(upright) == -sa.axial_gravity(RIG) == -9.81
    length, ei, ea, mass, radius = INPUTS
    angles = np.array([a.angle_rad for a in RIG.actuators])
    stiffness = np.full(3, 3000.0)
    up = sa.ArmMechanics(*INPUTS, angles, stiffness, gravity=-9.81)
    hang = sa.ArmMechanics(*INPUTS, angles, stiffness)
    w = mass * 9.81
    rest = np.zeros((1, 3))
    assert up.tip(rest)[0, 2] == pytest.approx(length * (1 - w * length / (2 * ea)), abs=1e-9)
    assert hang.tip(rest)[0, 2] == pytest.approx(length * (1 + w * length / (2 * ea)), abs=1e-9)
    assert len(computed) == 1                     # the upright table, computed once
    tau = np.array([[2.0, 0.5, 0.0]])
    beam = rod.Rod(length, ei, axial_stiffness_n=ea, mass_per_length_kg_per_m=mass)
    direct = rod.solve(beam, tendons=rod.Tendons(up.offsets), tensions_n=tau[0],
                       gravity_m_per_s2=[0.0, 0.0, -9.81]).tip
    np.testing.assert_allclose(up.tip(tau)[0], direct, atol=2e-4)
    sideways = np.hypot(*up.tip(tau)[0, :2])
    assert sideways > 1.2 * np.hypot(*hang.tip(tau)[0, :2]) and sideways > 0.02
    arm = sa.SperlingArm(upright, np.random.default_rng(0), noise=0.0)
    assert arm.mechanics.tip(tau)[0, 2] == pytest.approx(up.tip(tau)[0, 2], abs=1e-12)
    assert type(arm.mechanics) is sa.ArmMechanics        # 0 and pi: the axisymmetric table
    for bad in (4.0, -0.5, math.nan):                     # outside [0, pi]: one line
        outside = dataclasses.replace(RIG, geometry={**RIG.geometry, "mounting_angle_rad": bad})
        with pytest.raises(RigError, match=r"mounting_angle_rad must be in \[0, pi\]"):
            sa.SperlingArm(outside, np.random.default_rng(0))


# --- mounted at any angle: gravity across the arm ---------------------------------------------
ANGLES = np.array([a.angle_rad for a in RIG.actuators])
STIFFNESS = np.full(3, 3000.0)


@pytest.fixture
def coarse_mounted(monkeypatch):
    """The mounted table on a coarse grid (5 x 4 x 4 rod solves, a fraction of a second): the
    checks that use it read it at its nodes (slack tendons: no moment, no axial load), where
    its splines give the rod solves themselves."""
    monkeypatch.setattr(sa, "MOUNTED_ALONG_NODES", 5)
    monkeypatch.setattr(sa, "MOUNTED_ACROSS_NODES", 4)
    monkeypatch.setattr(sa, "MOUNTED_FORCE_NODES", 4)
    sa._mounted_table.cache_clear()
    yield
    sa._mounted_table.cache_clear()


def _planar_sag(length, ei, ea, weight, angle):
    """Tip (across, along) of an unloaded extensible Kirchhoff rod clamped at angle ``angle``
    from the downward vertical under its weight ``weight`` (N/m), solved independently of the
    rod core (scipy's solve_bvp): the bend theta from the axis toward gravity's part across
    it, EI theta' = m, m' = -(L - s) v3 (cos theta fx - sin theta fz), x' = v3 sin theta,
    z' = v3 cos theta, v3 = 1 + (L - s)(fx sin theta + fz cos theta) / EA; theta(0) = x(0) =
    z(0) = 0, m(L) = 0."""
    from scipy.integrate import solve_bvp

    fx, fz = weight * np.sin(angle), weight * np.cos(angle)

    def rhs(s, y):
        theta, m = y[0], y[1]
        v3 = 1 + (length - s) * (fx * np.sin(theta) + fz * np.cos(theta)) / ea
        return np.vstack([m / ei, -(length - s) * v3 * (np.cos(theta) * fx
                                                          - np.sin(theta) * fz),
                          v3 * np.sin(theta), v3 * np.cos(theta)])

    def bc(y0, y1):
        return np.array([y0[0], y1[1], y0[2], y0[3]])

    s = np.linspace(0.0, length, 201)
    y = np.zeros((4, len(s)))
    y[3] = s
    sol = solve_bvp(rhs, bc, s, y, tol=1e-10, max_nodes=100000)
    assert sol.success, sol.message
    return sol.y[2, -1], sol.y[3, -1]


def test_a_horizontal_arm_with_slack_tendons_sags_like_a_cantilever(coarse_mounted):
    """Held horizontally (mounting_angle_rad = pi / 2), its tendons slack, a stiff arm (100 x
    the modulus: a 1.4 mm sag, 0.7 % of L) sags as a cantilever under its weight: the tip moves
    w L^4 / (8 EI) toward gravity, in the base's x-y plane at the rig's azimuth, and the
    centre line keeps its length (the tip's z = L to (sag)^2 / L)."""
    import math

    length, ei, ea, mass, radius = INPUTS
    ei, ea = 100 * ei, 100 * ea
    w = mass * 9.81
    sag = w * length**4 / (8 * ei)
    assert 1e-3 < sag < 2e-3
    for azimuth in (0.0, 1.0, -2.5):
        arm = sa.MountedArmMechanics(length, ei, ea, mass, radius, ANGLES, STIFFNESS,
                                     math.pi / 2, azimuth)
        tip = arm.tip(np.zeros((1, 3)))[0]
        np.testing.assert_allclose(tip[:2], sag * np.array([math.cos(azimuth),
                                                            math.sin(azimuth)]),
                                   rtol=0, atol=2e-4 * sag)
        assert tip[2] == pytest.approx(length, abs=sag**2 / length)
    assert sa._mounted_table.cache_info().currsize == 1   # one table serves every azimuth


def test_a_soft_arm_at_any_angle_sags_as_an_independent_large_deflection_solution(
        coarse_mounted):
    """The rig's own soft arm (a 0.14 m small-deflection sag: far outside it) at pi / 2 and at
    1 rad from hanging: its slack tip is the planar elastica's, solved independently in the
    test with scipy's solve_bvp (extensible, gravity along and across it); the sag is in the
    plane of gravity."""
    length, ei, ea, mass, radius = INPUTS
    for angle in (np.pi / 2, 1.0):
        across, along = _planar_sag(length, ei, ea, mass * 9.81, angle)
        arm = sa.MountedArmMechanics(*INPUTS, ANGLES, STIFFNESS, angle, 0.0)
        tip = arm.tip(np.zeros((1, 3)))[0]
        np.testing.assert_allclose(tip, [across, 0.0, along], rtol=0, atol=5e-8)
    assert across > 0.05 and across > 0.3 * mass * 9.81 * length**4 / (8 * ei)


def test_symmetric_pulls_about_the_plane_of_gravity():
    """Horizontal, gravity toward +y (mounting_azimuth_rad = pi / 2): tendon 1 (90 deg) is at
    the bottom, 2 and 3 (210, 330 deg) on top, mirror images across the plane of gravity (the
    y-z plane). Pulling 2 and 3 equally lifts the tip in that plane (x = 0), more with more
    tension; pulling 1 adds to the sag; 2 alone and 3 alone are mirror images. Every tip is a
    direct rod solve's with the rig's three tendons under that gravity (the production table,
    off its nodes, to 0.15 mm)."""
    from softlab.device.sim import rod

    length, ei, ea, mass, radius = INPUTS
    gravity = sa.gravity_vector(np.pi / 2, np.pi / 2)
    np.testing.assert_allclose(gravity, [0.0, 9.81, 0.0], atol=1e-15)
    arm = sa.MountedArmMechanics(*INPUTS, ANGLES, STIFFNESS, np.pi / 2, np.pi / 2)
    tau = np.array([[0, 0, 0], [0, 1, 1], [0, 3, 3], [2, 0, 0], [0, 2, 0], [0, 0, 2.0]])
    tips = arm.tip(tau)
    beam = rod.Rod(length, ei, axial_stiffness_n=ea, mass_per_length_kg_per_m=mass)
    direct = rod.solve(beam, tendons=rod.Tendons(arm.offsets), tensions_n=tau,
                       gravity_m_per_s2=gravity).tip
    np.testing.assert_allclose(tips, direct, rtol=0, atol=1.5e-4)
    np.testing.assert_allclose(tips[:4, 0], 0.0, atol=1e-12)        # in the plane of gravity
    sags = tips[:4, 1]
    assert sags[2] < sags[1] < sags[0] < sags[3] and sags[0] > 0.1
    np.testing.assert_allclose(tips[5], tips[4] * [-1, 1, 1], rtol=0, atol=1e-12)
    assert tips[4, 0] < -0.01           # tendon 2 (at -x) pulls the tip toward -x
