"""Length-varying piecewise constant curvature (LVPCC): two arcs with a movable transition.

After Sorensen & Killpack, "Soft robot shape estimation: a load-agnostic geometric method"
(Sorensen & Killpack). A planar joint of undeformed centre-line length ``h`` is two tangent circular
arcs: arc 1 accumulates the angle ``alpha1`` over the arc length ``[0, Pt]`` and arc 2 the angle
``alpha2`` over ``[Pt, h]``; the tip angle (from a tip IMU) is ``alpha = alpha1 + alpha2``.
Two length sensors run at the offset ``r`` from the centre line, on the same side:

* M1 from the base over the centre-line interval ``[0, P1 h]`` (straight length ``P1 h``);
* M2 from the tip back over ``[(1 - P2) h, h]`` (straight length ``P2 h``).

They overlap when ``P1 + P2 > 1``.

Convention
----------
* Planar frame: base at the origin, ``x`` along the undeformed axis, ``y`` lateral.
* The heading ``psi(s)`` (rad) at arc length ``s`` is measured from +x toward +y; a positive
  angle bends toward +y, and the sensors lie on the +y side (at ``y = +r`` when straight), so
  both sensors shorten when the joint bends toward them by a positive angle.
* The offset curve at ``r`` of a centre-line piece whose heading changes by ``d_psi`` over the
  arc length ``ds`` has the length ``ds - r d_psi`` (exact for circular arcs, and so for the
  piecewise-circular shape).
* ``Pt`` is an arc length in metres from the base (the paper uses a fraction of ``h``).

Inverse (derived here)
----------------------
Each sensor gives the heading at its inner end: with ``s1 = P1 h`` and ``s2 = (1 - P2) h``::

    psi(s1) = (s1 - M1) / r                 psi(s2) = alpha - (P2 h - M2) / r

``psi`` is continuous and piecewise linear in ``s`` with one kink at ``Pt``, ``psi(0) = 0`` and
``psi(h) = alpha``. Let ``(s_lo, psi_lo)`` and ``(s_hi, psi_hi)`` be the two sensor ends sorted
by arc length. If ``s_lo <= Pt <= s_hi`` the first arc is the line through the origin and
``(s_lo, psi_lo)`` and the second the line through ``(s_hi, psi_hi)`` and ``(h, alpha)``::

    k1 = psi_lo / s_lo                      k2 = (alpha - psi_hi) / (h - s_hi)
    Pt = s_lo + (psi_hi - psi_lo - k2 (s_hi - s_lo)) / (k1 - k2)
    alpha1 = k1 Pt                          alpha2 = alpha - alpha1

(kept in this factored form: on random joints the paper's expanded polynomials give 50-100x
larger errors in ``alpha1``, ``alpha2``, i.e. lose about two digits). Only a
transition inside ``[s_lo, s_hi]`` (the sensors' overlap, or the gap between them when they do
not overlap) is observable. If the true transition lies outside, the exact data put the kink at
the nearer end of that interval: the estimate is clipped there and flagged ``BOUNDARY`` (the
shape is then still the best two-arc shape the data allow). When ``k1 == k2`` the joint is one
arc (straight included) and ``Pt`` is undetermined: this is flagged ``SINGULAR`` and the
single-arc fallback (``FALLBACK``) is returned. (With ``P1 + P2 = 1`` the observable interval
is a single point and every regular sample is ``BOUNDARY``.)

Notes on the source
-------------------
The paper's printed eqs (1)-(3) are exact for this geometry only if its ``P2`` is read as M2's
attachment point measured from the base (M2's straight length ``(1 - P2) h``), which contradicts
its sentence that M2 equals ``P2 h`` undeformed; this module follows the sentence (``P2`` is
M2's straight-length fraction). The paper's ``Pt`` is a fraction of ``h``; here it is in metres.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from softlab.models.cc import _cos_sin, _sinc

__all__ = [
    "SINGULAR",
    "BOUNDARY",
    "FALLBACK",
    "INVALID",
    "LVPCCEstimate",
    "sensor_lengths",
    "estimate",
    "paper_equations",
    "heading",
    "backbone",
]

#: Flag bit: the two curvatures are equal within ``singular_tol`` (one arc, straight included);
#: the transition is unobservable.
SINGULAR = 1
#: Flag bit: the transition estimate was at or beyond an end of the observable interval
#: ``[min(s1, s2), max(s1, s2)]`` (the overlap) and was clipped to it.
BOUNDARY = 2
#: Flag bit: single-arc values were returned (``alpha1 = alpha * Pt / h``); set for every
#: ``SINGULAR`` sample.
FALLBACK = 4
#: Flag bit: a measurement was not finite; that sample's outputs are NaN.
INVALID = 8

# Points per work block of backbone (samples x markers), sized to stay in cache.
_BLOCK_POINTS = 1 << 15


class LVPCCEstimate(NamedTuple):
    """Result of :func:`estimate`; every field has the broadcast sample shape ``(...)``.

    Attributes
    ----------
    Pt : ndarray, metres
        Transition point, arc length from the base.
    alpha1 : ndarray, rad
        Angle accumulated by arc 1 over ``[0, Pt]``.
    alpha2 : ndarray, rad
        Angle accumulated by arc 2 over ``[Pt, h]``.
    flags : ndarray of int64
        Bitmask of ``SINGULAR``, ``BOUNDARY``, ``FALLBACK`` and ``INVALID``; 0 for a regular
        two-arc solution inside the observable interval.
    """

    Pt: np.ndarray
    alpha1: np.ndarray
    alpha2: np.ndarray
    flags: np.ndarray


def _check_fractions(P1, P2):
    P1 = np.asarray(P1, dtype=float)
    P2 = np.asarray(P2, dtype=float)
    if np.any(~((P1 > 0) & (P1 < 1))) or np.any(~((P2 > 0) & (P2 < 1))):
        raise ValueError(
            f"sensor fractions P1 and P2 must lie in (0, 1), got P1={P1.tolist()}, P2={P2.tolist()}"
        )
    return P1, P2


def heading(Pt, alpha1, alpha2, h, s):
    """Heading of the two-arc centre line at arc length ``s``.

    Parameters
    ----------
    Pt : ndarray, shape (...), metres
        Transition point (arc length from the base), in [0, h].
    alpha1, alpha2 : ndarray, shape (...), rad
        Angles of arc 1 (over ``[0, Pt]``) and arc 2 (over ``[Pt, h]``).
    h : float or ndarray, shape (...), metres
        Centre-line length of the joint.
    s : ndarray, broadcastable with the above, metres
        Arc lengths in [0, h].

    Returns
    -------
    ndarray, broadcast shape, rad
        ``psi(s)``, from +x toward +y.
    """
    Pt, alpha1, alpha2, h, s = np.broadcast_arrays(
        *(np.asarray(a, dtype=float) for a in (Pt, alpha1, alpha2, h, s))
    )
    # Fraction of each arc lying in [0, s], with no division by a zero arc length.
    part1 = np.ones_like(s)
    np.divide(s, Pt, out=part1, where=s < Pt)
    part2 = np.zeros_like(s)
    np.divide(s - Pt, h - Pt, out=part2, where=s > Pt)
    return alpha1 * part1 + alpha2 * part2


def sensor_lengths(Pt, alpha1, alpha2, h, r, P1, P2):
    """Forward model: sensor lengths and tip angle of a two-arc joint.

    Parameters
    ----------
    Pt : ndarray, shape (...), metres
        Transition point (arc length from the base), in [0, h].
    alpha1, alpha2 : ndarray, shape (...), rad
        Angles of arc 1 (over ``[0, Pt]``) and arc 2 (over ``[Pt, h]``); positive bends toward
        the sensors (+y).
    h : float, metres
        Centre-line length of the joint.
    r : float, metres
        Offset of the sensed surface from the centre line (sensors' side is +y).
    P1, P2 : float
        Straight-length fractions of M1 (from the base) and M2 (from the tip), in (0, 1).

    Returns
    -------
    M1, M2 : ndarray, shape (...), metres
        Sensor lengths; ``P1 h`` and ``P2 h`` when straight.
    alpha : ndarray, shape (...), rad
        Tip angle ``alpha1 + alpha2``.
    """
    P1, P2 = _check_fractions(P1, P2)
    h = np.asarray(h, dtype=float)
    s1 = P1 * h
    s2 = (1.0 - P2) * h
    alpha = np.asarray(alpha1, dtype=float) + np.asarray(alpha2, dtype=float)
    psi1 = heading(Pt, alpha1, alpha2, h, s1)
    psi2 = heading(Pt, alpha1, alpha2, h, s2)
    M1 = s1 - r * psi1
    M2 = P2 * h - r * (alpha - psi2)
    return np.broadcast_arrays(M1, M2, alpha + 0.0 * M1)


def estimate(M1, M2, alpha, h, r, P1, P2, singular_tol=1e-9, boundary_tol=1e-9):
    """Inverse model: transition point and arc angles from two sensor lengths and a tip angle.

    See the module docstring for the derivation and the meaning of the flags.

    Parameters
    ----------
    M1, M2 : ndarray, shape (...), metres
        Sensor lengths (M1 from the base, M2 from the tip).
    alpha : ndarray, shape (...), rad
        Tip angle relative to the base (tip IMU), positive toward the sensors.
    h : float, metres
        Centre-line length of the joint.
    r : float, metres
        Offset of the sensed surface from the centre line, > 0.
    P1, P2 : float
        Straight-length fractions of M1 (from the base) and M2 (from the tip), in (0, 1).
    singular_tol : float, rad
        The sample is ``SINGULAR`` when the kink ``|k1 - k2| h`` between the two fitted
        curvatures is at most this. The default sits well above rounding; raise it to the
        sensors' noise level (about ``noise / r``) for measured data.
    boundary_tol : float, fraction of ``h``
        The sample is ``BOUNDARY`` when the two-arc transition lies within
        ``boundary_tol * h`` of an end of the observable interval, or beyond it (exact data
        from a transition outside the interval land on its end up to rounding).

    Returns
    -------
    LVPCCEstimate
        ``(Pt, alpha1, alpha2, flags)``, each of shape ``(...)``. Finite for every finite
        input; ``alpha1 + alpha2 == alpha`` up to rounding, always. For a ``SINGULAR`` sample
        ``Pt`` is the middle of the observable interval and ``alpha1 = alpha * Pt / h`` (any
        ``Pt`` describes the same single arc).
    """
    P1, P2 = _check_fractions(P1, P2)
    h = np.asarray(h, dtype=float)
    r = np.asarray(r, dtype=float)
    if np.any(~(h > 0)) or np.any(~(r > 0)):
        raise ValueError(f"h and r must be positive, got h={h.tolist()}, r={r.tolist()}")
    M1, M2, alpha = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (M1, M2, alpha)))
    # Heading at the inner end of each sensor.
    s1 = P1 * h
    s2 = (1.0 - P2) * h
    psi1 = (s1 - M1) / r
    psi2 = alpha - (P2 * h - M2) / r
    m1_first = s1 <= s2
    s_lo = np.where(m1_first, s1, s2)
    s_hi = np.where(m1_first, s2, s1)
    psi_lo = np.where(m1_first, psi1, psi2)
    psi_hi = np.where(m1_first, psi2, psi1)

    k1 = psi_lo / s_lo
    k2 = (alpha - psi_hi) / (h - s_hi)
    kink = k1 - k2
    finite = np.isfinite(kink) & np.isfinite(alpha)
    singular = finite & (np.abs(kink) * h <= singular_tol)
    regular = finite & ~singular

    offset = np.zeros_like(kink)
    np.divide(psi_hi - psi_lo - k2 * (s_hi - s_lo), kink, out=offset, where=regular)
    pt_two_arc = s_lo + offset
    pt_clipped = np.clip(pt_two_arc, s_lo, s_hi)
    margin = boundary_tol * h
    boundary = regular & ((pt_two_arc <= s_lo + margin) | (pt_two_arc >= s_hi - margin))

    pt_single = 0.5 * (s_lo + s_hi) + np.zeros_like(kink)
    Pt = np.where(regular, pt_clipped, pt_single)
    alpha1 = np.where(regular, k1 * Pt, alpha * (Pt / h))
    alpha2 = alpha - alpha1

    flags = np.zeros(kink.shape, dtype=np.int64)
    flags |= np.where(singular, SINGULAR | FALLBACK, 0)
    flags |= np.where(boundary, BOUNDARY, 0)
    flags |= np.where(finite, 0, INVALID)
    nan = np.where(finite, 0.0, np.nan)
    return LVPCCEstimate(Pt + nan, alpha1 + nan, alpha2 + nan, flags)


def paper_equations(M1, M2, alpha, h, r, P1, P2):
    """``(Pt / h, alpha1, alpha2)`` by Sorensen & Killpack's eqs (1)-(3) as printed, unclipped,
    with no single-arc fallback: the reference :func:`estimate`'s factored form is checked
    against (``tests/models/test_lvpcc.py``) and the base-error study's "the paper's equations"
    rows (``benchmarks/papers/sensitivity_seed000.py``).

    ``P2`` is the equations' symbol: they are exact with it read as M2's attachment point from
    the base (``1 - P2`` of this module), wrong read as M2's length fraction (the sentence's).
    """
    a = alpha
    A1 = P2 * (M1 - P1 * h + P1 * a * r)
    B1 = (h - M2 - P1 * h - P2 * h - a * r + M1 * P2 + M2 * P1 + P1 * a * r + P2 * a * r)
    A2 = (P1 * h**2 - M1 * h + M1 * M2 + P1 * a**2 * r**2 + M1 * P2 * h - M2 * P1 * h
          + M1 * a * r - P1 * P2 * h**2 + M2 * P1 * a * r - 2 * P1 * a * h * r
          + P1 * P2 * a * h * r)
    B2 = (h * r - M2 * r - a * r**2 + M1 * P2 * r + M2 * P1 * r - P1 * h * r - P2 * h * r
          + P1 * a * r**2 + P2 * a * r**2)
    A3 = -(P1 * h**2 - M1 * h + a**2 * r**2 + M1 * M2 - P2 * a**2 * r**2 + M1 * P2 * h
           - M2 * P1 * h + M1 * a * r + M2 * a * r - a * h * r - P1 * P2 * h**2
           - M1 * P2 * r * a - P1 * a * h * r + P2 * a * h * r + P1 * P2 * a * h * r)
    with np.errstate(divide="ignore", invalid="ignore"):
        return A1 / B1, A2 / B2, A3 / B2


def backbone(Pt, alpha1, alpha2, h, fractions):
    """Planar points along the two-arc centre line.

    Each point is the chord of the arc piece that contains it, added to the end of arc 1 when
    it lies on arc 2. A piece of length ``L`` turning by ``2 b`` from the heading ``psi0`` has
    the chord ``L sinc(b) (cos(psi0 + b), sin(psi0 + b))``: exact for any angle and free of any
    division by the curvature (``b = 0`` gives the straight piece).

    Parameters
    ----------
    Pt : ndarray, shape (...), metres
        Transition point (arc length from the base), in [0, h].
    alpha1, alpha2 : ndarray, shape (...), rad
        Angles of arc 1 and arc 2; positive bends toward +y.
    h : float or ndarray, shape (...), metres
        Centre-line length of the joint.
    fractions : ndarray, shape (F,), 1
        Arc-length fractions ``s / h`` of the wanted points, in [0, 1].

    Returns
    -------
    ndarray, shape (..., F, 2), metres
        ``(x, y)``: ``x`` along the undeformed axis, ``y`` toward the sensors' side.
    """
    fractions = np.asarray(fractions, dtype=float)
    if fractions.ndim != 1:
        raise ValueError(f"fractions must have shape (F,), got shape {fractions.shape}")
    Pt, alpha1, alpha2, h = np.broadcast_arrays(
        *(np.asarray(a, dtype=float) for a in (Pt, alpha1, alpha2, h))
    )
    shape = Pt.shape
    # Per-sample rows (1, S); markers run down axis 0, so the inner loops are contiguous.
    Pt, alpha1, alpha2, h = (a.reshape(1, -1) for a in (Pt, alpha1, alpha2, h))
    length2 = h - Pt
    # A quarter of the turn per metre of each arc (0 for an arc of zero length).
    rate1 = np.zeros_like(Pt)
    np.divide(0.25 * alpha1, Pt, out=rate1, where=Pt > 0)
    rate2 = np.zeros_like(Pt)
    np.divide(0.25 * alpha2, length2, out=rate2, where=length2 > 0)
    rate_step = rate2 - rate1
    # End of arc 1 and the heading there.
    cos_half1, sin_half1 = _cos_sin(0.5 * alpha1)
    chord1 = Pt * _sinc(0.5 * alpha1, sin_half1)
    end1_x = chord1 * cos_half1
    end1_y = chord1 * sin_half1
    cos_a1, sin_a1 = _cos_sin(alpha1)
    cos_a1_minus_1 = cos_a1 - 1.0

    column = fractions[:, None]
    count = Pt.shape[1]
    out = np.empty((count, fractions.size, 2))
    # Blocks of samples (not a per-sample loop) keep the temporaries in cache.
    block = max(1, _BLOCK_POINTS // max(fractions.size, 1))
    for lo in range(0, count, block):
        sl = (slice(None), slice(lo, lo + block))
        s = column * h[sl]
        on_arc2 = (s > Pt[sl]).astype(float)
        piece = s - on_arc2 * Pt[sl]
        # quarter = piece * rate is a quarter of the piece's turn; t = tan(quarter) gives
        # cos, sin of the half turn (1 - t^2, 2 t) / (1 + t^2) and its sinc tan(quarter) /
        # quarter / (1 + t^2), guarded at quarter == 0 without a masked divide.
        quarter = piece * (rate1[sl] + on_arc2 * rate_step[sl])
        t = np.tan(quarter)
        t2 = t * t
        inv = 1.0 / (1.0 + t2)
        zero = quarter == 0
        scale = piece * ((t + zero) / (quarter + zero)) * inv * inv
        local_x = scale * (1.0 - t2)
        local_y = scale * (2.0 * t)
        # Rotate by the heading at the start of the piece: 0 on arc 1, alpha1 on arc 2.
        cos_start = 1.0 + on_arc2 * cos_a1_minus_1[sl]
        sin_start = on_arc2 * sin_a1[sl]
        out[lo : lo + block, :, 0] = (
            cos_start * local_x - sin_start * local_y + on_arc2 * end1_x[sl]
        ).T
        out[lo : lo + block, :, 1] = (
            sin_start * local_x + cos_start * local_y + on_arc2 * end1_y[sl]
        ).T
    return out.reshape(shape + (fractions.size, 2))
