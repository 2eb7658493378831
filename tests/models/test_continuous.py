"""Tests of softlab.models.continuous.

References: Gauss-Legendre vs Fresnel vs scipy.integrate.quad of the heading integrals, the
straight-line and circular-arc closed forms, and a synthetic system-identification data set.
"""

from math import factorial

import numpy as np
import pytest
from scipy.integrate import quad

from softlab.models import continuous as ct


def _quad_tip(n, c, length):
    def heading(l):
        return c * l**n / factorial(n)

    x = quad(lambda l: np.cos(heading(l)), 0, length, epsabs=1e-14, epsrel=1e-13, limit=400)[0]
    y = quad(lambda l: np.sin(heading(l)), 0, length, epsabs=1e-14, epsrel=1e-13, limit=400)[0]
    return np.array([x, y, heading(length)])


def test_fresnel_closed_form_matches_quadrature():
    rng = np.random.default_rng(3)
    length = rng.uniform(0.3, 1.3, 2000)
    theta = rng.uniform(-4 * np.pi, 4 * np.pi, 2000)
    theta[:3] = (0.0, 1e-300, -1e-12)
    c = ct.sharpness(2, theta, length)
    fresnel_tip = ct.tip(2, c, length)
    quadrature_tip = ct.tip(2, c, length, method="quadrature")
    np.testing.assert_allclose(fresnel_tip, quadrature_tip, rtol=0, atol=1e-10)
    assert np.all(np.isfinite(fresnel_tip))
    np.testing.assert_allclose(fresnel_tip[..., 2], theta, rtol=1e-14)


@pytest.mark.parametrize("n", [0, 1, 2, 3, 4, 5, 6])
@pytest.mark.parametrize("theta", [0.0, 0.3, -1.2, np.pi / 2, np.pi, 3 * np.pi, -8 * np.pi])
def test_tip_matches_adaptive_quad(n, theta):
    length = 0.8
    c = ct.sharpness(n, theta, length)
    np.testing.assert_allclose(ct.tip(n, c, length), _quad_tip(n, c, length), atol=1e-12)
    np.testing.assert_allclose(
        ct.tip(n, c, length, method="quadrature"), _quad_tip(n, c, length), atol=1e-12
    )


def test_order_zero_is_straight_at_constant_heading():
    c = np.array([0.0, 0.4, -1.0])
    length = np.array([1.0, 0.5, 2.0])
    expected = np.stack([length * np.cos(c), length * np.sin(c), c], axis=-1)
    np.testing.assert_allclose(ct.tip(0, c, length), expected, atol=1e-15)
    np.testing.assert_allclose(ct.tip(0, c, length, method="quadrature"), expected, atol=1e-14)


def test_order_one_is_a_circular_arc():
    c = np.array([0.5, 2.0, 6.0, -3.0])  # curvature, 1/m
    length = 1.0
    theta = c * length
    expected = np.stack([np.sin(theta) / c, (1 - np.cos(theta)) / c, theta], axis=-1)
    np.testing.assert_allclose(ct.tip(1, c, length), expected, atol=1e-15)
    np.testing.assert_allclose(ct.tip(1, c, length, method="quadrature"), expected, atol=1e-13)
    np.testing.assert_array_equal(ct.tip(1, 0.0, 0.7), [0.7, 0.0, 0.0])


def test_backbone_shape_and_consistency():
    c = np.array([[1.0], [3.0]])
    length = np.array([0.5, 0.9, 1.2])
    fractions = np.linspace(0, 1, 6)
    points = ct.backbone(2, c, length, fractions)
    assert points.shape == (2, 3, 6, 3)
    np.testing.assert_allclose(points[..., -1, :], ct.tip(2, c, length), atol=1e-15)
    np.testing.assert_array_equal(points[..., 0, :], 0.0)
    # Each point is the integral up to f * L with the same sharpness.
    np.testing.assert_allclose(points[1, 2, 3], _quad_tip(2, 3.0, 1.2 * fractions[3]), atol=1e-12)


def test_paper_taylor_series_five_terms_error_at_90_degrees():
    # The paper's eq (3) with five terms (i = 0..4), corrected for frame and sign.
    for n, low, high in ((1, 2e-6, 3e-6), (2, 1e-6, 1.5e-6)):
        length = 1.0
        c = ct.sharpness(n, np.pi / 2, length)
        exact = ct.tip(n, c, length)
        error = np.hypot(*(ct.tip_series(n, c, length, terms=5) - exact)[:2])
        assert low < error < high
        # The series converges to the exact form with more terms.
        np.testing.assert_allclose(ct.tip_series(n, c, length, terms=12), exact, atol=1e-14)
    # Without the alternating sign the "series" is far off.
    c = ct.sharpness(2, np.pi / 2, 1.0)
    theta = np.pi / 2
    no_sign = sum(theta ** (2 * i) / (factorial(2 * i) * (4 * i + 1)) for i in range(5))
    assert abs(no_sign - ct.tip(2, c, 1.0)[0]) > 0.4


def _synthetic_tip_data(rng, order, length0, K, count=20, noise=1e-3):
    theta = np.linspace(0.0, np.pi / 2, count)
    lengths = ct.length_at_angle(theta, length0, K)
    tips = ct.tip(order, ct.sharpness(order, theta, lengths), lengths)
    tips[:, :2] += rng.normal(0.0, noise, (count, 2))
    tips[:, 2] = theta
    return tips, lengths


@pytest.mark.parametrize(("order", "length0", "K"), [(2, 0.8, 0.06), (1, 0.5, 0.02), (3, 1.2, 0.1)])
def test_fit_recovers_order_length_and_sharpness(order, length0, K):
    rng = np.random.default_rng(11)
    tips, lengths = _synthetic_tip_data(rng, order, length0, K)
    result = ct.fit(tips)
    assert result.order == order
    assert set(result.rms_by_order) == {1, 2, 3, 4, 5}
    assert result.rms_by_order[order] == result.rms_error
    assert abs(result.length0 - length0) < 3e-3
    assert abs(result.K - K) < 5e-3
    assert result.rms_error < 2e-3  # about the 1 mm noise per axis
    np.testing.assert_allclose(result.relative_error, result.rms_error / result.length0)
    true_c = ct.sharpness(order, tips[:, 2], lengths)
    np.testing.assert_allclose(result.sharpness, true_c, rtol=0.03)
    # Known L0: only K is fitted.
    known = ct.fit(tips, length0=length0)
    assert known.order == order and known.length0 == length0
    assert abs(known.K - K) < 5e-3


def test_fit_exact_data_is_exact():
    rng = np.random.default_rng(12)
    tips, _ = _synthetic_tip_data(rng, 2, 0.9, 0.05, noise=0.0)
    result = ct.fit(tips, orders=[1, 2, 3])
    assert result.order == 2
    np.testing.assert_allclose([result.length0, result.K], [0.9, 0.05], atol=1e-12)
    assert result.rms_error < 1e-12


def test_validation():
    with pytest.raises(ValueError, match="order"):
        ct.tip(1.5, 1.0, 1.0)
    with pytest.raises(ValueError, match="order"):
        ct.tip(-1, 1.0, 1.0)
    with pytest.raises(ValueError, match="method"):
        ct.tip(2, 1.0, 1.0, method="fresnel")
    with pytest.raises(ValueError, match="shape"):
        ct.fit(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="vary"):
        ct.fit(np.column_stack([np.ones(5), np.zeros(5), np.zeros(5)]))
