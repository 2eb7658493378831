"""Tests of softlab.models.cc against independent references.

References: a numerical integration of the CC frame ODE (scipy solve_ivp), the thesis
closed forms (Sperling 2018 eqs 4.11-4.13), power series at small curvature, and round trips.
"""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from softlab.models import cc

RNG_SEED = 20240611


def _hat(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _integrate_frame(kappa, phi, ell, fractions):
    """Integrate dR/ds = R [w]x, dp/ds = R e_z with w = kappa (-sin phi, cos phi, 0)."""
    w_hat = _hat(kappa * np.array([-np.sin(phi), np.cos(phi), 0.0]))

    def rhs(_s, state):
        rot = state[:9].reshape(3, 3)
        return np.concatenate([(rot @ w_hat).ravel(), rot[:, 2]])

    state0 = np.concatenate([np.eye(3).ravel(), np.zeros(3)])
    sol = solve_ivp(
        rhs,
        (0.0, ell),
        state0,
        method="DOP853",
        rtol=1e-10,
        atol=1e-13,
        t_eval=np.asarray(fractions) * ell,
    )
    assert sol.success
    rotations = sol.y[:9].T.reshape(-1, 3, 3)
    points = sol.y[9:].T
    return rotations, points


def _random_configs(rng, count, max_bend=1.9 * np.pi):
    ell = rng.uniform(0.05, 0.5, count)
    theta = rng.uniform(0.0, max_bend, count)
    theta[:3] = (0.0, 1.9 * np.pi, np.pi)
    phi = rng.uniform(-np.pi, np.pi, count)
    return theta / ell, phi, ell


ODE_CASES = [
    (0.0, 0.0, 0.3),
    (1e-9, 0.4, 0.3),
    (2.0, 0.7, 0.25),
    (np.pi / 2 / 0.2, -2.0, 0.2),  # 90 degrees
    (np.pi / 0.2 * 1.3, 2.5, 0.2),  # beyond 180 degrees
    (1.9 * np.pi / 0.3, -0.1, 0.3),  # 342 degrees
]


@pytest.mark.parametrize(("kappa", "phi", "ell"), ODE_CASES)
def test_tip_backbone_frame_match_frame_ode(kappa, phi, ell):
    fractions = np.linspace(0.0, 1.0, 11)
    rotations, points = _integrate_frame(kappa, phi, ell, fractions)
    np.testing.assert_allclose(cc.tip(kappa, phi, ell), points[-1], rtol=0, atol=1e-10)
    np.testing.assert_allclose(cc.backbone(kappa, phi, ell, fractions), points, rtol=0, atol=1e-10)
    transform = cc.frame(kappa, phi, ell)
    np.testing.assert_allclose(transform[:3, :3], rotations[-1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(transform[:3, 3], points[-1], rtol=0, atol=1e-10)
    np.testing.assert_array_equal(transform[3], [0.0, 0.0, 0.0, 1.0])


def test_frame_is_a_rotation_with_tangent_column():
    rng = np.random.default_rng(RNG_SEED)
    kappa, phi, ell = _random_configs(rng, 200)
    transform = cc.frame(kappa, phi, ell)
    rot = transform[..., :3, :3]
    np.testing.assert_allclose(
        rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-14
    )
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-13)
    theta = kappa * ell
    tangent = np.stack(
        [np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1
    )
    np.testing.assert_allclose(rot[..., :, 2], tangent, atol=1e-14)


def test_tip_closed_form_away_from_zero():
    rng = np.random.default_rng(RNG_SEED)
    kappa, phi, ell = _random_configs(rng, 500)
    kappa[0] = 1.0  # avoid the literal 1/kappa of the reference at kappa = 0
    theta = kappa * ell
    expected = np.stack(
        [
            (1 - np.cos(theta)) / kappa * np.cos(phi),
            (1 - np.cos(theta)) / kappa * np.sin(phi),
            np.sin(theta) / kappa,
        ],
        axis=-1,
    )
    np.testing.assert_allclose(cc.tip(kappa, phi, ell), expected, rtol=0, atol=1e-13)


@pytest.mark.parametrize(
    "angles_deg",
    [
        (60.0, 180.0, 300.0),
        (90.0, 210.0, 330.0),
        (10.0, 95.0, 170.0, 300.0),
        (0.0, 40.0, 100.0, 190.0, 250.0, 330.0),
    ],
)
def test_lengths_round_trip(angles_deg):
    rng = np.random.default_rng(RNG_SEED)
    angles = np.radians(angles_deg)
    radius = rng.uniform(0.008, 0.015, angles.size)
    kappa, phi, ell = _random_configs(rng, 2000)
    lengths = cc.lengths_from_config(kappa, phi, ell, radius, angles)
    assert lengths.shape == (2000, angles.size)
    kappa_est, phi_est, ell_est = cc.config_from_lengths(lengths, radius, angles)
    np.testing.assert_allclose(ell_est, ell, rtol=0, atol=1e-12)
    np.testing.assert_allclose(kappa_est, kappa, rtol=1e-9, atol=1e-11)
    bent = kappa > 1e-3
    wrapped = np.angle(np.exp(1j * (phi_est - phi)))
    np.testing.assert_allclose(wrapped[bent], 0.0, atol=1e-9)
    # kappa = 0 exactly: phi is pinned to 0 and kappa is exactly 0.
    assert kappa[0] == 0.0 and kappa_est[0] == 0.0 and phi_est[0] == 0.0


def test_straight_arm_gives_exact_zero():
    angles = np.radians([60.0, 180.0, 300.0])
    lengths = np.full((5, 3), 0.1)  # 0.1 is not exactly representable
    kappa, phi, ell = cc.config_from_lengths(lengths, 0.01, angles)
    np.testing.assert_array_equal(kappa, 0.0)
    np.testing.assert_array_equal(phi, 0.0)
    np.testing.assert_allclose(ell, 0.1, rtol=1e-15)


def test_noisy_lengths_least_squares_is_unbiased():
    # With N > 3 the fit averages: a zero-mean perturbation orthogonal to the model columns
    # does not move the estimate at all.
    angles = np.radians([0.0, 90.0, 180.0, 270.0])
    lengths = cc.lengths_from_config(5.0, 0.3, 0.2, 0.01, angles)
    perturbed = lengths + 1e-4 * np.array([1.0, -1.0, 1.0, -1.0])  # orthogonal to 1, cos, sin
    np.testing.assert_allclose(
        cc.config_from_lengths(perturbed, 0.01, angles),
        cc.config_from_lengths(lengths, 0.01, angles),
        atol=1e-12,
    )


def test_thesis_eqs_4_11_to_4_13_agree():
    rng = np.random.default_rng(RNG_SEED)
    delta = 0.012
    angles = np.radians([90.0, 210.0, 330.0])
    kappa, phi, ell = _random_configs(rng, 1000)
    lengths = cc.lengths_from_config(kappa, phi, ell, delta, angles)
    l1, l2, l3 = lengths[:, 0], lengths[:, 1], lengths[:, 2]
    kappa_thesis = (
        # clip the rounding of the thesis form's own cancellation at kappa = 0
        2
        * np.sqrt(np.maximum(l1**2 + l2**2 + l3**2 - l1 * l2 - l1 * l3 - l2 * l3, 0.0))
        / (delta * (l1 + l2 + l3))
    )
    phi_thesis = np.arctan2(l2 + l3 - 2 * l1, np.sqrt(3) * (l2 - l3))
    ell_thesis = (l1 + l2 + l3) / 3
    kappa_est, phi_est, ell_est = cc.config_from_lengths(lengths, delta, angles)
    np.testing.assert_allclose(ell_est, ell_thesis, rtol=1e-13)
    np.testing.assert_allclose(kappa_est, kappa_thesis, rtol=1e-8, atol=1e-9)
    bent = kappa > 1e-3
    np.testing.assert_allclose(np.angle(np.exp(1j * (phi_est - phi_thesis)))[bent], 0.0, atol=1e-9)


def test_tip_round_trip_beyond_90_and_180_degrees():
    rng = np.random.default_rng(RNG_SEED)
    kappa, phi, ell = _random_configs(rng, 5000)
    kappa_est, phi_est, ell_est = cc.config_from_tip(cc.tip(kappa, phi, ell))
    np.testing.assert_allclose(ell_est, ell, rtol=1e-9)
    np.testing.assert_allclose(kappa_est, kappa, rtol=1e-9, atol=1e-9)
    bent = kappa * ell > 1e-6
    np.testing.assert_allclose(np.angle(np.exp(1j * (phi_est - phi)))[bent], 0.0, atol=1e-9)
    assert np.all(phi_est[~bent] == 0.0)
    # Bent beyond 180 degrees the tip is below the base plane: an arcsin form cannot do this.
    assert np.any(cc.tip(kappa, phi, ell)[:, 2] < 0)


def test_config_from_tip_limits():
    kappa, phi, ell = cc.config_from_tip(np.array([[0.0, 0.0, 0.3], [0.0, 0.0, 0.0]]))
    np.testing.assert_array_equal(kappa, [0.0, 0.0])
    np.testing.assert_array_equal(phi, [0.0, 0.0])
    np.testing.assert_array_equal(ell, [0.3, 0.0])
    kappa, _, ell = cc.config_from_tip(np.array([0.0, 0.0, -0.1]))
    assert kappa == 0.0 and ell == np.inf
    # Tiny lateral offsets: finite, and ell tends to z.
    kappa, phi, ell = cc.config_from_tip(np.array([[1e-300, 0.0, 0.2], [0.0, 1e-12, 0.2]]))
    np.testing.assert_allclose(ell, 0.2, rtol=1e-15)
    np.testing.assert_allclose(kappa, [2 * 1e-300 / 0.04, 2 * 1e-12 / 0.04], rtol=1e-12)
    np.testing.assert_allclose(phi, [0.0, np.pi / 2])


def test_small_curvature_is_finite_and_continuous():
    ell, phi = 0.25, 0.8
    kappas = np.concatenate([[0.0], np.logspace(-300, -1, 300)])
    points = cc.tip(kappas, phi, ell)
    assert np.all(np.isfinite(points))
    theta = kappas * ell
    radial_series = kappas * ell**2 / 2 * (1 - theta**2 / 12 + theta**4 / 360 - theta**6 / 20160)
    axial_series = ell * (1 - theta**2 / 6 + theta**4 / 120 - theta**6 / 5040)
    np.testing.assert_allclose(np.hypot(points[:, 0], points[:, 1]), radial_series, rtol=1e-13)
    np.testing.assert_allclose(points[:, 2], axial_series, rtol=1e-14)
    np.testing.assert_allclose(cc.tip(1e-12, phi, ell), cc.tip(0.0, phi, ell), atol=1e-13)
    np.testing.assert_array_equal(cc.tip(0.0, phi, ell), [0.0, 0.0, ell])
    assert np.all(np.isfinite(cc.frame(kappas, phi, ell)))
    assert np.all(np.isfinite(cc.backbone(kappas, phi, ell, np.linspace(0, 1, 5))))


def test_lengths_linear_in_radius_and_shorten_toward_bend():
    angles = np.radians([0.0, 120.0, 240.0])
    kappa, phi, ell = 4.0, np.radians(120.0), 0.2
    at_zero = cc.lengths_from_config(kappa, phi, ell, 0.0, angles)
    np.testing.assert_allclose(at_zero, ell, rtol=1e-15)
    r1, r2 = 0.005, 0.02
    l1 = cc.lengths_from_config(kappa, phi, ell, r1, angles)
    l2 = cc.lengths_from_config(kappa, phi, ell, r2, angles)
    mid = cc.lengths_from_config(kappa, phi, ell, (r1 + r2) / 2, angles)
    np.testing.assert_allclose(mid, (l1 + l2) / 2, rtol=1e-14)
    np.testing.assert_allclose((l2 - l1) / (r2 - r1), (at_zero - l1) / (0.0 - r1), rtol=1e-9)
    # The sensor at the bending direction is the shortest, by ell * kappa * r.
    assert np.argmin(l1) == 1
    np.testing.assert_allclose(l1[1], ell * (1 - kappa * r1), rtol=1e-14)
    # Per-sensor radii.
    radii = np.array([0.01, 0.02, 0.03])
    per_sensor = cc.lengths_from_config(kappa, phi, ell, radii, angles)
    for i, radius in enumerate(radii):
        np.testing.assert_allclose(
            per_sensor[i], cc.lengths_from_config(kappa, phi, ell, radius, angles)[i]
        )


def test_broadcasting_and_shapes():
    kappa = np.linspace(0.0, 10.0, 4)[:, None]
    phi = np.linspace(-3.0, 3.0, 5)[None, :]
    ell = 0.2
    assert cc.tip(kappa, phi, ell).shape == (4, 5, 3)
    assert cc.frame(kappa, phi, ell).shape == (4, 5, 4, 4)
    assert cc.backbone(kappa, phi, ell, np.linspace(0, 1, 7)).shape == (4, 5, 7, 3)
    assert cc.tip(1.0, 0.0, 0.1).shape == (3,)
    assert cc.frame(1.0, 0.0, 0.1).shape == (4, 4)
    angles = np.radians([0.0, 100.0, 200.0, 290.0])
    lengths = cc.lengths_from_config(kappa, phi, ell, 0.01, angles)
    assert lengths.shape == (4, 5, 4)
    out = cc.config_from_lengths(lengths, 0.01, angles)
    assert all(a.shape == (4, 5) for a in out)
    single = cc.config_from_lengths(lengths[1, 2], 0.01, angles)
    assert all(np.shape(a) == () for a in single)
    np.testing.assert_allclose(
        cc.backbone(kappa, phi, ell, [1.0])[..., 0, :], cc.tip(kappa, phi, ell), atol=1e-15
    )
    tips = cc.tip(kappa, phi, ell)
    assert all(a.shape == (4, 5) for a in cc.config_from_tip(tips))


@pytest.mark.parametrize(
    ("angles_deg", "radius"),
    [
        ((0.0, 120.0), 0.01),  # N < 3
        ((0.0, 0.0, 0.0), 0.01),  # coincident
        ((0.0, 180.0, 0.0), 0.01),  # collinear through the centre
        ((0.0, 120.0, 240.0), 0.0),  # all on the centre line
    ],
)
def test_degenerate_geometry_raises(angles_deg, radius):
    angles = np.radians(angles_deg)
    with pytest.raises(ValueError):
        cc.config_from_lengths(np.full(angles.size, 0.2), radius, angles)


def test_bad_shapes_raise():
    angles = np.radians([0.0, 120.0, 240.0])
    with pytest.raises(ValueError, match="shape"):
        cc.config_from_lengths(np.zeros((5, 4)), 0.01, angles)
    with pytest.raises(ValueError, match="radius"):
        cc.config_from_lengths(np.zeros((5, 3)), [0.01, 0.02], angles)
    with pytest.raises(ValueError, match="xyz"):
        cc.config_from_tip(np.zeros((5, 2)))
