"""Planar continuous-curvature model of order n (a single monomial heading).

After "Modeling and experimental verification of a continuous curvature-based soft growing
manipulator" (the growing-robot paper). The heading along the arc length ``l`` in [0, L] is::

    theta(l) = c * l**n / n!

so the curvature is ``c * l**(n-1) / (n-1)!``: ``n = 0`` is a straight body at the constant
heading ``c``, ``n = 1`` is constant curvature ``c`` (a circular arc), ``n = 2`` a clothoid
(curvature growing linearly toward the tip, as a tip moment on a soft body gives). ``c`` is the
"sharpness" in rad / m**n. The body shortens as it steers: ``L(theta) = L0 - K * theta`` with
``theta`` the tip angle and ``K`` in m / rad.

Convention
----------
* Planar frame, base at the origin, ``x`` along the undeformed axis, ``y`` lateral; ``theta``
  measured from +x toward +y. The tip is ``x = int_0^L cos(theta(l)) dl``,
  ``y = int_0^L sin(theta(l)) dl``.
* With ``t = l / L`` and the tip angle ``Theta = c L**n / n!`` the tip is
  ``L * (int_0^1 cos(Theta t**n) dt, int_0^1 sin(Theta t**n) dt)``: the shape depends only on
  ``(n, Theta)`` and scales with ``L``.
* The paper's figures are rotated by 90 degrees (the undeformed robot points along -y, base
  angle 0 at ``(0, -L0)``): ``(x_fig, y_fig) = (y, -x)`` for a robot bending toward +x_fig.

Evaluation: closed forms for ``n = 0`` (straight), ``n = 1`` (``L sinc(Theta/2)`` chord at
``Theta/2``) and ``n = 2``, for which ``theta = c l**2 / 2``; substituting
``pi u**2 / 2 = c l**2 / 2`` (``u = l sqrt(|c| / pi)``) gives, with the Fresnel integrals
``S, C = scipy.special.fresnel`` and ``z = L sqrt(|c| / pi) = sqrt(2 |Theta| / pi)``::

    x = L * C(z) / z          y = sign(c) * L * S(z) / z

Other orders use Gauss-Legendre quadrature on [0, 1] with a node count chosen from ``n`` and the
largest ``|Theta|`` (absolute error below 1e-12 L in tests up to ``|Theta| = 8 pi``).

Notes on the source
-------------------
The growing-robot paper's eq (3) (the Taylor-series "linearisation" used by its genetic-algorithm
IK) is printed in the figure's frame, without the alternating sign ``(-1)**i`` of the cosine/sine
series, and with a garbled denominator. Its corrected form is :func:`tip_series`; with five terms
(``i = 0..4``) it is only accurate to about 1e-6 L to 3e-6 L at 90 degrees (n = 2 and n = 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import numpy as np
from numpy.polynomial.legendre import leggauss
from scipy.special import fresnel

from softlab.models.cc import _cos_sin, _sinc

__all__ = [
    "tip_angle",
    "sharpness",
    "length_at_angle",
    "tip",
    "backbone",
    "tip_series",
    "ContinuousFit",
    "fit",
]

# Elements per quadrature work block (samples x nodes), to bound memory.
_BLOCK_ELEMENTS = 1 << 20


def _order(n):
    if isinstance(n, bool) or int(n) != n or n < 0:
        raise ValueError(f"order n must be a non-negative integer, got {n!r}")
    return int(n)


def tip_angle(n, c, length):
    """Tip angle ``Theta = c L**n / n!``.

    Parameters
    ----------
    n : int
        Order of the curvature (>= 0).
    c : ndarray, shape (...), rad / m**n
        Sharpness.
    length : ndarray, shape (...), metres
        Arc length ``L`` of the body.

    Returns
    -------
    ndarray, shape (...), rad
        Heading at the tip.
    """
    n = _order(n)
    return np.asarray(c, dtype=float) * np.asarray(length, dtype=float) ** n / factorial(n)


def sharpness(n, theta, length):
    """Sharpness ``c = n! Theta / L**n`` that gives the tip angle ``Theta`` at length ``L``.

    Parameters
    ----------
    n : int
        Order of the curvature (>= 0).
    theta : ndarray, shape (...), rad
        Tip angle.
    length : ndarray, shape (...), metres
        Arc length ``L`` of the body, > 0.

    Returns
    -------
    ndarray, shape (...), rad / m**n
    """
    n = _order(n)
    return factorial(n) * np.asarray(theta, dtype=float) / np.asarray(length, dtype=float) ** n


def length_at_angle(theta, length0, K):
    """Body length ``L(theta) = L0 - K theta`` of a body that shortens as it steers.

    Parameters
    ----------
    theta : ndarray, shape (...), rad
        Tip angle.
    length0 : float or ndarray, metres
        Length when straight.
    K : float or ndarray, m / rad
        Shortening per radian of tip angle.

    Returns
    -------
    ndarray, shape (...), metres
    """
    return np.asarray(length0, dtype=float) - np.asarray(K, dtype=float) * np.asarray(
        theta, dtype=float
    )


def _quadrature_nodes(n, max_angle, nodes):
    if nodes is None:
        nodes = 16 + 2 * n + int(np.ceil(2.0 * max_angle))
    nodes = int(nodes)
    if nodes < 1:
        raise ValueError(f"nodes must be positive, got {nodes}")
    t, w = leggauss(nodes)
    return 0.5 * (t + 1.0), 0.5 * w


def _unit_tip_quadrature(n, theta, nodes=None):
    """(int_0^1 cos(theta t**n) dt, int_0^1 sin(theta t**n) dt) by Gauss-Legendre."""
    flat = theta.reshape(-1)
    max_angle = float(np.max(np.abs(flat))) if flat.size else 0.0
    t, w = _quadrature_nodes(n, max_angle, nodes)
    power = t**n
    cos_part = np.empty_like(flat)
    sin_part = np.empty_like(flat)
    block = max(1, _BLOCK_ELEMENTS // t.size)
    for start in range(0, flat.size, block):  # blocks of samples, not samples
        cos_phase, sin_phase = _cos_sin(flat[start : start + block, None] * power)
        cos_part[start : start + block] = cos_phase @ w
        sin_part[start : start + block] = sin_phase @ w
    return cos_part.reshape(theta.shape), sin_part.reshape(theta.shape)


def _unit_tip_fresnel(theta):
    """The n = 2 unit tip from the Fresnel integrals, z = sqrt(2 |theta| / pi)."""
    z = np.sqrt(2.0 / np.pi * np.abs(theta))
    s_z, c_z = fresnel(z)
    cos_part = np.ones_like(z)
    sin_part = np.zeros_like(z)
    nonzero = z != 0
    np.divide(c_z, z, out=cos_part, where=nonzero)
    np.divide(s_z, z, out=sin_part, where=nonzero)
    return cos_part, np.sign(theta) * sin_part


def _unit_tip_arc(theta):
    """The n = 1 unit tip: chord sinc(theta/2) at the heading theta/2."""
    half = 0.5 * theta
    cos_half, sin_half = _cos_sin(half)
    chord = _sinc(half, sin_half)
    return chord * cos_half, chord * sin_half


def tip(n, c, length, *, method="auto", nodes=None):
    """Tip position and angle of an order-n continuous-curvature body.

    Parameters
    ----------
    n : int
        Order of the curvature (>= 0).
    c : ndarray, shape (...), rad / m**n
        Sharpness.
    length : ndarray, shape (...), metres
        Arc length ``L`` of the body.
    method : {"auto", "quadrature"}
        ``"auto"`` uses the closed forms for n = 0, 1, 2 (Fresnel for n = 2) and quadrature
        otherwise; ``"quadrature"`` forces Gauss-Legendre quadrature for every order.
    nodes : int, optional
        Gauss-Legendre node count; by default ``16 + 2 n + ceil(2 max|Theta|)``.

    Returns
    -------
    ndarray, shape (..., 3)
        ``(x, y, theta)``: tip position (m) and tip angle (rad), base at the origin, ``x`` along
        the undeformed axis.
    """
    n = _order(n)
    if method not in ("auto", "quadrature"):
        raise ValueError(f"method must be 'auto' or 'quadrature', got {method!r}")
    c, length = np.broadcast_arrays(np.asarray(c, dtype=float), np.asarray(length, dtype=float))
    theta = tip_angle(n, c, length)
    if method == "quadrature" or n > 2:
        unit_x, unit_y = _unit_tip_quadrature(n, theta, nodes)
    elif n == 2:
        unit_x, unit_y = _unit_tip_fresnel(theta)
    elif n == 1:
        unit_x, unit_y = _unit_tip_arc(theta)
    else:
        unit_x, unit_y = _cos_sin(theta)
    out = np.empty(theta.shape + (3,))
    out[..., 0] = length * unit_x
    out[..., 1] = length * unit_y
    out[..., 2] = theta
    return out


def backbone(n, c, length, fractions, *, method="auto", nodes=None):
    """Points and headings along an order-n continuous-curvature body.

    Parameters
    ----------
    n : int
        Order of the curvature (>= 0).
    c : ndarray, shape (...), rad / m**n
        Sharpness.
    length : ndarray, shape (...), metres
        Arc length ``L`` of the body.
    fractions : ndarray, shape (F,), 1
        Arc-length fractions ``l / L`` of the wanted points, in [0, 1].
    method, nodes
        As for :func:`tip`.

    Returns
    -------
    ndarray, shape (..., F, 3)
        ``(x, y, theta)`` at each point: position (m) and heading (rad).
    """
    fractions = np.asarray(fractions, dtype=float)
    if fractions.ndim != 1:
        raise ValueError(f"fractions must have shape (F,), got shape {fractions.shape}")
    c, length = np.broadcast_arrays(np.asarray(c, dtype=float), np.asarray(length, dtype=float))
    return tip(n, c[..., None], length[..., None] * fractions, method=method, nodes=nodes)


def tip_series(n, c, length, terms=5):
    """Truncated Taylor series of the tip (the growing-robot paper's eq (3), corrected).

    With ``Theta = c L**n / n!``::

        x = L sum_i (-1)**i Theta**(2i)   / ((2i)!   (2i n + 1))
        y = L sum_i (-1)**i Theta**(2i+1) / ((2i+1)! ((2i+1) n + 1))

    for ``i = 0 .. terms - 1``. Provided to quantify the paper's approximation; use :func:`tip`
    for accurate values.

    Parameters
    ----------
    n : int
        Order of the curvature (>= 0).
    c : ndarray, shape (...), rad / m**n
        Sharpness.
    length : ndarray, shape (...), metres
        Arc length ``L`` of the body.
    terms : int
        Number of terms of each series (the paper uses 5).

    Returns
    -------
    ndarray, shape (..., 3)
        ``(x, y, theta)`` as for :func:`tip`.
    """
    n = _order(n)
    c, length = np.broadcast_arrays(np.asarray(c, dtype=float), np.asarray(length, dtype=float))
    theta = tip_angle(n, c, length)
    i = np.arange(int(terms))
    even, odd = 2 * i, 2 * i + 1
    fact_even = np.array([factorial(m) for m in even], dtype=float)
    fact_odd = np.array([factorial(m) for m in odd], dtype=float)
    sign = (-1.0) ** i
    powers = theta[..., None]
    unit_x = (sign * powers**even / (fact_even * (even * n + 1))).sum(axis=-1)
    unit_y = (sign * powers**odd / (fact_odd * (odd * n + 1))).sum(axis=-1)
    return np.stack([length * unit_x, length * unit_y, theta], axis=-1)


@dataclass(frozen=True)
class ContinuousFit:
    """Result of :func:`fit`.

    order : int                  best order n
    length0 : float, metres      length when straight, L0
    K : float, m / rad           shortening per radian of tip angle
    sharpness : ndarray (M,)     per-sample sharpness c (rad / m**n) at the fitted length
    rms_error : float, metres    RMS Euclidean tip-position error of the best order
    relative_error : float       ``rms_error / length0`` (the paper's Table I percentage / 100)
    rms_by_order : dict          ``{n: rms_error}`` for every order tried
    """

    order: int
    length0: float
    K: float
    sharpness: np.ndarray
    rms_error: float
    relative_error: float
    rms_by_order: dict


def _fit_order(n, xy, theta, length0):
    """Least-squares (L0, K) for one order; returns (L0, K, rms)."""
    unit = tip(n, sharpness(n, theta, 1.0), 1.0)[:, :2]  # shape at unit length, per angle
    if length0 is None:
        # xy ~ L0 * unit - K * theta * unit: linear in (L0, K).
        design = np.stack([unit.reshape(-1), -(theta[:, None] * unit).reshape(-1)], axis=1)
        solution, _, rank, _ = np.linalg.lstsq(design, xy.reshape(-1), rcond=None)
        if rank < 2:
            raise ValueError("cannot fit L0 and K: the tip angles must vary across samples")
        fitted_l0, fitted_k = solution
    else:
        fitted_l0 = float(length0)
        column = -(theta[:, None] * unit).reshape(-1)
        norm = column @ column
        if norm == 0:
            raise ValueError("cannot fit K: every tip angle is zero")
        fitted_k = column @ (xy - fitted_l0 * unit).reshape(-1) / norm
    lengths = fitted_l0 - fitted_k * theta
    residual = xy - lengths[:, None] * unit
    rms = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
    return float(fitted_l0), float(fitted_k), rms


def fit(tip_xy_theta, orders=range(1, 6), length0=None):
    """Identify the order n, the length law ``L = L0 - K theta`` and the sharpness from tip data.

    Interpretation of the growing-robot paper (Sec. IV-B, Fig. 3, Table I): one body (one ``L0``) is
    steered through a range of tip angles and its tip pose ``(x, y, theta)`` is recorded. The tip
    angle is taken as ground truth, so for each candidate order the model tip at the *same* angle is
    ``L(theta) * (int_0^1 cos(theta t**n) dt, int_0^1 sin(theta t**n) dt)`` with
    ``L(theta) = L0 - K theta``, which is linear in ``(L0, K)``: each order is fitted in closed
    form by linear least squares on the tip positions, and the order with the smallest RMS
    Euclidean error wins (the paper's metric, Table I). The sharpness is then per sample,
    ``c = n! theta / L(theta)**n`` (the paper's Fig. 3 (j)-(m) plots it against the angle).
    ``K`` is not constrained to be positive.

    Parameters
    ----------
    tip_xy_theta : ndarray, shape (M, 3)
        Measured tip ``(x, y, theta)`` in this module's frame (m, m, rad), M >= 2 samples
        with varying angles.
    orders : iterable of int
        Candidate orders (the paper searches 1 to 5).
    length0 : float, optional, metres
        Known straight length; when given only ``K`` is fitted.

    Returns
    -------
    ContinuousFit
    """
    data = np.asarray(tip_xy_theta, dtype=float)
    if data.ndim != 2 or data.shape[1] != 3 or data.shape[0] < 2:
        raise ValueError(f"tip_xy_theta must have shape (M, 3) with M >= 2, got {data.shape}")
    if not np.all(np.isfinite(data)):
        raise ValueError("tip_xy_theta contains non-finite values")
    xy, theta = data[:, :2], data[:, 2]
    results = {}
    for n in orders:  # a handful of candidate orders, each fitted over all samples at once
        results[_order(n)] = _fit_order(_order(n), xy, theta, length0)
    if not results:
        raise ValueError("orders is empty")
    best = min(results, key=lambda n: results[n][2])
    fitted_l0, fitted_k, rms = results[best]
    lengths = fitted_l0 - fitted_k * theta
    return ContinuousFit(
        order=best,
        length0=fitted_l0,
        K=fitted_k,
        sharpness=sharpness(best, theta, lengths),
        rms_error=rms,
        relative_error=rms / fitted_l0,
        rms_by_order={n: r[2] for n, r in results.items()},
    )
