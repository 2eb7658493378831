"""Squishy's photocell PCC model (Squishy, eqs 1-11): light -> bending radius, turning, discs.

The robot ("Squishy") is a fabric-reinforced chamber bent into a quadrant; inflating it changes
its curve radius ``R`` and turns its plane about the vertical ``z`` by ``alpha``. For pose and
contact work the body is ``n`` equally spaced discs (4 in the paper) whose centres lie on one
circular arc of the fabric's length ``L``.

Chain (every function broadcasts over leading sample axes ``...``; SI units: m, rad, Pa, V):

1. **Signals, eqs 5-6.** ``V_b = exp(V3 + V4)`` (bending), ``V_t = exp(V3 + V4**1.4)`` (turning),
   from the voltages of photocells 3 and 4. :func:`photocells_from_signals` inverts the pair.
2. **Radius, eqs 7-8.** ``(V_b / V_b0)**beta_b = ln(R / R0) + 1``, so
   ``R = R0 exp((V_b / V_b0)**beta_b - 1)``.
3. **Turning, eqs 9-10.** ``(V_t / V_t0)**beta_t = ln(alpha / alpha0) + 1``, so
   ``alpha = alpha0 exp((V_t / V_t0)**beta_t - 1)``.
4. **Discs, eqs 1-4.** Disc ``i + 1`` (``i = 0 .. n-1``, disc 1 the base) sits at the bending
   angle ``phi_i = i L / ((n - 1) R)`` with the frame ``T = [Rz(alpha) Ry(phi_i), Rz(alpha) p]``,
   ``p = (R (1 - cos phi_i), 0, R sin phi_i)``.
5. **Disc diameters, eq 11.** ``D = D0 + c1 P + c2 P**2`` (the paper: ``D[cm] = 5 + 0.003 P +
   0.001 P**2`` with ``P`` in kPa, i.e. ``D0 = 0.05 m``, ``c1 = 3e-8 m/Pa``,
   ``c2 = 1e-11 m/Pa**2``).

Frame (the rig file's, paper sec. III.A): disc 1 at the origin, ``z`` up along the body's
tangent at the base; the body lies in the xz plane at ``alpha = 0`` and curves toward ``+x``.

Notes on the source (checked here rather than copied)
-----------------------------------------------------
* Eqs 1-4 are consistent: multiplying out ``Rz(alpha) Ry(phi)`` gives exactly the printed
  entries (eq 2 has an unbalanced parenthesis; "R_u" below eq 1 is ``R_y``). :func:`disc_frames`
  builds the product and the tests compare it with eq 4 entry by entry.
* ``phi_3 = L / R`` makes ``L`` the arc length of the disc-centre line (the fabric's, which
  does not stretch), so bending changes with ``R`` while the length stays fixed.
* Eqs 8 and 10 are the exact inverses of eqs 7 and 9. They need ``alpha0 != 0``: with
  ``alpha0 = 0`` (the undeformed robot's plane) eq 10 would give ``alpha = 0`` whatever the
  light, so ``alpha0`` is the turning at the initial state (6.89 kPa), not of the unpressurised
  robot, and ``alpha`` keeps its sign. Eq 7 needs ``R > R0 / e``, eq 9 ``alpha > alpha0 / e``.
* Eqs 5-6 are invertible only on the branch ``V4 >= (1/1.4)**2.5 ~ 0.431 V`` (where
  ``V4**1.4 - V4`` increases) and only when ``ln V_t - ln V_b >= -0.123``; elsewhere
  :func:`photocells_from_signals` returns NaN.
* The paper calls ``V_b`` and ``V_t`` "voltages"; they are exponentials of volts, used only
  through the ratios ``V_b / V_b0`` and ``V_t / V_t0``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = [
    "PhotocellLaw",
    "bending_signal",
    "turning_signal",
    "photocells_from_signals",
    "radius_from_signal",
    "signal_from_radius",
    "turning_from_signal",
    "signal_from_turning",
    "fit_signal_law",
    "disc_bending_angles",
    "disc_frames",
    "disc_centres",
    "disc_diameter",
]

#: The exponent of V4 in the turning signal, eq 6.
TURNING_EXPONENT = 1.4
#: Below this V4, ``V4**1.4 - V4`` decreases: eqs 5-6 are inverted on V4 >= this (V).
V4_BRANCH = (1.0 / TURNING_EXPONENT) ** (1.0 / (TURNING_EXPONENT - 1.0))
_G_MIN = V4_BRANCH**TURNING_EXPONENT - V4_BRANCH


# --- eqs 5-6: photocell voltages <-> bending and turning signals ---------------------------
def bending_signal(v3, v4):
    """Bending signal ``V_b = exp(V3 + V4)`` (eq 5).

    v3, v4  : ndarray, shape (...), V   photocell 3 and 4 divider voltages
    returns : ndarray, shape (...)      V_b ("V" in the paper; only ratios to V_b0 matter)
    """
    return np.exp(np.asarray(v3, dtype=float) + np.asarray(v4, dtype=float))


def turning_signal(v3, v4):
    """Turning signal ``V_t = exp(V3 + V4**1.4)`` (eq 6); NaN where ``V4 < 0``.

    v3, v4  : ndarray, shape (...), V
    returns : ndarray, shape (...)
    """
    v4 = np.asarray(v4, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.exp(np.asarray(v3, dtype=float) + np.power(v4, TURNING_EXPONENT))


def photocells_from_signals(vb, vt):
    """Photocell voltages (V3, V4) that give the signals ``V_b``, ``V_t`` (eqs 5-6 inverted).

    ``V3 + V4 = ln V_b`` and ``V3 + V4**1.4 = ln V_t`` leave ``g(V4) = V4**1.4 - V4 = ln V_t -
    ln V_b``; ``g`` is convex and increasing on ``V4 >= 0.431 V``, where Newton's method from
    the right converges monotonically (to machine precision in < 10 steps here).

    vb, vt  : ndarray, shape (...)      signals, > 0
    returns : v3, v4 : ndarray, shape (...), V; NaN where no V4 >= 0.431 V solves it
    """
    vb, vt = np.broadcast_arrays(np.asarray(vb, dtype=float), np.asarray(vt, dtype=float))
    with np.errstate(divide="ignore", invalid="ignore"):
        log_b, log_t = np.log(vb), np.log(vt)
    d = log_t - log_b
    ok = np.isfinite(d) & (d >= _G_MIN)
    d = np.where(ok, d, 0.0)
    x = 2.0 + 2.0 * np.abs(d)  # g(x) >= d here: Newton descends monotonically onto the root
    for _ in range(60):
        g = x**TURNING_EXPONENT - x - d
        step = g / (TURNING_EXPONENT * x ** (TURNING_EXPONENT - 1.0) - 1.0)
        x = np.maximum(x - step, V4_BRANCH)
        if np.all(np.abs(step) <= 1e-15 * np.maximum(1.0, x)):
            break
    v4 = np.where(ok, x, np.nan)
    return log_b - v4, v4


# --- eqs 7-10: signals <-> bending radius and turning angle --------------------------------
def radius_from_signal(vb, vb0, beta_b, r0):
    """Curve radius from the bending signal, eq 8: ``R = R0 exp((V_b/V_b0)**beta_b - 1)``.

    vb      : ndarray, shape (...)   bending signal (eq 5)
    vb0     : float                  its value at the initial state (6.89 kPa, free space)
    beta_b  : float                  the tuning exponent
    r0      : float, m               the curve radius at the initial state
    returns : ndarray, shape (...), m
    """
    with np.errstate(invalid="ignore", over="ignore"):  # a wild signal: inf, not a warning
        return r0 * np.exp(np.power(np.asarray(vb, dtype=float) / vb0, beta_b) - 1.0)


def signal_from_radius(radius, vb0, beta_b, r0):
    """Bending signal of a curve radius, eq 7: ``V_b = V_b0 (ln(R/R0) + 1)**(1/beta_b)``.

    radius  : ndarray, shape (...), m   must exceed R0 / e (NaN otherwise)
    returns : ndarray, shape (...)
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        base = np.log(np.asarray(radius, dtype=float) / r0) + 1.0
        return vb0 * np.where(base > 0, np.power(np.where(base > 0, base, 1.0), 1.0 / beta_b),
                              np.nan)


def turning_from_signal(vt, vt0, beta_t, alpha0):
    """Turning angle from the turning signal, eq 10: ``alpha = alpha0 exp((V_t/V_t0)**beta_t - 1)``.

    vt      : ndarray, shape (...)   turning signal (eq 6)
    vt0     : float                  its value at the initial state
    beta_t  : float                  the tuning exponent
    alpha0  : float, rad             the turning angle at the initial state (not 0, see notes)
    returns : ndarray, shape (...), rad
    """
    with np.errstate(invalid="ignore", over="ignore"):  # a wild signal: inf, not a warning
        return alpha0 * np.exp(np.power(np.asarray(vt, dtype=float) / vt0, beta_t) - 1.0)


def signal_from_turning(turning, vt0, beta_t, alpha0):
    """Turning signal of a turning angle, eq 9: ``V_t = V_t0 (ln(alpha/alpha0) + 1)**(1/beta_t)``.

    turning : ndarray, shape (...), rad   same sign as alpha0 and beyond alpha0 / e (else NaN)
    returns : ndarray, shape (...)
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        base = np.log(np.asarray(turning, dtype=float) / alpha0) + 1.0
        return vt0 * np.where(base > 0, np.power(np.where(base > 0, base, 1.0), 1.0 / beta_t),
                              np.nan)


def fit_signal_law(signal, value, value0):
    """Fit ``V0`` and ``beta`` of eq 7 (or eq 9) to signals and their ground-truth values.

    Eq 7 in logarithms is linear: ``ln(ln(x / x0) + 1) = beta ln V - beta ln V0``, so a
    straight-line least-squares fit of ``y = ln(ln(x/x0) + 1)`` on ``ln V`` gives ``beta`` (the
    slope) and ``V0 = exp(-intercept / beta)``. Samples where ``ln(x/x0) + 1 <= 0`` or the signal
    is not positive are ignored.

    signal  : ndarray, shape (n,)     V_b (or V_t) of each sample
    value   : ndarray, shape (n,)     R, m (or alpha, rad) from the tracker
    value0  : float                   R0 (or alpha0) of the initial state
    returns : (v0, beta) floats
    """
    signal = np.asarray(signal, dtype=float).ravel()
    value = np.asarray(value, dtype=float).ravel()
    with np.errstate(invalid="ignore", divide="ignore"):
        y = np.log(np.log(value / value0) + 1.0)
        x = np.log(signal)
    keep = np.isfinite(x) & np.isfinite(y)
    if keep.sum() < 2 or np.ptp(x[keep]) == 0:
        raise ValueError("fit_signal_law needs at least two samples with distinct signals")
    slope, intercept = np.polyfit(x[keep], y[keep], 1)
    return float(np.exp(-intercept / slope)), float(slope)


@dataclass(frozen=True)
class PhotocellLaw:
    """The constants of eqs 7-10 for one robot.

    r0 (m) and alpha0 (rad): curve radius and turning at the initial state; vb0, vt0: the
    signals there; beta_b, beta_t: the exponents.
    """

    r0: float
    alpha0: float
    vb0: float
    beta_b: float
    vt0: float
    beta_t: float

    #: geometry key of a rig file for each field
    KEYS = {
        "r0": "initial_radius_m",
        "alpha0": "initial_turning_angle_rad",
        "vb0": "bending_signal_initial_v",
        "beta_b": "bending_exponent_ratio",
        "vt0": "turning_signal_initial_v",
        "beta_t": "turning_exponent_ratio",
    }

    @classmethod
    def from_geometry(cls, geometry: Mapping[str, float],
                      overrides: Mapping[str, float] | None = None) -> PhotocellLaw:
        """From a rig's ``[geometry]`` table; ``overrides`` (same keys) win. KeyError names a
        missing key."""
        values = {}
        for field_name, key in cls.KEYS.items():
            if overrides and key in overrides:
                values[field_name] = float(overrides[key])
            elif key in geometry:
                values[field_name] = float(geometry[key])
            else:
                raise KeyError(key)
        return cls(**values)

    def pcc_from_voltages(self, v3, v4):
        """(R m, alpha rad), each shape (...), from photocell 3 and 4 voltages (eqs 5-6, 8, 10)."""
        radius = radius_from_signal(bending_signal(v3, v4), self.vb0, self.beta_b, self.r0)
        turning = turning_from_signal(turning_signal(v3, v4), self.vt0, self.beta_t,
                                      self.alpha0)
        return radius, turning

    def voltages_from_pcc(self, radius, turning):
        """(V3, V4) in V, each shape (...), that eqs 5-10 map to (R, alpha): the forward model."""
        vb = signal_from_radius(radius, self.vb0, self.beta_b, self.r0)
        vt = signal_from_turning(turning, self.vt0, self.beta_t, self.alpha0)
        return photocells_from_signals(vb, vt)


# --- eqs 1-4: discs ------------------------------------------------------------------------
def disc_bending_angles(radius, length, n_discs: int = 4):
    """Bending angle of each disc from disc 1: ``phi_i = i L / ((n - 1) R)``, ``i = 0 .. n-1``.

    radius  : ndarray, shape (...), m   curve radius R
    length  : float, m                  arc length L of the disc-centre line (the fabric)
    returns : ndarray, shape (..., n), rad
    """
    radius = np.asarray(radius, dtype=float)
    steps = np.arange(n_discs) / (n_discs - 1)
    return (length / radius)[..., None] * steps


def disc_frames(radius, turning, length, n_discs: int = 4):
    """Homogeneous transform of each disc in the base frame (eqs 1-4).

    ``T_i = [[Rz(alpha) Ry(phi_i), Rz(alpha) (R (1 - cos phi_i), 0, R sin phi_i)], [0, 1]]``:
    column 2 of the rotation is the body's tangent at the disc, column 0 the disc's "South"
    direction (toward the arc's centre), column 1 its "West" (the fabric's side).

    radius  : ndarray, shape (...), m
    turning : ndarray, shape (...), rad
    length  : float, m
    returns : ndarray, shape (..., n, 4, 4)
    """
    radius, turning = np.broadcast_arrays(np.asarray(radius, dtype=float),
                                          np.asarray(turning, dtype=float))
    phi = disc_bending_angles(radius, length, n_discs)
    ca, sa = np.cos(turning)[..., None], np.sin(turning)[..., None]
    cp, sp = np.cos(phi), np.sin(phi)
    # 1 - cos(phi) = 2 sin^2(phi / 2): no cancellation at small angles
    versine = 2.0 * np.sin(0.5 * phi) ** 2
    r = radius[..., None]
    out = np.zeros(phi.shape + (4, 4))
    out[..., 0, 0] = ca * cp
    out[..., 0, 1] = -sa
    out[..., 0, 2] = ca * sp
    out[..., 0, 3] = r * ca * versine
    out[..., 1, 0] = sa * cp
    out[..., 1, 1] = ca
    out[..., 1, 2] = sa * sp
    out[..., 1, 3] = r * sa * versine
    out[..., 2, 0] = -sp
    out[..., 2, 2] = cp
    out[..., 2, 3] = r * sp
    out[..., 3, 3] = 1.0
    return out


def disc_centres(radius, turning, length, n_discs: int = 4):
    """Disc centres ``O_1 .. O_n`` in the base frame (eqs 1-2).

    radius  : ndarray, shape (...), m
    turning : ndarray, shape (...), rad
    length  : float, m
    returns : ndarray, shape (..., n, 3), m (``O_1`` is the origin)
    """
    radius, turning = np.broadcast_arrays(np.asarray(radius, dtype=float),
                                          np.asarray(turning, dtype=float))
    phi = disc_bending_angles(radius, length, n_discs)
    out = np.empty(phi.shape + (3,))
    with np.errstate(invalid="ignore"):  # an infinite radius or angle: NaN (flagged), no warning
        in_plane = radius[..., None] * 2.0 * np.sin(0.5 * phi) ** 2
        out[..., 0] = in_plane * np.cos(turning)[..., None]
        out[..., 1] = in_plane * np.sin(turning)[..., None]
        out[..., 2] = radius[..., None] * np.sin(phi)
    return out


# --- eq 11: disc diameters -----------------------------------------------------------------
def disc_diameter(pressure, d0=0.05, slope=3.0e-8, curvature=1.0e-11):
    """Diameter of the free discs 2 and 3 vs chamber pressure, eq 11 in SI.

    ``D = d0 + slope P + curvature P**2``; the paper's fit ``D[cm] = 5 + 0.003 P + 0.001 P**2``
    (P in kPa) is ``d0 = 0.05 m``, ``slope = 3e-8 m/Pa``, ``curvature = 1e-11 m/Pa**2`` (the
    defaults).

    pressure : ndarray, shape (...), Pa   gauge pressure in the chamber
    returns  : ndarray, shape (...), m
    """
    p = np.asarray(pressure, dtype=float)
    return d0 + slope * p + curvature * p * p
