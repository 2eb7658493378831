"""Inverse kinematics: a tip target -> a configuration -> actuator commands.

Two robots, two models, both deterministic and vectorized over targets (leading axes ``...``).

Tendon arm, constant curvature (sperling-arm, Sperling 2018 ch. 4)
---------------------------------------------------------------
A target tip ``(x, y, z)`` fixes the constant-curvature arc through it: :func:`cc.config_from_tip`
gives ``(kappa, phi, ell)`` for every bending angle in [0, 360) degrees (the thesis's eq 4.10,
``ell = arcsin(z kappa) / kappa``, only holds below 90). The tendon lengths follow from eq 4.14,
generalized to each tendon's own angle ``a_i`` and radius ``r_i``::

    l_i = ell * (1 - kappa * r_i * cos(a_i - phi))           (cc.lengths_from_config)

and the motor counter targets from the spool: the tendon is pulled in by ``d_i = L0 - l_i``
(``L0`` the length of the straight, untensioned arm, rig geometry ``length_m``) and the counter
advances ``counts_per_rev`` per spool revolution of ``2 pi spool_radius`` of tendon::

    counts_i = round(d_i * counts_per_rev / (2 pi spool_radius_i))

**How ell is chosen.** It is not: a tip has three coordinates and the arc three parameters, so
the target fixes ``ell`` (the backbone's arc length: how far the arm is compressed) along with
the bending angle ``theta = kappa ell`` and direction ``phi``. It is *limited* instead. With
``l_i = ell - theta r_i cos(a_i - phi)`` and every tendon pulled in by ``0 <= d_i <= d_max``
(tendons pull, they cannot push: a tendon longer than ``L0`` would be slack and the arm would
not take the shape), a target is reachable only if, for every tendon,
``L0 - d_max + theta r_i cos(a_i - phi) <= ell <= L0 + theta r_i cos(a_i - phi)``; ``d_max`` is
the rig's ``tendon_travel_m`` limit narrowed by ``counter_counts`` and by an optional
``max_travel_m`` (a protocol's fence, e.g. the arm's stop). A target outside is refused,
naming the target, the tendon and the bound (:meth:`TendonArm.check`). Targets on a plane
``z = const`` at a constant distance from the axis (the circle of ``protocols/circle.toml``) all
share one ``(kappa, ell)``: only ``phi`` changes along the circle.

Growing robot, order-n continuous curvature (the growing-robot paper sec. III-B)
-----------------------------------------------------------------
Heading ``theta(l) = c l**n / n!`` and length ``L = L0 - K theta``
(:mod:`softlab.models.continuous`) put the tip at ``L * (C_n(theta), S_n(theta))`` with
``C_n = int_0^1 cos(theta t**n) dt`` and ``S_n = int_0^1 sin(theta t**n) dt``. The *direction*
of the tip from the base, ``psi = atan2(S_n, C_n)``, depends on ``theta`` alone and rises
monotonically over the paper's tip angles 0-90 deg (``psi = theta / 2`` for n = 1; 0 to 29.3 deg
for n = 2), so the paper's two-unknown search (a genetic algorithm on a 5-term Taylor series)
reduces to one scalar equation ``psi(theta) = atan2(y, x)``, solved by a safeguarded Newton
iteration on the exact model (Fresnel integrals for n = 2, Gauss-Legendre quadrature for n > 2,
closed forms for n = 0, 1), with the exact derivatives
``dC_n/dtheta = (cos theta - C_n) / (n theta)`` and
``dS_n/dtheta = (sin theta - S_n) / (n theta)``. Then ``L = |p| / |(C_n, S_n)|``,
``L0 = L + K theta``, ``c = n! theta / L**n`` and the steering motor angle (eq 4)
``P = (a L0**2 + b L0 + g) theta``. The paper's bounds ``|p| <= L0 <= 2 |p|`` and
``0 <= theta <= 90 deg`` and the rig's actuator limits are checked; a target outside any of them
is refused with an error naming it, never answered with a best effort.

All inputs and outputs are SI (m, rad); counters are counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from softlab.errors import BadInput, LimitError, RigError
from softlab.models import cc, continuous
from softlab.rigs import Rig

__all__ = [
    "tendon_lengths_from_tip",
    "sensor_lengths_from_tracker",
    "counts_from_travel",
    "travel_from_counts",
    "TendonArm",
    "TendonSolution",
    "GrowingRobot",
    "GrowingSolution",
    "chord_angle",
    "solve_tip_angle",
]

TENDON_KINDS = ("tendon-motor",)


def _fmt_mm(xyz) -> str:
    return ", ".join(f"{v * 1000:.1f}" for v in np.atleast_1d(xyz)) + " mm"


def _as_targets(xyz, dims: int, name: str = "targets") -> np.ndarray:
    xyz = np.asarray(xyz, dtype=float)
    if xyz.ndim < 1 or xyz.shape[-1] != dims:
        raise BadInput(f"{name} must have shape (..., {dims}), got shape {xyz.shape}")
    bad = ~np.all(np.isfinite(xyz), axis=-1)
    if np.any(bad):
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        raise BadInput(f"target {_index_text(index)} is not a finite point: {xyz[index].tolist()}")
    return xyz


def _index_text(index: tuple[int, ...]) -> str:
    if len(index) == 1:
        return str(index[0] + 1)  # people count targets from 1
    return str(tuple(i + 1 for i in index))


# --- tendon arm: pure functions -------------------------------------------------------------
def tendon_lengths_from_tip(xyz, radius, angles):
    """Constant-curvature configuration and tendon lengths that put the tip at ``xyz``.

    Parameters
    ----------
    xyz : ndarray, shape (..., 3), metres
        Target tip positions in the base frame (z along the undeformed backbone).
    radius : float or ndarray, shape (N,), metres
        Tendon distances from the centre line.
    angles : ndarray, shape (N,), rad
        Tendon positions around the centre line, from +x toward +y.

    Returns
    -------
    kappa : ndarray, shape (...), 1/m
    phi : ndarray, shape (...), rad
    ell : ndarray, shape (...), metres
    lengths : ndarray, shape (..., N), metres
        Tendon lengths (thesis eq 4.14 with each tendon's own angle and radius).
    """
    kappa, phi, ell = cc.config_from_tip(xyz)
    return kappa, phi, ell, cc.lengths_from_config(kappa, phi, ell, radius, angles)


def sensor_lengths_from_tracker(tip, radius, angles, base=None, base_quat=None):
    """Each sensor's length from a tracker's tip (and base) pose: Sperling 2018 sec. 6.1, where the
    calibration reads "the robot length using the EM sensor" (Algorithm 2, line 5).

    The tip is put into the base frame (``R_base^T (tip - base)``; without a base sensor the
    base frame is the tracker's), the constant-curvature arc through it is solved (the thesis's
    inverse kinematics, appendix A eqs A.13-A.16: :func:`cc.config_from_tip`), and each
    sensor's length is that arc's at the sensor's angle and radius (eqs A.17-A.18, the same as
    ``l_i = ell (1 - kappa r_i cos(a_i - phi))``). Where the arm is not a constant-curvature arc
    (gravity, friction, a twin's rod), this carries the model's error.

    Parameters
    ----------
    tip : ndarray, shape (n, 3), metres
    radius, angles : ndarray, shape (N,), metres and rad: the sensors' positions
    base : ndarray, shape (n, 3) or (3,), metres, optional: the base sensor's position
    base_quat : ndarray, shape (n, 4) or (4,), x y z w, optional: its orientation

    Returns
    -------
    ndarray, shape (n, N), metres; NaN where the tip (or base) is not finite.
    """
    p = np.asarray(tip, dtype=float)
    if base is not None:
        p = p - np.asarray(base, dtype=float)
    if base_quat is not None:
        q = np.broadcast_to(np.asarray(base_quat, dtype=float), p.shape[:-1] + (4,))
        p = _rotate_inverse(q, p)
    bad = ~np.all(np.isfinite(p), axis=-1)
    _, _, _, lengths = tendon_lengths_from_tip(np.where(bad[..., None], 0.0, p), radius,
                                               angles)
    lengths[bad] = np.nan
    return lengths


def _rotate_inverse(q, v):
    """``R(q)^T v`` for unit quaternions ``q`` (..., 4) as x, y, z, w and vectors (..., 3)."""
    xyz, w = q[..., :3], q[..., 3:4]
    # R^T v = v - 2 w (u x v) + 2 u x (u x v), with u the vector part
    t = np.cross(xyz, v)
    return v - 2.0 * w * t + 2.0 * np.cross(xyz, t)


def counts_from_travel(travel, spool_radius, counts_per_rev):
    """Counter values (float, unrounded) for tendon travel pulled in on a spool.

    travel : ndarray (..., N), metres;  spool_radius, counts_per_rev : float or (N,)
    returns : ndarray (..., N), counts = travel * counts_per_rev / (2 pi spool_radius)
    """
    return np.asarray(travel, dtype=float) * (
        np.asarray(counts_per_rev, dtype=float) / (2.0 * np.pi * np.asarray(spool_radius)))


def travel_from_counts(counts, spool_radius, counts_per_rev):
    """Tendon travel (m) for counter values: ``counts * 2 pi spool_radius / counts_per_rev``."""
    return np.asarray(counts, dtype=float) * (
        2.0 * np.pi * np.asarray(spool_radius, dtype=float) / np.asarray(counts_per_rev))


# --- tendon arm: the rig's actuators ----------------------------------------------------------
@dataclass(frozen=True)
class TendonSolution:
    """Inverse kinematics of tendon-arm targets; every array has the targets' leading shape.

    kappa (1/m), phi (rad), ell (m)      : the constant-curvature arc through each target
    lengths, travel : (..., N) m         : tendon lengths, travel pulled in (L0 - length)
    counts : (..., N) int64              : counter targets (rounded travel)
    residual_m : (...) m                 : |forward model of the exact lengths - target|
    quantized_tip : (..., 3) m           : tip the forward model gives for the rounded counts
    quantization_m : (...) m             : |quantized_tip - target|, the counters' resolution
    """

    targets: np.ndarray
    kappa: np.ndarray
    phi: np.ndarray
    ell: np.ndarray
    lengths: np.ndarray
    travel: np.ndarray
    counts: np.ndarray
    residual_m: np.ndarray
    quantized_tip: np.ndarray
    quantization_m: np.ndarray

    @property
    def bending_angle(self) -> np.ndarray:
        """theta = kappa * ell, rad."""
        return self.kappa * self.ell


@dataclass(frozen=True)
class TendonArm:
    """A tendon-driven CC arm as its rig describes it: geometry, spools, limits.

    rest_length : float, m             L0, backbone and tendon length of the straight, slack arm
    radius, angles : (N,) m, rad       where the tendons run
    spool_radius, counts_per_rev : (N,)
    travel_limits : (N, 2) m           tendon travel allowed (rig ``tendon_travel_m``, narrowed by
                                       ``counter_counts`` and by an optional ``max_travel_m``)
    count_limits : (N, 2) counts       rig ``counter_counts``
    speed_limits : (N, 2) 1            rig ``speed_fraction``
    max_speed : (N,) m/s               tendon speed at full motor speed
    """

    names: tuple[str, ...]
    rest_length: float
    radius: np.ndarray
    angles: np.ndarray
    spool_radius: np.ndarray
    counts_per_rev: np.ndarray
    travel_limits: np.ndarray
    count_limits: np.ndarray
    speed_limits: np.ndarray
    max_speed: np.ndarray

    @classmethod
    def from_rig(cls, rig: Rig, max_travel_m: float | None = None) -> TendonArm:
        """The tendon motors of ``rig`` (kind ``tendon-motor``, in the rig's order).

        ``max_travel_m`` narrows the travel limit (a protocol's own fence, e.g. the arm's stop).
        """
        tendons = [a for a in rig.actuators if a.kind in TENDON_KINDS]
        if len(tendons) < 3:
            raise RigError(f"rig '{rig.name}' has {len(tendons)} tendon motors; constant-"
                           "curvature tendon IK needs at least 3")
        rest = float(rig.geometry_value("length_m"))
        radius, angles, spool, cpr, travel, counts, speeds, vmax = ([] for _ in range(8))
        for a in tendons:
            if a.radius_m is None or a.angle_rad is None:
                raise RigError(f"rig '{rig.name}': actuator '{a.name}' needs angle_rad and "
                               "radius_m for tendon IK")
            radius.append(a.radius_m)
            angles.append(a.angle_rad)
            spool.append(float(a.parameter("spool_radius_m")))
            cpr.append(float(a.parameter("counts_per_rev")))
            per_count = 2 * math.pi * spool[-1] / cpr[-1]
            c_lo, c_hi = a.limits.get("counter_counts", (-math.inf, math.inf))
            t_lo, t_hi = a.limits.get("tendon_travel_m", (-math.inf, math.inf))
            t_lo, t_hi = max(t_lo, c_lo * per_count), min(t_hi, c_hi * per_count)
            if max_travel_m is not None:
                t_hi = min(t_hi, float(max_travel_m))
            travel.append((t_lo, t_hi))
            counts.append((c_lo, c_hi))
            speeds.append(a.limits.get("speed_fraction", (-1.0, 1.0)))
            params = a.parameters or {}
            vmax.append(float(params.get("max_speed_rad_per_s", math.inf)) * spool[-1])
        arr = np.asarray
        return cls(tuple(a.name for a in tendons), rest, arr(radius, float), arr(angles, float),
                   arr(spool, float), arr(cpr, float), arr(travel, float), arr(counts, float),
                   arr(speeds, float), arr(vmax, float))

    @property
    def travel_per_count(self) -> np.ndarray:
        """Tendon travel of one counter step, m, shape (N,)."""
        return 2 * np.pi * self.spool_radius / self.counts_per_rev

    def counts_from_travel(self, travel) -> np.ndarray:
        """Rounded counter targets (int64) for tendon travel (..., N), m."""
        return np.rint(counts_from_travel(travel, self.spool_radius, self.counts_per_rev)
                       ).astype(np.int64)

    def travel_from_counts(self, counts) -> np.ndarray:
        return travel_from_counts(counts, self.spool_radius, self.counts_per_rev)

    def lengths_from_counts(self, counts) -> np.ndarray:
        """Tendon lengths (..., N), m, for counter values: ``L0 - travel`` (can exceed L0)."""
        return self.rest_length - self.travel_from_counts(counts)

    def tip_from_lengths(self, lengths) -> np.ndarray:
        """Forward model: tendon lengths (..., N) -> tip (..., 3); slack tendons do not push."""
        lengths = np.minimum(np.asarray(lengths, dtype=float), self.rest_length)
        return cc.tip(*cc.config_from_lengths(lengths, self.radius, self.angles))

    def tip_from_counts(self, counts) -> np.ndarray:
        """Forward model from counter values (..., N) -> tip (..., 3), m."""
        return self.tip_from_lengths(self.lengths_from_counts(counts))

    def solve(self, xyz, check: bool = True) -> TendonSolution:
        """Inverse kinematics of targets ``xyz`` (..., 3), m; refuses unreachable ones.

        With ``check`` (the default) a target outside the limits raises a LimitError naming
        the first such target (see :meth:`check`).
        """
        xyz = _as_targets(xyz, 3)
        kappa, phi, ell, lengths = tendon_lengths_from_tip(xyz, self.radius, self.angles)
        travel = self.rest_length - lengths
        solution = self._finish(xyz, kappa, phi, ell, lengths, travel)
        if check:
            self.check(solution)
        return solution

    def _finish(self, xyz, kappa, phi, ell, lengths, travel) -> TendonSolution:
        with np.errstate(invalid="ignore"):
            model_tip = cc.tip(*cc.config_from_lengths(lengths, self.radius, self.angles))
            residual = np.linalg.norm(model_tip - xyz, axis=-1)
            finite = np.all(np.isfinite(travel), axis=-1, keepdims=True)
            counts = self.counts_from_travel(np.where(finite, travel, 0.0))
            quantized = self.tip_from_counts(counts)
            quantization = np.linalg.norm(quantized - xyz, axis=-1)
        return TendonSolution(xyz, kappa, phi, ell, lengths, travel, counts, residual,
                              quantized, quantization)

    def check(self, solution: TendonSolution, labels=None) -> None:
        """Raise a LimitError naming the first target the arm cannot take.

        Checks, per target: a finite arc (not on the negative z axis), tendon travel within
        ``travel_limits`` (so no tendon longer than ``L0``: a tendon cannot push), counters
        within ``count_limits``. ``labels`` (a sequence, one per target) names targets in the
        message; by default they are numbered from 1.
        """
        travel = solution.travel.reshape(-1, len(self.names))
        counts = solution.counts.reshape(-1, len(self.names))
        targets = solution.targets.reshape(-1, 3)
        lo, hi = self.travel_limits[:, 0], self.travel_limits[:, 1]
        c_lo, c_hi = self.count_limits[:, 0], self.count_limits[:, 1]
        with np.errstate(invalid="ignore"):
            bad_arc = ~np.all(np.isfinite(travel), axis=-1)
            tol = 1e-12
            short = travel < lo - tol   # tendon would have to be longer than allowed (slack)
            long_ = travel > hi + tol
            count_bad = (counts < c_lo) | (counts > c_hi)
        bad = bad_arc | short.any(-1) | long_.any(-1) | count_bad.any(-1)
        if not bad.any():
            return
        k = int(np.flatnonzero(bad)[0])
        label = labels[k] if labels is not None else f"target {k + 1}"
        where = f"{label} ({_fmt_mm(targets[k])})"
        if bad_arc[k]:
            raise LimitError(f"{where} is out of reach: no constant-curvature arc ends there "
                             "(a tip on or below the base, bending 360 degrees or more)")
        i = int(np.flatnonzero(short[k] | long_[k] | count_bad[k])[0])
        name = self.names[i]
        d = travel[k, i]
        length = self.rest_length - d
        if short[k, i]:
            if lo[i] <= 0.0 and d < 0:
                raise LimitError(
                    f"{where} is out of reach: {name} would have to be {length * 1000:.1f} mm "
                    f"long, longer than the slack arm's {self.rest_length * 1000:.1f} mm "
                    "(a tendon can pull, not push): bring the target closer to the base or "
                    "bend less")
            raise LimitError(f"{where} is out of reach: {name} would need a travel of "
                             f"{d * 1000:.1f} mm, below its limit {lo[i] * 1000:.1f} mm")
        if long_[k, i]:
            raise LimitError(
                f"{where} is out of reach: {name} would have to be pulled in "
                f"{d * 1000:.1f} mm, beyond its limit of {hi[i] * 1000:.1f} mm")
        raise LimitError(f"{where} is out of reach: {name} would need counter "
                         f"{int(counts[k, i])}, outside its limits "
                         f"[{c_lo[i]:g}, {c_hi[i]:g}]")


# --- growing robot: chord angle of the order-n body ------------------------------------------
def _unit_tip(n: int, theta: np.ndarray):
    """(C_n, S_n): the tip of a unit-length body at tip angle ``theta`` (exact model)."""
    if n == 0:
        return np.cos(theta), np.sin(theta)
    unit = continuous.tip(n, continuous.sharpness(n, theta, 1.0), 1.0)
    return unit[..., 0], unit[..., 1]


def _unit_tip_derivative(n: int, theta, c_n, s_n):
    """d(C_n, S_n)/dtheta = ((cos theta - C_n), (sin theta - S_n)) / (n theta); series near 0."""
    if n == 0:
        return -np.sin(theta), np.cos(theta)
    small = np.abs(theta) < 1e-4
    safe = np.where(small, 1.0, theta)
    d_c = np.where(small, -theta / (2 * n + 1), (np.cos(theta) - c_n) / (n * safe))
    d_s = np.where(small, 1.0 / (n + 1) - theta**2 / (2 * (3 * n + 1)),
                   (np.sin(theta) - s_n) / (n * safe))
    return d_c, d_s


def chord_angle(n: int, theta):
    """Direction of the tip from the base, ``psi = atan2(S_n, C_n)``, rad, for tip angles ``theta``.

    n : int (>= 0) order of the curvature;  theta : ndarray (...), rad;  returns ndarray (...).
    """
    theta = np.asarray(theta, dtype=float)
    c_n, s_n = _unit_tip(int(n), theta)
    return np.arctan2(s_n, c_n)


def solve_tip_angle(n: int, psi, theta_max: float = math.pi / 2, tol: float = 1e-15,
                    max_iter: int = 60):
    """Tip angle ``theta`` in [0, theta_max] whose chord angle is ``psi`` (safeguarded Newton).

    The chord angle must be monotone on [0, theta_max] (true for n <= 2 up to 90 deg and for
    every n used in the paper; checked here). Entries of ``psi`` outside
    ``[0, chord_angle(n, theta_max)]`` come back as NaN.

    Parameters
    ----------
    n : int
        Order of the curvature.
    psi : ndarray, shape (...), rad
        Wanted direction of the tip from the base, ``atan2(y, x)``.
    theta_max : float, rad
        Largest tip angle searched.

    Returns
    -------
    theta : ndarray, shape (...), rad
    iterations : int
        Newton iterations used (the largest over the targets).
    """
    n = int(n)
    psi = np.asarray(psi, dtype=float)
    out = np.full(psi.shape, np.nan)
    if n == 0:
        ok = (psi >= 0) & (psi <= theta_max)
        out[ok] = psi[ok]
        return out, 0
    if n == 1:
        ok = (psi >= 0) & (psi <= theta_max / 2)
        out[ok] = 2 * psi[ok]
        return out, 0
    psi_max = float(chord_angle(n, np.array(theta_max)))
    _check_monotone(n, theta_max)
    ok = (psi >= 0) & (psi <= psi_max)
    target = psi[ok]
    lo = np.zeros_like(target)
    hi = np.full_like(target, theta_max)
    theta = np.clip((n + 1) * target, 0.0, theta_max)  # small-angle inverse: psi ~ theta/(n+1)
    iterations = 0
    for iterations in range(1, max_iter + 1):  # noqa: B007 - reported
        c_n, s_n = _unit_tip(n, theta)
        f = np.arctan2(s_n, c_n) - target
        d_c, d_s = _unit_tip_derivative(n, theta, c_n, s_n)
        slope = (c_n * d_s - s_n * d_c) / (c_n * c_n + s_n * s_n)
        lo = np.where(f <= 0, theta, lo)
        hi = np.where(f >= 0, theta, hi)
        step = f / slope
        new = theta - step
        outside = ~((new >= lo) & (new <= hi)) | ~np.isfinite(new)
        new = np.where(outside, 0.5 * (lo + hi), new)
        done = np.abs(new - theta) <= tol * np.maximum(1.0, theta)
        theta = new
        if np.all(done | (f == 0)):
            break
    out[ok] = theta
    return out, iterations


_MONOTONE_CHECKED: set[tuple[int, float]] = set()


def _check_monotone(n: int, theta_max: float) -> None:
    key = (n, round(theta_max, 12))
    if key in _MONOTONE_CHECKED:
        return
    grid = np.linspace(0.0, theta_max, 2001)
    if np.any(np.diff(chord_angle(n, grid)) <= 0):
        raise BadInput(f"order n = {n}: the tip direction is not monotone in the tip angle up "
                       f"to {math.degrees(theta_max):.1f} deg, so a tip target does not fix "
                       "one shape")
    _MONOTONE_CHECKED.add(key)


@dataclass(frozen=True)
class GrowingSolution:
    """Inverse kinematics of growing-robot targets; arrays have the targets' leading shape.

    theta (rad): tip angle;  length (m): body length L = L0 - K theta;  length0 (m): L0, the
    straight length the tail reel sets;  sharpness (rad/m**n): c;  pull (rad): steering motor
    angle P (eq 4);  cable_travel (m): P * spool radius;  residual_m (m): |model tip - target|.
    """

    targets: np.ndarray
    theta: np.ndarray
    length: np.ndarray
    length0: np.ndarray
    sharpness: np.ndarray
    pull: np.ndarray
    cable_travel: np.ndarray
    residual_m: np.ndarray
    iterations: int


@dataclass(frozen=True)
class GrowingRobot:
    """The growing robot's model and limits, from its rig.

    order : int                       n (geometry ``curvature_order_count``)
    shortening_slope : float, m/rad   K in L = L0 - K theta
    pull_gain : (a, b, g)             P = (a L0**2 + b L0 + g) theta (eq 4; P in rad)
    max_tip_angle : float, rad        the paper's 90 deg
    length_limits : (lo, hi) m        the length motor's ``length_m`` limits (L0)
    pull_limits : (lo, hi) rad        the steering motor's ``motor_angle_rad`` limits
    cable_limits : (lo, hi) m         the steering motor's ``cable_travel_m`` limits
    spool_radius : float, m           steering spool
    """

    order: int
    shortening_slope: float
    pull_gain: tuple[float, float, float]
    max_tip_angle: float = math.pi / 2
    length_limits: tuple[float, float] = (0.0, math.inf)
    pull_limits: tuple[float, float] = (-math.inf, math.inf)
    cable_limits: tuple[float, float] = (-math.inf, math.inf)
    spool_radius: float = math.nan

    @classmethod
    def from_rig(cls, rig: Rig) -> GrowingRobot:
        g = rig.geometry
        order = int(rig.geometry_value("curvature_order_count"))
        steering = [a for a in rig.actuators if a.kind == "cable-motor"]
        length = [a for a in rig.actuators if a.kind == "length-motor"]
        if not steering or not length:
            raise RigError(f"rig '{rig.name}' needs a cable-motor and a length-motor for the "
                           "growing-robot IK")
        s, ln = steering[0], length[0]
        return cls(
            order=order,
            shortening_slope=float(rig.geometry_value("shortening_slope_m_per_rad")),
            pull_gain=(float(g.get("cable_pull_gain_quadratic_per_m2", 0.0)),
                       float(g.get("cable_pull_gain_linear_per_m", 0.0)),
                       float(rig.geometry_value("cable_pull_gain_ratio"))),
            max_tip_angle=float(g.get("max_tip_angle_rad", math.pi / 2)),
            length_limits=ln.limits.get("length_m", (0.0, math.inf)),
            pull_limits=s.limits.get("motor_angle_rad", (-math.inf, math.inf)),
            cable_limits=s.limits.get("cable_travel_m", (-math.inf, math.inf)),
            spool_radius=float((s.parameters or {}).get("spool_radius_m", math.nan)),
        )

    def pull_per_angle(self, length0):
        """Eq (4)'s factor ``a L0**2 + b L0 + g`` (rad of motor per rad of tip angle)."""
        a, b, g = self.pull_gain
        length0 = np.asarray(length0, dtype=float)
        return a * length0**2 + b * length0 + g

    def forward(self, length0, theta) -> np.ndarray:
        """Tip (..., 2), m, of a body of straight length L0 steered to tip angle theta."""
        length = continuous.length_at_angle(theta, length0, self.shortening_slope)
        n = self.order
        tip = continuous.tip(n, continuous.sharpness(n, theta, length), length)
        return tip[..., :2]

    def solve(self, xy, check: bool = True, labels=None) -> GrowingSolution:
        """(L0, theta, P) for targets ``xy`` (..., 2), m; refuses unreachable ones.

        Raises LimitError naming the first target outside the steerable sector, the paper's
        bounds ``|p| <= L0 <= 2|p|`` or the rig's limits (with ``check``, the default).
        """
        xy = _as_targets(xy, 2)
        n = self.order
        distance = np.hypot(xy[..., 0], xy[..., 1])
        psi = np.arctan2(xy[..., 1], xy[..., 0])
        theta, iterations = solve_tip_angle(n, psi, self.max_tip_angle)
        with np.errstate(invalid="ignore", divide="ignore"):
            c_n, s_n = _unit_tip(n, np.nan_to_num(theta))
            length = distance / np.hypot(c_n, s_n)
            length = np.where(np.isfinite(theta), length, np.nan)
            length0 = length + self.shortening_slope * theta
            sharp = continuous.sharpness(n, theta, length)
            pull = self.pull_per_angle(length0) * theta
            cable = pull * self.spool_radius
            model = continuous.tip(n, np.nan_to_num(sharp), np.nan_to_num(length))[..., :2]
            residual = np.where(np.isfinite(theta), np.linalg.norm(model - xy, axis=-1),
                                np.nan)
        solution = GrowingSolution(xy, theta, length, length0, sharp, pull, cable, residual,
                                   iterations)
        if check:
            self.check(solution, labels)
        return solution

    def check(self, solution: GrowingSolution, labels=None) -> None:
        """Raise a LimitError naming the first target the robot cannot reach.

        Checks, per target: a tip direction inside the steerable sector (tip angle 0 to
        ``max_tip_angle``), a positive body length, the paper's ``|p| <= L0 <= 2|p|``, the
        length motor's ``length_m`` limits on L0, the steering motor's angle and cable limits.
        """
        theta = np.asarray(solution.theta).reshape(-1)
        length = np.asarray(solution.length).reshape(-1)
        length0 = np.asarray(solution.length0).reshape(-1)
        pull = np.asarray(solution.pull).reshape(-1)
        cable = np.asarray(solution.cable_travel).reshape(-1)
        targets = solution.targets.reshape(-1, 2)
        distance = np.hypot(targets[:, 0], targets[:, 1])
        with np.errstate(invalid="ignore"):
            tests = [
                ("sector", ~np.isfinite(theta)),
                ("length", ~(length > 0)),
                ("paper", ~((distance * (1 - 1e-12) <= length0)
                            & (length0 <= 2 * distance * (1 + 1e-12)))),
                ("reel", ~((self.length_limits[0] <= length0)
                           & (length0 <= self.length_limits[1]))),
                ("pull", ~((self.pull_limits[0] <= pull) & (pull <= self.pull_limits[1]))),
                ("cable", np.isfinite(cable) & ~((self.cable_limits[0] <= cable)
                                                  & (cable <= self.cable_limits[1]))),
            ]
        bad = np.zeros(len(targets), bool)
        for _, mask in tests:
            bad |= mask
        if not bad.any():
            return
        k = int(np.flatnonzero(bad)[0])
        reason = next(name for name, mask in tests if mask[k])
        label = labels[k] if labels is not None else f"target {k + 1}"
        where = f"{label} ({_fmt_mm(targets[k])})"
        if reason == "sector":
            psi_max = float(chord_angle(self.order, np.array(self.max_tip_angle)))
            psi = math.degrees(math.atan2(targets[k, 1], targets[k, 0]))
            raise LimitError(
                f"{where} is out of reach: it lies {psi:.1f} deg off the straight body, and an "
                f"order-{self.order} body steered 0 to {math.degrees(self.max_tip_angle):.0f} "
                f"deg points its tip 0 to {math.degrees(psi_max):.1f} deg off it")
        if reason == "length":
            raise LimitError(f"{where} is out of reach: the body would have no length")
        if reason == "paper":
            raise LimitError(
                f"{where} is out of reach: it needs L0 = {length0[k] * 1000:.1f} mm, outside "
                f"the bounds |p| <= L0 <= 2|p| = [{distance[k] * 1000:.1f}, "
                f"{2 * distance[k] * 1000:.1f}] mm")
        if reason == "reel":
            lo, hi = self.length_limits
            raise LimitError(
                f"{where} is out of reach: it needs a straight length L0 = "
                f"{length0[k] * 1000:.1f} mm, outside the length motor's limits "
                f"[{lo * 1000:.0f}, {hi * 1000:.0f}] mm")
        if reason == "pull":
            lo, hi = self.pull_limits
            raise LimitError(
                f"{where} is out of reach: the steering motor would turn {pull[k]:.2f} rad, "
                f"outside its limits [{lo:g}, {hi:g}] rad")
        lo, hi = self.cable_limits
        raise LimitError(
            f"{where} is out of reach: the steering cable would travel {cable[k] * 1000:.1f} "
            f"mm, outside its limits [{lo * 1000:.0f}, {hi * 1000:.0f}] mm")
