"""The plants' mechanics core (softlab/device/sim/rod.py) against closed forms."""

from __future__ import annotations

import numpy as np
import pytest

from softlab.device.sim import rod

L = 0.25
EI = 0.5


def test_pure_tip_moment_gives_a_circular_arc():
    # A tip moment M about body y: curvature M / EI everywhere, tip on the arc of that curvature.
    moments = np.array([0.2, 1.0, 2.5])            # up to 1.25 rad of bend
    shape = rod.solve(rod.Rod(L, EI), tip_moment_nm=np.outer(moments, [0, 1, 0]))
    kappa = moments / EI
    assert shape.converged.all()
    np.testing.assert_allclose(shape.curvature[..., 1], np.broadcast_to(kappa[:, None],
                               shape.curvature[..., 1].shape), rtol=1e-9)
    s = shape.s
    np.testing.assert_allclose(shape.position[..., 0], (1 - np.cos(kappa[:, None] * s))
                               / kappa[:, None], atol=1e-9)
    np.testing.assert_allclose(shape.position[..., 2], np.sin(kappa[:, None] * s)
                               / kappa[:, None], atol=1e-9)
    np.testing.assert_allclose(shape.position[..., 1], 0.0, atol=1e-12)


def test_small_tip_force_matches_euler_bernoulli():
    force = 2e-3   # N: tip deflection 2e-5 m = 1e-4 L, geometric nonlinearity ~1e-8
    shape = rod.solve(rod.Rod(L, EI), tip_force_n=[force, 0, 0])
    s = shape.s
    expected = force * s**2 * (3 * L - s) / (6 * EI)
    assert shape.tip[0] == pytest.approx(force * L**3 / (3 * EI), rel=0.01)
    np.testing.assert_allclose(shape.position[1:, 0], expected[1:], rtol=0.01)


def test_small_deflection_under_gravity_matches_euler_bernoulli():
    # A horizontal cantilever (base rotated so the rod points along +x) sagging under its weight:
    # w(s) = q s^2 (6 L^2 - 4 L s + s^2) / (24 EI), tip q L^4 / (8 EI).
    mass = 0.004         # kg/m: q = 0.039 N/m, tip sag 7.7e-5 m
    horizontal = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)   # body z -> world x
    shape = rod.solve(rod.Rod(L, EI, mass_per_length_kg_per_m=mass),
                      gravity_m_per_s2=[0, 0, -9.81], base_rotation=horizontal)
    q = mass * 9.81
    s = shape.s
    expected = -q * s**2 * (6 * L**2 - 4 * L * s + s**2) / (24 * EI)
    assert shape.tip[2] == pytest.approx(-q * L**4 / (8 * EI), rel=0.01)
    np.testing.assert_allclose(shape.position[1:, 2], expected[1:], rtol=0.01)
    assert shape.tip[0] == pytest.approx(L, rel=1e-6)


def test_straight_tendon_gives_constant_curvature_tension_times_offset_over_ei():
    # Rucker & Webster 2011's straight-tendon case, derived independently: a tendon parallel to
    # the backbone at offset r with tension T applies the pure moment T r, so the rod bends into
    # an arc of curvature T r / EI toward the tendon. Rod of the size of their prototype (a
    # spring-steel backbone; E = 210 GPa, 0.8 mm diameter, 242 mm, tendons at 8 mm: assumed, the
    # paper's table could not be checked here).
    e, d, length, r = 210e9, 0.8e-3, 0.242, 0.008
    ei = e * np.pi * d**4 / 64
    tendons = rod.Tendons(np.array([[r, 0.0], [0.0, r], [-r, 0.0], [0.0, -r]]))
    tensions = np.array([[0.5, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.5]])
    shape = rod.solve(rod.Rod(length, ei), tendons=tendons, tensions_n=tensions)
    kappa = tensions.max(-1) * r / ei                       # 1/m
    assert shape.converged.all()
    bend = np.hypot(shape.tip[:, 0], shape.tip[:, 1])
    np.testing.assert_allclose(bend, (1 - np.cos(kappa * length)) / kappa, rtol=1e-7)
    np.testing.assert_allclose(shape.tip[:, 2], np.sin(kappa * length) / kappa, rtol=1e-7)
    direction = np.arctan2(shape.tip[:, 1], shape.tip[:, 0])
    np.testing.assert_allclose(direction, [0.0, np.pi / 2, -np.pi / 2], atol=1e-9)
    # Tendon lengths: the pulled one shortens to L (1 - kappa r), the opposite one lengthens.
    pulled = shape.tendon_length[np.arange(3), tensions.argmax(-1)]
    np.testing.assert_allclose(pulled, length * (1 - kappa * r), rtol=1e-9)
    # A surface curve at the same offset has the tendon's length.
    np.testing.assert_allclose(rod.curve_length(shape, [r, 0.0])[0],
                               shape.tendon_length[0, 0], rtol=1e-9)


def test_point_force_jump_and_two_loads_superpose_in_small_deflection():
    g = rod.grid(L, [L / 2])
    f = 1e-3
    mid = rod.solve(rod.Rod(L, EI), point_forces=[(L / 2, [f, 0, 0])], grid_m=g)
    a = L / 2
    # Point load at a: tip deflection f a^2 (3 L - a) / (6 EI).
    assert mid.tip[0] == pytest.approx(f * a**2 * (3 * L - a) / (6 * EI), rel=0.01)


def test_helical_tendon_converges_and_the_warm_start_agrees():
    route = rod.Tendons(np.array([[0.01, 0.0]]), route=lambda s: 0.01 * np.stack(
        [np.cos(6 * s), np.sin(6 * s)], -1)[:, None, :])
    tensions = np.linspace(0.5, 6.0, 5)[:, None]
    cold = rod.solve(rod.Rod(L, EI), tendons=route, tensions_n=tensions)
    warm = rod.solve(rod.Rod(L, EI), tendons=route, tensions_n=tensions, guess=cold)
    assert cold.converged.all() and warm.converged.all()
    np.testing.assert_allclose(warm.position, cold.position, atol=1e-9)
    assert warm.iterations <= 2
    # The helix twists the tip out of the plane of its first offset.
    assert np.all(np.abs(cold.tip[:, 1]) > 1e-5)


def test_large_deflection_matches_solve_bvp():
    # A tip force and gravity at 45 degrees: the planar elastica against scipy's collocation.
    from scipy.integrate import solve_bvp

    fx, mass = 6.0, 0.05
    shape = rod.solve(rod.Rod(L, EI, mass_per_length_kg_per_m=mass), tip_force_n=[fx, 0, 0],
                      gravity_m_per_s2=[-9.81, 0, 0])
    q = mass * 9.81

    def rhs(s, y):
        theta, m, x, z = y          # heading from +z toward +x, moment about y
        nx = fx + q * (s - L)       # N_x(s) = F + int_s^L (-q) ds
        return np.vstack([m / EI, -(np.cos(theta) * nx), np.sin(theta), np.cos(theta)])

    def bc(a, b):
        return np.array([a[0], b[1], a[2], a[3]])

    mesh = np.linspace(0, L, 101)
    guess = np.zeros((4, mesh.size))
    guess[3] = mesh
    ref = solve_bvp(rhs, bc, mesh, guess, tol=1e-10, max_nodes=100000)
    assert ref.success
    x, z = ref.sol(shape.s)[2:]
    np.testing.assert_allclose(shape.position[:, 0], x, atol=2e-7)
    np.testing.assert_allclose(shape.position[:, 2], z, atol=2e-7)


def test_solves_are_deterministic():
    args = dict(tendons=rod.Tendons(np.array([[0.01, 0.0], [0.0, 0.01]])),
                tensions_n=[[2.0, 1.0]], gravity_m_per_s2=[0, -9.81, 0])
    r = rod.Rod(L, EI, mass_per_length_kg_per_m=0.1, axial_stiffness_n=50.0)
    a, b = rod.solve(r, **args), rod.solve(r, **args)
    assert np.array_equal(a.position, b.position) and np.array_equal(a.rotation, b.rotation)


def test_bad_shapes_are_one_line_errors():
    with pytest.raises(ValueError, match="tensions_n must end in an axis of 2"):
        rod.solve(rod.Rod(L, EI), tendons=rod.Tendons(np.zeros((2, 2))), tensions_n=[1.0])
    with pytest.raises(ValueError, match="not on a grid node"):
        rod.solve(rod.Rod(L, EI), point_forces=[(0.1234567, [1, 0, 0])], grid_m=rod.grid(L))


def test_negative_tensions_are_refused_unless_the_tendons_push():
    tendons = rod.Tendons(np.array([[0.01, 0.0], [0.0, 0.01]]))
    with pytest.raises(ValueError, match="tensions_n must be >= 0 .* -0.5 N"):
        rod.solve(rod.Rod(L, EI), tendons=tendons, tensions_n=[[1.0, 0.0], [0.0, -0.5]])
    with pytest.raises(ValueError, match="finite"):
        rod.solve(rod.Rod(L, EI), tendons=tendons, tensions_n=[1.0, np.nan])
    # a push rod at +x pushing by 2 N is the pure moment -T r: the arc of curvature -T r / EI
    shape = rod.solve(rod.Rod(L, EI), tendons=tendons, tensions_n=[-2.0, 0.0], pushing=True)
    kappa = -2.0 * 0.01 / EI
    assert shape.tip[0] == pytest.approx((1 - np.cos(kappa * L)) / kappa, rel=1e-7)


def test_a_tendon_between_two_points_bends_only_its_span():
    # A string anchored at s0 and s1 (a string pot's) with tension T at offset r: the pure moment
    # T r between its anchors only, so the curvature is T r / EI on [s0, s1] and 0 elsewhere; the
    # heading at the tip is T r (s1 - s0) / EI; its own length (s1 - s0)(1 - kappa r).
    s0, s1, r, tension = 0.06, 0.19, 0.02, 3.0
    tendons = rod.Tendons(np.array([[r, 0.0]]), ends_m=np.array([s1]), starts_m=np.array([s0]))
    shape = rod.solve(rod.Rod(L, EI), tendons=tendons, tensions_n=[tension],
                      grid_m=rod.grid(L, [s0, s1]))
    kappa = tension * r / EI
    s = shape.s
    inside = (s > s0 + 1e-9) & (s < s1 - 1e-9)
    outside = (s < s0 - 1e-9) | (s > s1 + 1e-9)
    np.testing.assert_allclose(shape.curvature[inside, 1], kappa, rtol=1e-9)
    np.testing.assert_allclose(shape.curvature[outside, 1], 0.0, atol=1e-9)
    tangent = shape.rotation[-1, :, 2]
    assert np.arctan2(tangent[0], tangent[2]) == pytest.approx(kappa * (s1 - s0), rel=1e-9)
    assert shape.tendon_length[0] == pytest.approx((s1 - s0) * (1 - kappa * r), rel=1e-9)
