"""The ``poly`` estimator: quadratic curvature through the same three measurements as LVPCC.

Not in the papers. Sorensen & Killpack's two length sensors and tip IMU measure the centre line's
heading at three arc lengths, exactly, whatever the shape (an offset curve at ``r`` has the length
``ds - r dpsi``)::

    psi(s1) = (P1 h - M1) / r                    at s1 = P1 h
    psi(s2) = alpha - (P2 h - M2) / r            at s2 = (1 - P2) h
    psi(h) = alpha,  psi(0) = 0 (clamped base)

LVPCC puts a piecewise-linear heading (two arcs) through these four points. This estimator puts
the cubic ``psi(s) = k0 s + k1 s^2 / 2 + k2 s^3 / 3`` through them instead, i.e. the curvature
``kappa(s) = k0 + k1 s + k2 s^2`` (one 3 x 3 solve, the same matrix for every sample). A rod
loaded at its tip by a force and a moment has a curvature that varies smoothly and, for small
deflections, linearly along it (the bending moment ``M + F (h - s)``), so the quadratic holds it
almost exactly where two arcs cannot; the centre line follows by Gauss-Legendre quadrature of
``(cos psi, sin psi)`` at the markers' arc positions.

Where it loses: the solve's conditioning depends on the sensor ends. With ``P1 + P2`` close to 1
the two ends coincide and the cubic is undetermined (refused at ``|s1 - s2| < 0.02 h``); with the
ends bunched at one end of the joint it extrapolates; both amplify sensor noise, where LVPCC's
clipped transition stays bounded. A shape with a real kink in curvature (two stiffness zones, a
contact) suits two arcs better. ``benchmarks/bench_estimate.py`` measures both.

Flags: ``invalid`` (a measurement was not finite: NaN outputs), ``fold`` (the estimated
curvature toward the sensors reaches ``1 / r`` somewhere: the length model no longer holds).
"""

from __future__ import annotations

import numpy as np
from numpy.polynomial.legendre import leggauss

from softlab.errors import BadInput
from softlab.estimators import Estimate
from softlab.estimators._rig import planar_points, planar_sensors, planar_to_points
from softlab.estimators.lvpcc import headings
from softlab.models.cc import _cos_sin

MODEL = "poly"
INVALID = 8
FOLD = 16
FLAG_NAMES = {INVALID: "invalid", FOLD: "fold"}
NODES_PER_INTERVAL = 6        # Gauss-Legendre nodes between consecutive output points
MIN_END_SEPARATION = 0.02     # |s1 - s2| / h below which the cubic is refused
_BLOCK_ELEMENTS = 1 << 16     # samples x nodes per work block (temporaries of 512 kB stay in cache)


def heading_matrix(s1, s2, h):
    """Maps the measured headings (psi(s1), psi(s2), alpha) to (k0, k1, k2); shape (3, 3)."""
    ends = np.array([s1, s2, h], dtype=float)
    design = np.column_stack([ends, ends**2 / 2.0, ends**3 / 3.0])
    return np.linalg.inv(design)


def curvature_coefficients(psi1, psi2, alpha, s1, s2, h):
    """(k0 (1/m), k1 (1/m^2), k2 (1/m^3)), each shape (n,), of the quadratic curvature."""
    inverse = heading_matrix(s1, s2, h)
    return inverse @ np.stack([psi1, psi2, alpha])


def centre_line(coefficients, arc_lengths, nodes=NODES_PER_INTERVAL):
    """Planar centre-line points of ``psi(s) = k0 s + k1 s^2/2 + k2 s^3/3``.

    Parameters
    ----------
    coefficients : ndarray, shape (3, n)
        (k0, k1, k2) of each sample.
    arc_lengths : ndarray (P,), metres, in [0, h]
        Wanted arc positions.

    Returns
    -------
    ndarray, shape (n, P, 2), metres
    """
    arc_lengths = np.asarray(arc_lengths, dtype=float)
    stops = np.unique(arc_lengths[arc_lengths > 0])
    starts = np.concatenate([[0.0], stops[:-1]])
    t, w = leggauss(nodes)
    half = 0.5 * (stops - starts)
    u = (0.5 * (stops + starts))[:, None] + half[:, None] * t          # (I, G) nodes
    weights = (half[:, None] * w).reshape(-1)                            # (I*G,)
    u = u.reshape(-1)
    basis = np.stack([u, u**2 / 2.0, u**3 / 3.0])                        # (3, Q)
    count = coefficients.shape[1]
    intervals = len(stops)
    # Per-interval quadrature as one matrix: (Q, I), each column the weights of one interval.
    assign = np.zeros((u.size, intervals))
    assign[np.arange(u.size), np.repeat(np.arange(intervals), nodes)] = weights
    out_x = np.empty((count, intervals))
    out_y = np.empty((count, intervals))
    block = max(1, _BLOCK_ELEMENTS // max(u.size, 1))
    for lo in range(0, count, block):  # blocks of samples, not samples
        psi = coefficients[:, lo:lo + block].T @ basis                   # (b, Q)
        cos, sin = _cos_sin(psi)
        out_x[lo:lo + block] = cos @ assign
        out_y[lo:lo + block] = sin @ assign
    np.cumsum(out_x, axis=1, out=out_x)
    np.cumsum(out_y, axis=1, out=out_y)
    index = np.searchsorted(stops, arc_lengths)
    result = np.zeros((count, arc_lengths.size, 2))
    positive = arc_lengths > 0
    result[:, positive, 0] = out_x[:, index[positive]]
    result[:, positive, 1] = out_y[:, index[positive]]
    return result


def max_curvature(coefficients, h):
    """Largest curvature over [0, h] of each sample's quadratic, shape (n,)."""
    k0, k1, k2 = coefficients
    candidates = [k0, k0 + k1 * h + k2 * h * h]
    with np.errstate(divide="ignore", invalid="ignore"):
        vertex = np.where(k2 != 0, -k1 / (2.0 * k2), 0.0)
    inside = (vertex > 0) & (vertex < h)
    candidates.append(np.where(inside, k0 + k1 * vertex + k2 * vertex * vertex, -np.inf))
    return np.max(np.stack(candidates), axis=0)


def estimate(rig, samples, calibration=None) -> Estimate:
    """Quadratic-curvature estimates of every sample of a planar two-sensor rig."""
    sensors = planar_sensors(rig, MODEL)
    names, fractions = planar_points(rig, MODEL, sensors.length)
    h, r = sensors.length, sensors.offset
    s1 = sensors.fraction1 * h
    s2 = (1.0 - sensors.fraction2) * h
    if abs(s1 - s2) < MIN_END_SEPARATION * h:
        raise BadInput(f"model '{MODEL}' does not apply to rig '{rig.name}': its sensors end "
                       f"at nearly the same point (P1 + P2 = "
                       f"{sensors.fraction1 + sensors.fraction2:g}), so the cubic heading is "
                       "undetermined; use --model lvpcc")
    _, _, alpha, psi1, psi2 = headings(sensors, samples, MODEL)
    finite = np.isfinite(psi1) & np.isfinite(psi2) & np.isfinite(alpha)
    coefficients = curvature_coefficients(np.where(finite, psi1, 0.0),
                                          np.where(finite, psi2, 0.0),
                                          np.where(finite, alpha, 0.0), s1, s2, h)
    xy = centre_line(coefficients, np.append(fractions, 1.0) * h)
    nan = np.where(finite, 0.0, np.nan)
    points = planar_to_points(xy[:, :-1]) + nan[:, None, None]
    tip = planar_to_points(xy[:, -1]) + nan[:, None]
    flags = np.where(finite, 0, INVALID).astype(np.int64)
    flags |= np.where(finite & (max_curvature(coefficients, h) * r >= 1.0), FOLD, 0)
    k0, k1, k2 = (c + nan for c in coefficients)
    params = {"curvature0": k0, "curvature1": k1, "curvature2": k2, "alpha": alpha}
    out = Estimate(MODEL, params, tip, points, names, flags, dict(FLAG_NAMES))
    out.source = (f"string pots {sensors.base_length.name}, {sensors.tip_length.name} and tip "
                  f"angle {sensors.tip_angle.name}")
    return out
