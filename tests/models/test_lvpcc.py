"""Tests of softlab.models.lvpcc.

References: the forward model (round trips), an independent numerical quadrature of the
heading for the backbone, and the paper's printed eqs (1)-(3) of Sorensen & Killpack (with its P2
read as M2's attachment point from the base).
"""

import numpy as np
import pytest
from scipy.integrate import quad

from softlab.models import lvpcc

H = 0.25  # m, the paper's joint length
R = 0.02  # m


def _random_joint(rng, count, pt_low, pt_high, max_angle=np.pi):
    Pt = rng.uniform(pt_low, pt_high, count)
    alpha1 = rng.uniform(-max_angle, max_angle, count)
    alpha2 = rng.uniform(-max_angle, max_angle, count)
    return Pt, alpha1, alpha2


@pytest.mark.parametrize(("P1", "P2"), [(0.7, 0.6), (0.9, 0.9), (0.55, 0.5), (0.3, 0.4)])
def test_round_trip_inside_observable_interval(P1, P2):
    rng = np.random.default_rng(7)
    s_lo, s_hi = sorted([P1 * H, (1 - P2) * H])
    margin = 0.02 * (s_hi - s_lo)
    Pt, alpha1, alpha2 = _random_joint(rng, 5000, s_lo + margin, s_hi - margin)
    M1, M2, alpha = lvpcc.sensor_lengths(Pt, alpha1, alpha2, H, R, P1, P2)
    est = lvpcc.estimate(M1, M2, alpha, H, R, P1, P2)
    # Keep samples whose two curvatures differ enough for Pt to be well conditioned.
    kink = np.abs(alpha1 / Pt - alpha2 / (H - Pt)) * H
    good = kink > 1e-3
    assert good.mean() > 0.95
    np.testing.assert_allclose(est.Pt[good], Pt[good], rtol=0, atol=1e-9)
    np.testing.assert_allclose(est.alpha1[good], alpha1[good], rtol=0, atol=1e-9)
    np.testing.assert_allclose(est.alpha2[good], alpha2[good], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(est.flags[good], 0)
    np.testing.assert_allclose(est.alpha1 + est.alpha2, alpha, atol=1e-14)


def test_transition_outside_overlap_is_clipped_and_flagged():
    rng = np.random.default_rng(8)
    P1, P2 = 0.7, 0.6
    s_lo, s_hi = (1 - P2) * H, P1 * H
    before = _random_joint(rng, 500, 0.0, s_lo * 0.98)
    after = _random_joint(rng, 500, s_hi * 1.02, H)
    for (Pt, alpha1, alpha2), end in ((before, s_lo), (after, s_hi)):
        M1, M2, alpha = lvpcc.sensor_lengths(Pt, alpha1, alpha2, H, R, P1, P2)
        est = lvpcc.estimate(M1, M2, alpha, H, R, P1, P2)
        kink = np.abs(alpha1 / np.maximum(Pt, 1e-300) - alpha2 / np.maximum(H - Pt, 1e-300))
        good = kink * H > 1e-3
        assert np.all(est.flags[good] & lvpcc.BOUNDARY)
        assert np.all(~est.flags[good] & lvpcc.SINGULAR)
        np.testing.assert_allclose(est.Pt[good], end, atol=1e-12)
        # The clipped estimate still reproduces every measurement exactly.
        again = lvpcc.sensor_lengths(est.Pt, est.alpha1, est.alpha2, H, R, P1, P2)
        np.testing.assert_allclose(again[0], M1, atol=1e-13)
        np.testing.assert_allclose(again[1], M2, atol=1e-13)
        np.testing.assert_allclose(again[2], alpha, atol=1e-13)


@pytest.mark.parametrize("alpha", [0.0, 0.4, -2.5])
def test_single_arc_is_singular_fallback(alpha):
    P1, P2 = 0.7, 0.6
    # One arc of angle alpha, written with an arbitrary transition point.
    Pt = 0.1
    M1, M2, tip_angle = lvpcc.sensor_lengths(Pt, alpha * Pt / H, alpha * (1 - Pt / H), H, R, P1, P2)
    est = lvpcc.estimate(M1, M2, tip_angle, H, R, P1, P2)
    assert est.flags == lvpcc.SINGULAR | lvpcc.FALLBACK
    np.testing.assert_allclose(est.Pt, 0.5 * ((1 - P2) * H + P1 * H))
    np.testing.assert_allclose(est.alpha1, alpha * est.Pt / H, atol=1e-15)
    np.testing.assert_allclose(est.alpha1 + est.alpha2, alpha, atol=1e-15)
    # Same shape as the true single arc.
    fractions = np.linspace(0, 1, 10)
    np.testing.assert_allclose(
        lvpcc.backbone(est.Pt, est.alpha1, est.alpha2, H, fractions),
        lvpcc.backbone(Pt, alpha * Pt / H, alpha * (1 - Pt / H), H, fractions),
        atol=1e-15,
    )


def test_no_nan_on_a_grid_including_straight():
    P1, P2 = 0.7, 0.6
    Pt = np.linspace(0.0, H, 21)[:, None, None]
    angles = np.concatenate([np.linspace(-np.pi, np.pi, 13), [0.0, 1e-12, -1e-300]])
    alpha1 = angles[None, :, None]
    alpha2 = angles[None, None, :]
    M1, M2, alpha = lvpcc.sensor_lengths(Pt, alpha1, alpha2, H, R, P1, P2)
    est = lvpcc.estimate(M1, M2, alpha, H, R, P1, P2)
    for field in est[:3]:
        assert field.shape == (21, 16, 16)
        assert np.all(np.isfinite(field))
    assert np.all(est.flags & lvpcc.INVALID == 0)
    assert np.all((est.Pt >= (1 - P2) * H) & (est.Pt <= P1 * H))
    points = lvpcc.backbone(est.Pt, est.alpha1, est.alpha2, H, np.linspace(0, 1, 10))
    assert np.all(np.isfinite(points))
    assert np.all(np.isfinite(lvpcc.backbone(Pt, alpha1, alpha2, H, np.linspace(0, 1, 10))))
    # Arbitrary (inconsistent) measurements stay finite too.
    grid = np.meshgrid(np.linspace(0.1, 0.2, 9), np.linspace(0.05, 0.15, 9), np.linspace(-3, 3, 9))
    est = lvpcc.estimate(*grid, H, R, P1, P2)
    assert all(np.all(np.isfinite(field)) for field in est[:3])


def test_non_finite_input_is_flagged_invalid():
    est = lvpcc.estimate([0.17, np.nan], [0.15, 0.15], [0.0, 0.0], H, R, 0.7, 0.6)
    assert est.flags[1] == lvpcc.INVALID and est.flags[0] & lvpcc.INVALID == 0
    assert np.isnan(est.Pt[1]) and np.isfinite(est.Pt[0])


def _reference_point(Pt, alpha1, alpha2, s):
    """Integrate (cos psi, sin psi) of an explicitly written piecewise-linear heading."""

    def psi(t):
        if t <= Pt:
            return alpha1 * t / Pt
        return alpha1 + alpha2 * (t - Pt) / (H - Pt)

    breaks = [Pt] if 0 < Pt < s else None
    x = quad(lambda t: np.cos(psi(t)), 0, s, points=breaks, epsabs=1e-14, epsrel=1e-13)[0]
    y = quad(lambda t: np.sin(psi(t)), 0, s, points=breaks, epsabs=1e-14, epsrel=1e-13)[0]
    return x, y


@pytest.mark.parametrize(
    ("Pt", "alpha1", "alpha2"),
    [
        (0.1, 0.0, 0.0),
        (0.1, 0.8, -0.3),
        (0.05, 2.5, 1.5),
        (0.2, -1.0, 3.0),
        (1e-3, 0.0, 4.0),
        (0.24, 5.0, 1e-12),
    ],
)
def test_backbone_matches_heading_quadrature(Pt, alpha1, alpha2):
    fractions = np.linspace(0.0, 1.0, 11)
    points = lvpcc.backbone(Pt, alpha1, alpha2, H, fractions)
    assert points.shape == (11, 2)
    expected = np.array([_reference_point(Pt, alpha1, alpha2, f * H) for f in fractions])
    np.testing.assert_allclose(points, expected, rtol=0, atol=1e-12)


def test_backbone_edge_transitions_and_sign():
    fractions = np.linspace(0.0, 1.0, 5)
    # Pt = 0 or h: the whole joint is arc 2 or arc 1.
    whole = lvpcc.backbone(0.0, 0.0, 1.2, H, fractions)
    np.testing.assert_allclose(lvpcc.backbone(H, 1.2, 0.0, H, fractions), whole, atol=1e-15)
    np.testing.assert_allclose(
        lvpcc.backbone(0.1, 0.1 / H * 1.2, (1 - 0.1 / H) * 1.2, H, fractions), whole, atol=1e-15
    )
    np.testing.assert_array_equal(whole[0], [0.0, 0.0])
    # A positive angle bends toward +y and shortens both sensors.
    assert np.all(whole[1:, 1] > 0)
    M1, M2, _ = lvpcc.sensor_lengths(0.1, 0.5, 0.5, H, R, 0.7, 0.6)
    assert M1 < 0.7 * H and M2 < 0.6 * H
    np.testing.assert_allclose(
        lvpcc.sensor_lengths(0.1, 0.0, 0.0, H, R, 0.7, 0.6), (0.7 * H, 0.6 * H, 0.0)
    )


def test_paper_equations_with_reinterpreted_p2_agree():
    rng = np.random.default_rng(9)
    P1, P2 = 0.7, 0.6
    Pt, alpha1, alpha2 = _random_joint(rng, 200, (1 - P2) * H * 1.02, P1 * H * 0.98, 1.0)
    M1, M2, a = lvpcc.sensor_lengths(Pt, alpha1, alpha2, H, R, P1, P2)
    # the paper's P2: M2's attachment point from the base
    pt, a1, a2 = lvpcc.paper_equations(M1, M2, a, H, R, P1, 1 - P2)
    est = lvpcc.estimate(M1, M2, a, H, R, P1, P2)
    kink = np.abs(alpha1 / Pt - alpha2 / (H - Pt)) * H
    good = kink > 1e-2
    np.testing.assert_allclose((pt * H)[good], est.Pt[good], atol=1e-10)
    np.testing.assert_allclose(a1[good], est.alpha1[good], atol=1e-9)
    np.testing.assert_allclose(a2[good], est.alpha2[good], atol=1e-9)
    # Read literally (P2 = M2's straight-length fraction) the printed equations are wrong.
    literal, _, _ = lvpcc.paper_equations(M1, M2, a, H, R, P1, P2)
    assert np.max(np.abs(literal * H - Pt)) > 1e-3


def test_broadcasting_and_validation():
    Pt = np.full((3, 1), 0.1)
    alpha1 = np.linspace(-1, 1, 4)
    M1, M2, alpha = lvpcc.sensor_lengths(Pt, alpha1, 0.3, H, R, 0.7, 0.6)
    assert M1.shape == M2.shape == alpha.shape == (3, 4)
    est = lvpcc.estimate(M1, M2, alpha, H, R, 0.7, 0.6)
    assert all(field.shape == (3, 4) for field in est)
    assert est.flags.dtype.kind == "i"
    assert lvpcc.backbone(Pt, alpha1, 0.3, H, np.linspace(0, 1, 7)).shape == (3, 4, 7, 2)
    with pytest.raises(ValueError, match="P1"):
        lvpcc.estimate(M1, M2, alpha, H, R, 1.0, 0.6)
    with pytest.raises(ValueError, match="P1"):
        lvpcc.sensor_lengths(Pt, alpha1, 0.3, H, R, 0.7, 0.0)
    with pytest.raises(ValueError, match="positive"):
        lvpcc.estimate(M1, M2, alpha, H, 0.0, 0.7, 0.6)


def test_heading_is_piecewise_linear_and_continuous():
    s = np.linspace(0.0, H, 101)
    psi = lvpcc.heading(0.1, 0.6, -0.2, H, s)
    np.testing.assert_allclose(psi[[0, -1]], [0.0, 0.4], atol=1e-15)
    np.testing.assert_allclose(lvpcc.heading(0.1, 0.6, -0.2, H, 0.1), 0.6, atol=1e-15)
    expected = np.where(s <= 0.1, 0.6 * s / 0.1, 0.6 - 0.2 * (s - 0.1) / (H - 0.1))
    np.testing.assert_allclose(psi, expected, atol=1e-15)
    # Zero-length arcs divide by nothing.
    np.testing.assert_allclose(lvpcc.heading(0.0, 0.0, 1.0, H, s), s / H, atol=1e-15)
    np.testing.assert_allclose(lvpcc.heading(H, 1.0, 0.0, H, s), s / H, atol=1e-15)
