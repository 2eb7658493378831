"""Mechanics core of the simulated rigs: quasi-static Cosserat rod statics in 3-D.

A clamped rod (Kirchhoff: unshearable, optionally extensible) with tendons routed along it at
any offsets (Rucker & Webster, "Statics and dynamics of continuum robots with general tendon
routing and external loading", IEEE T-RO 27(6) 2011), under gravity, distributed forces and
moments, point forces and a tip force and moment, solved as a boundary value problem by shooting:
a fixed-step fourth-order Runge-Kutta integration vectorized over every load case of a batch,
Newton's method on the base moment with a finite-difference Jacobian (computed in the same
vectorized pass), load continuation for cases a cold start misses, and warm starts from a previous
solution. Nothing here knows any estimator: the plants built on it are physics, not models.

Formulation (the composite rod + tendons, equivalent to Rucker & Webster's eqs 11-19)
------------------------------------------------------------------------------------
Frame: base at the origin with the rotation ``R(0) = base_rotation`` (identity by default: the
undeformed backbone along +z). ``p(s)``, ``R(s)``: centre line and material frame at arc length
``s`` (of the undeformed rod). ``N(s)``, ``M(s)``, world frame: the force and moment that the
part distal of ``s`` receives from everything outside it (external loads only: the tendons'
terminations are internal to that part), about ``p(s)``::

    p' = R v                N' = -f                 (f: distributed force, N/m)
    R' = R [u]x             M' = -p' x N - l        (l: distributed moment, N m/m)
    N(L) = F_tip            M(L) = M_tip            N jumps by the point forces

The rod's own internal force and moment are what remains after the tendons crossing the section
(tension ``tau_i``, body-frame offset ``r_i(s)``, unit tangent ``t_i``) take their share::

    m_b = R^T M - sum_i tau_i r_i x t_i,      u = u0 + K^-1 m_b,   K = diag(EI, EI, GJ)
    n_b = R^T N - sum_i tau_i t_i,            v = (0, 0, 1 + n_b,3 / EA)
    t_i = normalize(u x r_i + v + r_i')       (body frame; solved by fixed-point iteration)

A straight tendon parallel to the backbone (``r_i' = 0``) has ``t_i = e3`` exactly, so it adds the
pure moment ``tau r_i x e3``: a circular arc of curvature ``tau |r| / EI`` (the test case). The
tendon's length is the integral of ``|u x r_i + v + r_i'|``.

API (stable; other plants build on it)
--------------------------------------
``Rod(length_m, bending_stiffness_nm2, torsional_stiffness_nm2=None, axial_stiffness_n=None,
mass_per_length_kg_per_m=0.0, stiffness_profile=None, precurvature_per_m=None)``
    the rod; ``None`` axial stiffness = inextensible; ``stiffness_profile(s)`` -> relative EI.
``Tendons(offsets_m, ends_m=None, route=None, starts_m=None)``
    ``offsets_m`` (T, 2) body-frame (x, y) offsets of straight tendons, or ``route(s)`` ->
    (len(s), T, 2) for general routing; ``ends_m`` (T,) where each terminates (default: tip),
    ``starts_m`` (T,) where each is anchored (default: the base; e.g. a string pot's string
    between two points of the body).
``solve(rod, *, tensions_n=None, tendons=None, tip_force_n=None, tip_moment_nm=None,
gravity_m_per_s2=None, distributed_force_n_per_m=None, distributed_moment_nm_per_m=None,
point_forces=(), stiffness_scale=None, base_rotation=None, grid_m=None, guess=None,
pushing=False) -> RodShape``
    every load broadcasts over a leading batch shape ``(...)`` (vectors end in 3, tensions in T);
    tensions must be >= 0 (a tendon cannot push: ValueError otherwise) unless ``pushing`` says
    the "tendons" are push rods (negative tension: compression of the rod's element);
    loads are world-frame and fixed in direction; ``point_forces`` [(s_m, (..., 3))] on grid
    nodes; ``guess``: a previous ``RodShape`` or base moments (..., 3) for a warm start. Cases
    that do not converge are marked in ``RodShape.converged`` (no exception).
``RodShape``: ``s`` (G,), ``position`` (..., G, 3), ``rotation`` (..., G, 3, 3), ``curvature``
    (..., G, 3) body frame, ``stretch`` (..., G), ``force``/``moment`` (..., G, 3) composite (N, M),
    ``tendon_length`` (..., T), ``base_moment`` (..., 3), ``converged`` (...), ``iterations``.
``curve_length(shape, offset_m, start_m=0, end_m=None)`` -> (...): length of the surface curve
    at a body-frame offset (2,) or (C, 2) (e.g. a stretch sensor), Simpson over the grid.
``grid(length_m, points=(), max_step_m=...)`` -> (G,): a grid with a node on every point.

Accuracy: RK4 with ``max_step_m = L/40`` puts a 1 rad arc's tip within ~1e-9 L; the tests check it
against closed forms. Units SI throughout. Not modelled: shear (Kirchhoff), follower loads,
friction along the tendons (a plant adds it), contact, dynamics.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

DEFAULT_STEPS = 40          # RK4 steps over the length when no grid is given
NEWTON_TOL = 1e-10          # |tip residual| relative to the load scale
NEWTON_ITERATIONS = 25
CONTINUATION_STEPS = 6      # load steps for the cases Newton misses from its first guess
TENDON_ITERATIONS = 2       # fixed-point iterations for the tendons' tangents (exact in 1
                            # for a straight tendon without torsion)
FD_STEP = 1e-7              # relative finite-difference step of the Jacobian


@dataclass(frozen=True)
class Rod:
    """A clamped elastic rod.

    length_m : float                        undeformed length L
    bending_stiffness_nm2 : float           EI (isotropic in bending)
    torsional_stiffness_nm2 : float | None  GJ (default EI / 1.3: an incompressible solid, G = E/3
                                            and J = 2I would give 2/3; 1/1.3 is for nu = 0.3)
    axial_stiffness_n : float | None        EA; None = inextensible
    mass_per_length_kg_per_m : float        rho A, for gravity
    stiffness_profile : callable | None     profile(s) -> relative EI along s, ndarray from (G,)
    precurvature_per_m : (3,) | None        intrinsic body-frame curvature u0
    """

    length_m: float
    bending_stiffness_nm2: float
    torsional_stiffness_nm2: float | None = None
    axial_stiffness_n: float | None = None
    mass_per_length_kg_per_m: float = 0.0
    stiffness_profile: Callable[[np.ndarray], np.ndarray] | None = None
    precurvature_per_m: Sequence[float] | None = None

    @property
    def torsional(self) -> float:
        gj = self.torsional_stiffness_nm2
        return float(gj) if gj is not None else float(self.bending_stiffness_nm2) / 1.3


@dataclass(frozen=True)
class Tendons:
    """Tendons along the rod, each with a constant tension along it (no friction here).

    offsets_m : (T, 2)             body-frame (x, y) offset of straight tendons
    ends_m : (T,) | None           arc length where each terminates (default: the tip)
    route : callable | None        route(s) -> (len(s), T, 2) offsets for general routing
                                   (then ``offsets_m`` gives T and is the base's offset)
    starts_m : (T,) | None         arc length where each is anchored (default: the base)
    """

    offsets_m: np.ndarray
    ends_m: np.ndarray | None = None
    route: Callable[[np.ndarray], np.ndarray] | None = None
    starts_m: np.ndarray | None = None

    @property
    def count(self) -> int:
        return int(np.asarray(self.offsets_m).reshape(-1, 2).shape[0])


class RodShape(NamedTuple):
    s: np.ndarray
    position: np.ndarray
    rotation: np.ndarray
    curvature: np.ndarray
    stretch: np.ndarray
    force: np.ndarray
    moment: np.ndarray
    tendon_length: np.ndarray
    base_moment: np.ndarray
    converged: np.ndarray
    iterations: int

    @property
    def tip(self) -> np.ndarray:
        """Tip position (..., 3)."""
        return self.position[..., -1, :]


def grid(length_m: float, points=(), max_step_m: float | None = None) -> np.ndarray:
    """Nodes over ``[0, length_m]`` with one on each of ``points``; steps at most ``max_step_m``."""
    length_m = float(length_m)
    step = length_m / DEFAULT_STEPS if max_step_m is None else float(max_step_m)
    breaks = np.unique(np.concatenate([[0.0, length_m], np.asarray(points, float).ravel()]))
    if breaks[0] < 0 or breaks[-1] > length_m * (1 + 1e-12):
        raise ValueError(f"grid points must lie in [0, {length_m}] m")
    nodes = [breaks[:1]]
    for a, b in zip(breaks[:-1], breaks[1:], strict=True):
        n = max(1, math.ceil((b - a) / step - 1e-9))
        nodes.append(a + (b - a) * np.arange(1, n + 1) / n)
    out = np.concatenate(nodes)
    out[-1] = length_m
    return out


# --- small vector helpers (batch first) -------------------------------------------------------
def _rot(q):
    """Rotation matrices (B, 3, 3) of unit quaternions q = (w, x, y, z), (B, 4)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _quat(r):
    """Unit quaternion (4,) of a rotation matrix (3, 3)."""
    r = np.asarray(r, float)
    w = math.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


class _Problem:
    """Flattened loads of one batch and the integrator over the grid."""

    def __init__(self, rod: Rod, nodes, tensions, tendons, tip_force, tip_moment, f_dist, l_dist,
                 point_forces, scale, q0):
        self.rod = rod
        self.nodes = nodes
        self.tensions = tensions            # (B, T)
        self.tip_force = tip_force          # (B, 3)
        self.tip_moment = tip_moment        # (B, 3)
        self.f_dist = f_dist                # (B, 3) uniform distributed force
        self.l_dist = l_dist                # (B, 3)
        self.point_forces = point_forces    # {node index: (B, 3)}
        self.q0 = q0                        # (4,)
        self.stored = None                  # the last converged shot's (states, u, v3)
        ei = float(rod.bending_stiffness_nm2) * scale            # (B,)
        self.ei, self.gj = ei, rod.torsional * scale
        self.ea = None if rod.axial_stiffness_n is None else float(rod.axial_stiffness_n)
        self.u0 = (np.zeros(3) if rod.precurvature_per_m is None
                   else np.asarray(rod.precurvature_per_m, float))
        mids = 0.5 * (nodes[1:] + nodes[:-1])
        eps = 1e-12 * rod.length_m
        at = (nodes[:-1] + eps, mids, nodes[1:] - eps)
        prof = rod.stiffness_profile
        self.profile = [np.ones(len(nodes) - 1) if prof is None
                        else np.asarray(prof(a), float) for a in at]
        tcount = tendons.count if tendons is not None else 0
        self.tcount = tcount
        if tcount:
            base = np.asarray(tendons.offsets_m, float).reshape(-1, 2)
            ends = (np.full(tcount, rod.length_m) if tendons.ends_m is None
                    else np.asarray(tendons.ends_m, float))
            starts = (np.zeros(tcount) if tendons.starts_m is None
                      else np.asarray(tendons.starts_m, float))
            self.active = [((a[:, None] < ends[None, :]) & (a[:, None] > starts[None, :]))
                           .astype(float) for a in at]
            if tendons.route is None:
                self.route = [np.broadcast_to(base, (len(a), tcount, 2)) for a in at]
                self.route_d = [np.zeros((len(a), tcount, 2)) for a in at]
            else:
                h = 1e-6 * rod.length_m
                self.route = [np.asarray(tendons.route(a), float) for a in at]
                self.route_d = [(np.asarray(tendons.route(a + h), float)
                                 - np.asarray(tendons.route(a - h), float)) / (2 * h) for a in at]

    # The composite equations at one station, on the transposed state Y (13 + T, B): rows are
    # p (3), q (4), N (3), M (3), tendon lengths (T); k = which of (start, mid, end) of step i.
    def _context(self, rows):
        return {"ei": self.ei[rows], "gj": self.gj[rows], "tau": self.tensions[rows].T,
                "f": self.f_dist[rows].T, "l": self.l_dist[rows].T}

    def _rhs(self, i, k, y, ctx):
        """dY/ds (13 + T, B) and the curvature u (3, B), axial stretch v3 (B,)."""
        w, x, yy, z = y[3], y[4], y[5], y[6]
        xx, yq, zz = x * x, yy * yy, z * z
        r00, r11, r22 = 1 - 2 * (yq + zz), 1 - 2 * (xx + zz), 1 - 2 * (xx + yq)
        r01, r10 = 2 * (x * yy - w * z), 2 * (x * yy + w * z)
        r02, r20 = 2 * (x * z + w * yy), 2 * (x * z - w * yy)
        r12, r21 = 2 * (yy * z - w * x), 2 * (yy * z + w * x)
        n0, n1, n2, m0, m1, m2 = y[7], y[8], y[9], y[10], y[11], y[12]
        mb0 = r00 * m0 + r10 * m1 + r20 * m2
        mb1 = r01 * m0 + r11 * m1 + r21 * m2
        mb2 = r02 * m0 + r12 * m1 + r22 * m2
        prof = self.profile[k][i]
        ei = ctx["ei"] * prof
        gj = ctx["gj"] * prof
        u00, u01, u02 = self.u0
        nb2 = (r02 * n0 + r12 * n1 + r22 * n2) if self.ea is not None else None
        speed = None
        if not self.tcount:
            ux, uy, uz = u00 + mb0 / ei, u01 + mb1 / ei, u02 + mb2 / gj
            v3 = 1.0 + nb2 / self.ea if self.ea is not None else 1.0
        else:
            act = self.active[k][i][:, None]                               # (T, 1)
            tau = ctx["tau"] * act                                         # (T, B)
            rx, ry = self.route[k][i][:, 0:1], self.route[k][i][:, 1:2]    # (T, 1)
            dx, dy = self.route_d[k][i][:, 0:1], self.route_d[k][i][:, 1:2]
            tx = ty = 0.0
            tz = 1.0
            for _ in range(TENDON_ITERATIONS):
                # sum tau r x t with r = (rx, ry, 0): (ry tz, -rx tz, rx ty - ry tx)
                ttz = tau * tz
                ux = u00 + (mb0 - (ttz * ry).sum(0)) / ei
                uy = u01 + (mb1 + (ttz * rx).sum(0)) / ei
                uz = u02 + (mb2 - (tau * (rx * ty - ry * tx)).sum(0)) / gj
                v3 = 1.0 + (nb2 - ttz.sum(0)) / self.ea if self.ea is not None else 1.0
                ex = -uz * ry + dx                                         # u x r + v + r'
                ey = uz * rx + dy
                ez = ux * ry - uy * rx + v3
                in_plane = np.any(ex) or np.any(ey)
                speed = np.sqrt(ex * ex + ey * ey + ez * ez) if in_plane else np.abs(ez)
                if not in_plane:
                    break       # t = e3 exactly (straight, no torsion): the first pass is exact
                tx, ty, tz = ex / speed, ey / speed, ez / speed
        dp0, dp1, dp2 = r02 * v3, r12 * v3, r22 * v3
        out = np.empty_like(y)
        out[0], out[1], out[2] = dp0, dp1, dp2
        out[3] = -0.5 * (x * ux + yy * uy + z * uz)
        out[4] = 0.5 * (w * ux + yy * uz - z * uy)
        out[5] = 0.5 * (w * uy + z * ux - x * uz)
        out[6] = 0.5 * (w * uz + x * uy - yy * ux)
        f, lm = ctx["f"], ctx["l"]
        out[7], out[8], out[9] = -f[0], -f[1], -f[2]
        out[10] = -(dp1 * n2 - dp2 * n1) - lm[0]
        out[11] = -(dp2 * n0 - dp0 * n2) - lm[1]
        out[12] = -(dp0 * n1 - dp1 * n0) - lm[2]
        if self.tcount:
            out[13:] = speed * act
        return out, (ux, uy, uz), v3

    def initial(self, base_moment, rows):
        """State at s = 0 (B, 13 + T): p = 0, q0, N(0) exactly (world-fixed loads), M(0)."""
        b = len(rows)
        total = self.tip_force[rows] + self.f_dist[rows] * self.rod.length_m
        for f in self.point_forces.values():
            total = total + f[rows]
        y = np.zeros((b, 13 + self.tcount))
        y[:, 3:7] = self.q0
        y[:, 7:10] = total
        y[:, 10:13] = base_moment
        return y

    def integrate(self, y, rows, store=False):
        """Integrate the states y (B, 13 + T) from the base to the tip; with ``store``, every
        node's state (B, G, 13 + T), curvature (B, G, 3) and stretch (B, G)."""
        nodes = self.nodes
        ctx = self._context(rows)
        y = np.ascontiguousarray(y.T)
        b = y.shape[1]
        out = [y] if store else None
        curv, stretch = [], []

        def keep(u, v3):
            curv.append(np.stack(np.broadcast_arrays(*u, np.zeros(b))[:3], -1))
            stretch.append(np.broadcast_to(v3, (b,)))

        for i in range(len(nodes) - 1):
            d = nodes[i + 1] - nodes[i]
            k1, u1, v1 = self._rhs(i, 0, y, ctx)
            k2 = self._rhs(i, 1, y + 0.5 * d * k1, ctx)[0]
            k3 = self._rhs(i, 1, y + 0.5 * d * k2, ctx)[0]
            k4 = self._rhs(i, 2, y + d * k3, ctx)[0]
            y = y + d / 6.0 * (k1 + 2.0 * (k2 + k3) + k4)
            y[3:7] /= np.sqrt((y[3:7] ** 2).sum(0))
            if i + 1 in self.point_forces:
                y[7:10] -= self.point_forces[i + 1][rows].T
            if store:
                out.append(y)
                keep(u1, v1)
        if store:
            _, u_end, v_end = self._rhs(len(nodes) - 2, 2, y, ctx)
            keep(u_end, v_end)
            return (np.stack(out, 0).transpose(2, 0, 1), np.stack(curv, 1),
                    np.stack(stretch, 1))
        return y.T

    def residual(self, base_moment, rows):
        """Tip moment mismatch (B, 3) in N m."""
        y = self.integrate(self.initial(base_moment, rows), rows)
        return y[:, 10:13] - self.tip_moment[rows]

    def newton(self, base_moment, rows, iterations=NEWTON_ITERATIONS):
        """Newton on M(0) for the cases ``rows``; returns (M0, converged, iterations)."""
        scale = self.load_scale[rows]
        b = len(rows)
        done = np.zeros(b, bool)
        used = 0
        for used in range(1, iterations + 1):  # noqa: B007
            h = FD_STEP * scale
            trial = np.concatenate([base_moment] + [base_moment + h[:, None] * np.eye(3)[j]
                                                    for j in range(3)])
            tiled = np.tile(rows, 4)
            states, curv, stretch = self.integrate(self.initial(trial, tiled), tiled, store=True)
            res = (states[:, -1, 10:13] - self.tip_moment[tiled]).reshape(4, b, 3)
            r0 = res[0]
            done = np.all(np.abs(r0) <= NEWTON_TOL * scale[:, None], -1) & np.all(
                np.isfinite(r0), -1)
            if done.all():
                # the converged cases' shapes come with the last shot: no final pass
                self.stored = (states[:b], curv[:b], stretch[:b])
                break
            jac = np.stack([(res[j + 1] - r0) / h[:, None] for j in range(3)], -1)   # (B,3,3)
            try:
                step = np.linalg.solve(jac, r0[..., None])[..., 0]
            except np.linalg.LinAlgError:
                step = np.linalg.lstsq(jac.reshape(-1, 3), r0.reshape(-1), rcond=None)[0]
                step = np.broadcast_to(step, r0.shape)
            norm = np.linalg.norm(step, axis=-1, keepdims=True)
            limit = scale[:, None]
            step = np.where(norm > limit, step * limit / np.maximum(norm, 1e-300), step)
            step = np.where(np.isfinite(step), step, 0.0)
            base_moment = np.where(done[:, None], base_moment, base_moment - step)
        return base_moment, done, used


def _vector(a, batch, name):
    a = np.zeros(3) if a is None else np.asarray(a, float)
    if a.shape[-1:] != (3,):
        raise ValueError(f"{name} must end in an axis of 3 (x, y, z), got shape {a.shape}")
    return a


def solve(rod: Rod, *, tensions_n=None, tendons: Tendons | None = None, tip_force_n=None,
          tip_moment_nm=None, gravity_m_per_s2=None, distributed_force_n_per_m=None,
          distributed_moment_nm_per_m=None, point_forces: Sequence[tuple[float, object]] = (),
          stiffness_scale=None, base_rotation=None, grid_m=None, guess=None,
          pushing: bool = False) -> RodShape:
    """Static shape of a clamped rod under tendons and external loads.

    Parameters
    ----------
    rod : Rod
    tensions_n : ndarray (..., T), N            tendon tensions (>= 0), with ``tendons``
    tendons : Tendons
    tip_force_n, tip_moment_nm : (..., 3)       world-frame tip loads (fixed direction)
    gravity_m_per_s2 : (3,) or (..., 3)         e.g. (0, 0, -9.81): with the rod's mass per length
    distributed_force_n_per_m, distributed_moment_nm_per_m : (..., 3)  uniform, world frame
    point_forces : [(s_m, force (..., 3))]      world-frame forces at arc lengths (grid nodes)
    stiffness_scale : (...)                     multiplies EI and GJ per case (e.g. pressure)
    base_rotation : (3, 3)                      R(0), world from body
    grid_m : (G,)                               nodes (see :func:`grid`); default L/40 steps
    guess : RodShape or (..., 3)                a previous solution's base moment (warm start)
    pushing : bool                              the tendons are push rods: negative tensions
                                                (compression) allowed; otherwise ValueError

    Returns
    -------
    RodShape over the broadcast batch shape of the loads; ``converged`` marks each case.
    """
    nt = tendons.count if tendons is not None else 0
    tens = np.zeros((nt,)) if tensions_n is None else np.asarray(tensions_n, float)
    if tens.shape[-1:] != (nt,):
        raise ValueError(f"tensions_n must end in an axis of {nt} (one per tendon), got "
                         f"shape {tens.shape}")
    if not np.all(np.isfinite(tens)):
        raise ValueError("tensions_n must be finite")
    if not pushing and np.any(tens < 0):
        raise ValueError(f"tensions_n must be >= 0 (a tendon cannot push; the most negative is "
                         f"{float(tens.min()):.6g} N); pushing=True for push rods")
    f_tip = _vector(tip_force_n, None, "tip_force_n")
    m_tip = _vector(tip_moment_nm, None, "tip_moment_nm")
    g = _vector(gravity_m_per_s2, None, "gravity_m_per_s2")
    f_d = _vector(distributed_force_n_per_m, None, "distributed_force_n_per_m")
    l_d = _vector(distributed_moment_nm_per_m, None, "distributed_moment_nm_per_m")
    points = [(float(s), _vector(f, None, "point force")) for s, f in point_forces]
    scale = np.ones(()) if stiffness_scale is None else np.asarray(stiffness_scale, float)
    guess_m = None
    if guess is not None:
        guess_m = np.asarray(guess.base_moment if isinstance(guess, RodShape) else guess, float)
    shapes = [tens.shape[:-1], f_tip.shape[:-1], m_tip.shape[:-1], g.shape[:-1], f_d.shape[:-1],
              l_d.shape[:-1], scale.shape, *(f.shape[:-1] for _, f in points)]
    if guess_m is not None:
        shapes.append(guess_m.shape[:-1])
    batch = np.broadcast_shapes(*shapes)
    b = int(np.prod(batch, dtype=int))

    def flat(a, last):
        return np.broadcast_to(a, batch + last).reshape((b,) + last).copy()

    nodes = (grid(rod.length_m, [s for s, _ in points]) if grid_m is None
             else np.asarray(grid_m, float))
    node_of = {}
    for s, f in points:
        idx = int(np.argmin(np.abs(nodes - s)))
        if abs(nodes[idx] - s) > 1e-9 * rod.length_m:
            raise ValueError(f"point force at s = {s} m is not on a grid node (use grid(..., "
                             "points=[...]))")
        node_of[idx] = node_of.get(idx, 0) + flat(f, (3,))
    q0 = np.array([1.0, 0, 0, 0]) if base_rotation is None else _quat(base_rotation)
    f_dist = flat(f_d, (3,)) + flat(g, (3,)) * rod.mass_per_length_kg_per_m
    prob = _Problem(rod, nodes, flat(tens, (nt,)), tendons, flat(f_tip, (3,)), flat(m_tip, (3,)),
                    f_dist, flat(l_d, (3,)), node_of, flat(scale, ()), q0)
    length = rod.length_m
    load = (np.linalg.norm(prob.tip_moment, axis=-1)
            + np.linalg.norm(prob.tip_force, axis=-1) * length
            + np.linalg.norm(f_dist, axis=-1) * length**2
            + np.linalg.norm(prob.l_dist, axis=-1) * length
            + prob.tensions.sum(-1) * (np.abs(np.asarray(tendons.offsets_m)).max() if nt else 0)
            + sum(np.linalg.norm(f, axis=-1) for f in node_of.values()) * length)
    prob.load_scale = np.maximum(load, 1e-9 * prob.ei * 1.0 / length)
    rows = np.arange(b)
    if guess_m is not None:
        m0 = flat(guess_m, (3,))
    else:
        m0 = _straight_guess(prob, nodes, rows)
    m0, ok, used = prob.newton(m0, rows)
    if not ok.all():
        bad = np.flatnonzero(~ok)
        m_b = np.zeros((len(bad), 3))
        saved = (prob.tensions, prob.tip_force, prob.tip_moment, prob.f_dist, prob.l_dist,
                 prob.point_forces)
        good = np.zeros(len(bad), bool)
        for k in range(1, CONTINUATION_STEPS + 1):
            lam = k / CONTINUATION_STEPS
            prob.tensions, prob.tip_force, prob.tip_moment = (lam * a for a in saved[:3])
            prob.f_dist, prob.l_dist = lam * saved[3], lam * saved[4]
            prob.point_forces = {i: lam * f for i, f in saved[5].items()}
            m_b, good, n = prob.newton(m_b, bad)
            used += n
        (prob.tensions, prob.tip_force, prob.tip_moment, prob.f_dist, prob.l_dist,
         prob.point_forces) = saved
        m0[bad] = m_b
        ok[bad] = good
    if ok.all() and prob.stored is not None and len(prob.stored[0]) == b:
        states, curv, stretch = prob.stored
    else:
        states, curv, stretch = prob.integrate(prob.initial(m0, rows), rows, store=True)
    rot = _rot(states[..., 3:7].reshape(-1, 4)).reshape(b, len(nodes), 3, 3)

    def out(a, last):
        return a.reshape(batch + a.shape[1:1 + len(last)] + last) if last else a.reshape(batch)

    g_count = len(nodes)
    return RodShape(
        s=nodes,
        position=states[..., 0:3].reshape(batch + (g_count, 3)),
        rotation=rot.reshape(batch + (g_count, 3, 3)),
        curvature=curv.reshape(batch + (g_count, 3)),
        stretch=stretch.reshape(batch + (g_count,)),
        force=states[..., 7:10].reshape(batch + (g_count, 3)),
        moment=states[..., 10:13].reshape(batch + (g_count, 3)),
        tendon_length=states[:, -1, 13:].reshape(batch + (nt,)),
        base_moment=m0.reshape(batch + (3,)),
        converged=ok.reshape(batch),
        iterations=used,
    )


def _straight_guess(prob: _Problem, nodes, rows):
    """M(0) for the straight rod: the loads' moment about the base, less the tendons' share."""
    rot0 = _rot(prob.q0[None])[0]
    axis = rot0[:, 2]
    length = prob.rod.length_m
    m0 = prob.tip_moment[rows] + np.cross(axis * length, prob.tip_force[rows])
    m0 = m0 + np.cross(axis * length / 2, prob.f_dist[rows] * length) + prob.l_dist[rows] * length
    for i, f in prob.point_forces.items():
        m0 = m0 + np.cross(axis * nodes[i], f[rows])
    return m0


def curve_length(shape: RodShape, offset_m, start_m: float = 0.0, end_m: float | None = None):
    """Length of the surface curve ``p + R r`` at body-frame offset(s) between two arc lengths.

    offset_m : (2,) or (C, 2), metres     body-frame (x, y) offset(s) of the curve
    start_m, end_m : float                arc lengths of its ends (grid nodes; default 0 and L)
    returns : (...,) or (..., C), metres  integral of |u x r + v| (Simpson on the grid nodes'
                                          values where the interval has an even count, else
                                          trapezoid on a refined interpolation)
    """
    off = np.asarray(offset_m, float)
    single = off.ndim == 1
    off = off.reshape(-1, 2)
    s = shape.s
    end = s[-1] if end_m is None else float(end_m)
    a = int(np.argmin(np.abs(s - start_m)))
    b = int(np.argmin(np.abs(s - end)))
    if abs(s[a] - start_m) > 1e-9 * s[-1] or abs(s[b] - end) > 1e-9 * s[-1]:
        raise ValueError("curve ends must lie on grid nodes (use grid(..., points=[...]))")
    u = shape.curvature[..., a:b + 1, :]
    v3 = shape.stretch[..., a:b + 1]
    # |u x r + v| with r = (rx, ry, 0), v = (0, 0, v3): (u x r)_z = ux ry - uy rx; the in-plane
    # part is -uz ry, uz rx (torsion).
    ux, uy, uz = u[..., None, 0], u[..., None, 1], u[..., None, 2]
    rx, ry = off[:, 0], off[:, 1]
    speed = np.sqrt((uz * ry) ** 2 + (uz * rx) ** 2 + (v3[..., None] + ux * ry - uy * rx) ** 2)
    x = s[a:b + 1]
    length = _simpson(speed, x)
    return length[..., 0] if single else length


def _simpson(y, x):
    """Composite Simpson along axis -2 of y (..., n, C) on nodes x (n,) (any spacing)."""
    n = len(x)
    if n < 3:
        return np.trapezoid(y, x, axis=-2)
    from scipy.integrate import simpson

    return simpson(y, x=x, axis=-2)


__all__ = ["Rod", "RodShape", "Tendons", "curve_length", "grid", "solve"]
