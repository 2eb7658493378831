"""Planar elastica: the tip loads of a clamped rod from the three LVPCC readings, and its shape.

A planar, inextensible, unshearable elastic rod (Euler's elastica) of length ``h`` and uniform
bending stiffness ``EI``, clamped at the base (heading 0 along +x), loaded at the tip by a force
``F`` (two components) and a moment ``M``, and optionally by its own weight, a known uniform load
``w`` (N/m) along the gravity direction ``g = (cos gamma, sin gamma)`` in the base frame. Frame and
signs are those of :mod:`softlab.models.lvpcc`: base at the origin, ``x`` along the undeformed
axis, headings from +x toward +y, the sensors on the +y side, so a positive angle bends toward
them.

Equations (derived here)
------------------------
With ``psi(s)`` the heading, ``kappa = psi'`` the curvature and ``n(s)`` the resultant of the
loads acting on the part ``[s, h]``, ``n(s) = F + w g (h - s)``. Moment balance of ``[s, h]``
about ``p(s)``, differentiated, gives ``m'(s) = -t x n = n_x sin psi - n_y cos psi`` with the
tangent ``t = (cos psi, sin psi)`` and ``m = EI kappa``. ``EI`` cancels out of the shape: per
unit stiffness, ``f = F / EI`` (1/m^2), ``mu = M / EI`` (1/m), ``q = w g / EI`` (1/m^3)::

    psi' = kappa                     kappa' = nx sin psi - ny cos psi
    nx = f_x + q_x (h - s)           ny = f_y + q_y (h - s)
    psi(0) = 0                       kappa(h) = mu

Three unknowns per sample. Rather than shoot on ``kappa(0)`` for given ``(f, mu)`` inside a
second solve, the unknowns here are ``u = (kappa(0), f_x, f_y)``: then the shape is one initial
value problem from the base, and ``mu = kappa(h)`` is read off its end. In the dimensionless arc
length ``sigma = s / h`` with ``k = kappa h``, ``f h^2``, ``q h^3`` the length ``h`` drops out.

Readings
--------
The offset curve at ``r`` of any planar centre line without folds (``r kappa < 1``) has the
length ``ds - r dpsi``, so the string pots give the heading at their inner ends exactly, the
measurement model :mod:`softlab.models.lvpcc` uses (M1 over ``[0, P1 h]``, M2 over
``[(1 - P2) h, h]``)::

    psi(P1 h) = (P1 h - M1) / r              psi((1 - P2) h) = alpha - (P2 h - M2) / r
    psi(h) = alpha

Checked against ``lvpcc.sensor_lengths``: ``M1 = s1 - r psi(s1)`` and
``M2 = P2 h - r (alpha - psi(s2))`` there too (``tests/models/test_rod.py``).

Solver
------
Shooting: a classical fourth-order Runge-Kutta integration over a fixed grid of ``steps``
steps per unit ``sigma`` (nodes on both sensor ends), with the variational equations alongside
(``d/du`` of ``(psi, k)``: 6 more states) where a Jacobian is wanted, so a pass gives the three
residuals ``psi(s_i) - psi_i`` and their 3 x 3 Jacobian. Levenberg-Marquardt on ``u`` (a Newton
step when the step reduces the residual, more damping when not), all samples of a batch at once
(arrays of shape ``(8, n)``, integrated in cache-sized blocks of ``CHUNK`` samples with
preallocated stages: no per-sample loop), with the samples that have converged dropped from the
work set. The Jacobian is refreshed lazily: trial steps are shot without the variational
equations (a quarter of the work) and the Jacobian is recomputed only after a rejected step,
when a step at a stale one shrank less than ``REFRESH_RATIO`` times, or to confirm a
least-squares point. A sample is done at a residual below ``tol`` (an exact fit), at a
stationary point (gradient, step below ``STEP_TOL``, or a cost that moved less than
``COST_RTOL`` relatively), or where the step the model promises is below the cost's rounding.

Compiled kernel: where numba imports (``pip install softlab[fast]``), the LM loop and its
shots run per sample in :mod:`softlab.models._rod_kernel`, the same algorithm step for step
(every state in registers; the cold starts and a stream's warm starts too, every column solved
in place in the batch's arrays; pieces of the batch on a pool of threads, :func:`_run_blocks`,
taken in turn so both cores stay busy to the batch's end); :data:`KERNEL` chooses, and the
numpy path here is the reference both are tested against (``tests/models/test_rod.py``). It
compiles on first use (~6-8 s of CPU) and is kept in the user's cache folder (a later process
loads it in ~0.4 s; :func:`softlab.models._rod_kernel.cache_folder`), so "auto" takes it for
batches of :data:`KERNEL_MIN_SAMPLES` or more (or as many announced by :func:`expect`), and
for every batch once taken.

Start: the cubic heading through the readings (the ``poly`` estimator's shape) gives
``kappa(0)`` and, by least squares on the equilibrium equation along the rod, ``f``; or a
previous estimate (``initial=``). A stream (a batch of ``2 WARM_SPACING`` samples or more) is
solved as anchors and followers: every ``WARM_SPACING``-th sample from its cold start, then
each other sample from its anchor's solution moved by the first-order change of the solution
with the readings (a Newton step that costs no integration), where its readings lie within
``WARM_RADIUS`` of the anchor's; a warm-started sample left with a misfit is solved again from
its cold start and the better fit kept. A sample that does not converge from its start is
restarted from the solution of the sample before it, then refitted.

Where no elastica matches the readings (noise no rod explains, readings past a fold, loads that
coil the rod), the result is the least-squares shape that LM stopped at and the sample is flagged
``RESIDUAL`` (its ``residual`` says by how much, in rad); where the Jacobian is nearly singular
(a load the readings do not observe: the axial force of a straight rod) it is flagged
``ILL_CONDITIONED``, the shape still being the fitted one. Non-finite readings give NaN with
``INVALID``; a finite reading never gives a NaN.

Stiffness profile (``profile``): a known ``EI(s) / EI_ref`` (the bellows' ripple) makes the
second state the bending moment per unit ``EI_ref`` and ``psi' = (EI_ref / EI(s)) k``.

Regularization, two kinds, both off by default (the exact fit):

* ``prior``, ``prior_weight``: Tikhonov toward a prior ``u`` (zero loads by default), minimizing
  ``|r|^2 + prior_weight^2 |u - u_prior|^2`` in the dimensionless ``u``. Sized by the noise it
  keeps noisy readings of a nearly straight joint from being "explained" by huge axial forces.
* :func:`smooth_readings`: the readings of a stream averaged over its previous samples where
  they agree within the sensors' noise (a chi^2 gate), to be fitted instead of the raw ones.

RK4 with ``STEPS = 12`` per length puts the centre line within 1.2e-7 m of the simulator's
rod (0.5 mm steps) for random tip loads bending the 250 mm joint past 2 rad (16 steps: 3.5e-8 m;
8: 5.6e-7 m, with the tip moment 1.3e-5 off; ``tests/models/test_rod.py`` asks 1e-6 m and
1e-5); a stiffness profile takes ``PROFILE_STEPS = 16`` (its ripple, four periods along the
rod, is 1.6e-5 m off at 12).

Notes on the sources
--------------------
Sorensen & Killpack's printed eqs (1)-(3) are exact for its two-arc geometry only if its ``P2`` is
read as M2's attachment point from the base (``1 - P2`` here: M2's straight length is ``P2 h``),
against its own sentence; and its OCR is unreliable (signs and subscripts). Nothing here uses those
equations: only the offset-curve reading above, derived from first principles. The paper has no
rod model; this module is new.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np

from softlab.models.cc import _cos_sin
from softlab.numerics.threads import thread_budget

__all__ = [
    "RESIDUAL",
    "ILL_CONDITIONED",
    "RESTARTED",
    "INVALID",
    "FOLD",
    "RodEstimate",
    "estimate",
    "backbone",
    "readings",
    "gravity_load",
    "reading_covariance",
    "smooth_readings",
]

#: Flag bit: no elastica matches the readings within ``tol``; the least-squares shape is
#: returned (``residual`` gives the heading misfit, rad).
RESIDUAL = 1
#: Flag bit: the readings barely observe a load (condition number of the 3 x 3 Jacobian above
#: ``max_condition``), e.g. the axial force of a nearly straight rod.
ILL_CONDITIONED = 2
#: Flag bit: the cold start did not converge; the sample was restarted from its predecessor's
#: solution.
RESTARTED = 4
#: Flag bit: a reading was not finite; that sample's outputs are NaN.
INVALID = 8
#: Flag bit: the fitted curvature toward the sensors reaches ``1 / r`` somewhere, where the
#: sensed surface would fold and the length readings no longer hold.
FOLD = 16

STEPS = 12              # RK4 steps per rod length (shape error < 2e-7 m here past 2 rad of bending)
PROFILE_STEPS = 16      # the same with a stiffness profile (its ripple wants the finer grid)
MAX_ITERATIONS = 15
TOLERANCE = 1e-10       # rad: residual norm of a converged sample
MAX_CONDITION = 1e7
MAX_STEP = 4.0          # largest LM step in the dimensionless u per iteration
RESTART_SWEEPS = 1
COST_RTOL = 1e-10        # relative cost change below which a least-squares fit is done
STEP_TOL = 1e-9          # dimensionless u: a least-squares fit whose last step was smaller is done
WARM_SPACING = 16        # samples: a stream's anchors, solved from their cold start
WARM_RADIUS = 0.05       # rad: readings this close to the anchor's start from its solution
REFRESH_RATIO = 10.0     # a step at a stale Jacobian shrinking less than this: refresh it
CHUNK = 4096            # samples per pass of the integrators: their work arrays stay in cache
#: Which code solves a batch: "auto" (the compiled kernel, :mod:`softlab.models._rod_kernel`,
#: where numba imports: ``pip install softlab[fast]``; else numpy), "numpy" (the reference) or
#: "numba". The environment's ``SOFTLAB_ROD_KERNEL`` sets it for a process.
KERNEL = os.environ.get("SOFTLAB_ROD_KERNEL", "auto")
#: "auto": the fewest samples worth compiling the kernel for (in one batch, or announced by
#: :func:`expect`): the compile costs ~6-8 s of CPU where the user's cache does not hold it
#: yet (loading it from there ~0.4 s) and saves ~17 us per sample on one core
#: (docs/performance.md), so it pays from ~0.5 million samples the first time.
KERNEL_MIN_SAMPLES = 500_000
KERNEL_BLOCK = 256      # samples per piece of a compiled batch run on threads (at least)
KERNEL_PIECES = 8       # pieces per thread of a compiled batch (at most): its tail balanced
SMOOTHING_WINDOW = 21     # samples (0.2 s at the rig's 100 Hz)
CHI2_GATE = 11.34         # chi^2 of 3 readings at 99 %: the prior explains the sample


class RodEstimate(NamedTuple):
    """Result of :func:`estimate`; every field has the sample shape ``(...)``.

    Attributes
    ----------
    kappa0 : ndarray, 1/m            base moment per unit stiffness (the base curvature)
    fx, fy : ndarray, 1/m^2          tip force per unit bending stiffness, base frame
    m : ndarray, 1/m                 tip moment per unit bending stiffness (the tip curvature)
    qx, qy : ndarray, 1/m^3          distributed load per unit stiffness (gravity), as given
    residual : ndarray, rad          norm of the heading misfit at the fitted loads
    iterations : ndarray of int64    LM iterations spent
    flags : ndarray of int64         bitmask of RESIDUAL, ILL_CONDITIONED, RESTARTED, INVALID,
                                     FOLD; 0 for an exact, well-conditioned fit
    """

    kappa0: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    m: np.ndarray
    qx: np.ndarray
    qy: np.ndarray
    residual: np.ndarray
    iterations: np.ndarray
    flags: np.ndarray


def gravity_load(w_over_ei, gravity_angle):
    """(qx, qy), 1/m^3: the weight per length per unit stiffness along ``gravity_angle``.

    w_over_ei : float or ndarray, 1/m^3     weight per length / EI = mass per length g / EI
    gravity_angle : float or ndarray, rad   direction of gravity in the base frame, from +x
                                            toward +y (pi: the joint stands upright)
    """
    w = np.asarray(w_over_ei, dtype=float)
    a = np.asarray(gravity_angle, dtype=float)
    return w * np.cos(a), w * np.sin(a)


def _grid(stops, steps):
    """Nodes of [0, 1] with every value of ``stops`` on a node; (nodes (G,), index of stops)."""
    stops = np.asarray(stops, dtype=float)
    breaks = np.unique(np.concatenate([[0.0, 1.0], np.clip(stops, 0.0, 1.0)]))
    nodes = [breaks[:1]]
    for a, b in zip(breaks[:-1], breaks[1:], strict=True):
        count = max(1, int(np.ceil((b - a) * steps - 1e-9)))
        nodes.append(a + (b - a) * np.arange(1, count + 1) / count)
    grid = np.concatenate(nodes)
    grid[-1] = 1.0
    index = np.searchsorted(grid, np.clip(stops, 0.0, 1.0) - 1e-12)
    return grid, index


def _steps(steps, profile):
    """RK4 steps per length: as given, else :data:`STEPS` (:data:`PROFILE_STEPS` with a
    stiffness profile)."""
    if steps is not None:
        return int(steps)
    return STEPS if profile is None else PROFILE_STEPS


def _flexibility(grid, profile):
    """(3, G - 1) values of EI_ref / EI at each step's start, middle and end (None: uniform).

    One-sided at the nodes, so a stiffness jump placed on a node is integrated exactly.
    """
    if profile is None:
        return None
    eps = 1e-12
    at = (grid[:-1] + eps, 0.5 * (grid[1:] + grid[:-1]), grid[1:] - eps)
    relative = np.stack([np.broadcast_to(np.asarray(profile(a), dtype=float), a.shape)
                         for a in at])
    if not np.all(np.isfinite(relative) & (relative > 0)):
        raise ValueError("the stiffness profile must be positive and finite on [0, 1]")
    return 1.0 / relative


def _rk4_step(rhs, a: float, b: float, y: np.ndarray, fa, fm, fb) -> None:
    """One classical Runge-Kutta step of ``y' = rhs(s, y, flex)`` from ``a`` to ``b``, in place
    (``fa``, ``fm``, ``fb``: the stiffness factor at the start, middle and end of the step)."""
    dt = b - a
    mid = 0.5 * (a + b)
    k1 = rhs(a, y, fa)
    k2 = rhs(mid, y + (0.5 * dt) * k1, fm)
    k3 = rhs(mid, y + (0.5 * dt) * k2, fm)
    k4 = rhs(b, y + dt * k3, fb)
    k2 += k3
    k2 *= 2.0
    k1 += k4
    k1 += k2
    k1 *= dt / 6.0
    y += k1


def _shoot(u, q, grid, wanted, flex=None, sensitivity=True):
    """RK4 of (psi, k) and, with ``sensitivity``, d(psi, k)/du, in sigma = s / h.

    u : (3, n) dimensionless (k0, fx h^2, fy h^2); q : (2, n) or (2, 1) dimensionless q h^3.
    ``k`` is the bending moment per unit reference stiffness, times h (the curvature times h
    where the stiffness is the reference one); ``flex`` from :func:`_flexibility`.
    Returns psi at the ``wanted`` node indices (W, n), J (W, 3, n) or None, k at the tip (n,)
    and the largest curvature times h on the grid (n,). The samples go through in blocks of
    ``CHUNK`` columns, so the integrator's work arrays stay in the cache.
    """
    n = u.shape[1]
    out_psi = np.empty((len(wanted), n))
    out_jac = np.empty((len(wanted), 3, n)) if sensitivity else None
    k_tip = np.empty(n)
    k_max = np.empty(n)
    for lo in range(0, n, CHUNK):
        hi = min(n, lo + CHUNK)
        qc = q if q.shape[1] == 1 else q[:, lo:hi]
        _shoot_block(u[:, lo:hi], qc, grid, wanted, flex, sensitivity, out_psi[:, lo:hi],
                     None if out_jac is None else out_jac[:, :, lo:hi], k_tip[lo:hi],
                     k_max[lo:hi])
    return out_psi, out_jac, k_tip, k_max


def _shoot_block(u, q, grid, wanted, flex, sensitivity, out_psi, out_jac, k_tip, k_max):
    """:func:`_shoot` on one block of columns, into the given outputs; the RK4 stages in
    preallocated arrays (one ufunc call per stage and state group, no temporaries of the
    state's size)."""
    n = u.shape[1]
    size = 8 if sensitivity else 2
    y = np.zeros((size, n))
    y[1] = u[0]
    if sensitivity:
        y[5] = 1.0
    fx, fy = u[1], u[2]
    qx, qy = q[0], q[1]
    loaded = bool(np.any(q != 0.0))
    d = np.empty_like(y)        # the stage's derivative
    acc = np.empty_like(y)      # y + the weighted stages so far
    stage = np.empty_like(y)    # the next stage's argument
    nx, ny = np.empty(n), np.empty(n)
    ca, sa, tmp = np.empty(n), np.empty(n), np.empty(n)
    np.multiply(y[1], 1.0 if flex is None else flex[0, 0], out=k_max)
    slot = {int(i): j for j, i in enumerate(wanted)}
    if 0 in slot:
        out_psi[slot[0]] = 0.0
        if sensitivity:
            out_jac[slot[0]] = 0.0

    def rhs(sig, z, f):
        """d = (psi', k', d psi'/du, d k'/du) at ``sig`` of the state ``z``."""
        # cos, sin from t = tan(psi / 2) (numpy's SIMD tan: see models.cc._cos_sin)
        np.multiply(z[0], 0.5, out=tmp)
        np.tan(tmp, out=tmp)
        np.multiply(tmp, tmp, out=ca)               # t^2
        np.add(ca, 1.0, out=sa)                     # 1 + t^2
        np.divide(1.0, sa, out=sa)                  # 1 / (1 + t^2)
        np.subtract(1.0, ca, out=ca)
        np.multiply(ca, sa, out=ca)                 # cos
        np.multiply(tmp, sa, out=sa)
        np.multiply(sa, 2.0, out=sa)                # sin
        if loaded:
            rest = 1.0 - sig
            np.multiply(qx, rest, out=nx)
            np.add(nx, fx, out=nx)
            np.multiply(qy, rest, out=ny)
            np.add(ny, fy, out=ny)
            gx, gy = nx, ny
        else:
            gx, gy = fx, fy
        if f == 1.0:
            d[0] = z[1]
        else:
            np.multiply(z[1], f, out=d[0])
        np.multiply(gx, sa, out=d[1])
        np.multiply(gy, ca, out=tmp)
        d[1] -= tmp
        if sensitivity:
            if f == 1.0:
                d[2:5] = z[5:8]
            else:
                np.multiply(z[5:8], f, out=d[2:5])
            np.multiply(gx, ca, out=tmp)
            np.multiply(gy, sa, out=nx if not loaded else ny)  # gy no longer needed
            np.add(tmp, nx if not loaded else ny, out=tmp)
            np.multiply(z[2:5], tmp, out=d[5:8])
            d[6] += sa
            d[7] -= ca

    for i in range(len(grid) - 1):
        a, b = grid[i], grid[i + 1]
        fa, fm, fb = (1.0, 1.0, 1.0) if flex is None else flex[:, i]
        dt = b - a
        mid = 0.5 * (a + b)
        rhs(a, y, fa)                                   # k1
        np.multiply(d, dt / 6.0, out=acc)
        acc += y
        np.multiply(d, 0.5 * dt, out=stage)
        stage += y
        rhs(mid, stage, fm)                             # k2
        np.multiply(d, dt / 3.0, out=stage)
        acc += stage
        np.multiply(d, 0.5 * dt, out=stage)
        stage += y
        rhs(mid, stage, fm)                             # k3
        np.multiply(d, dt / 3.0, out=stage)
        acc += stage
        np.multiply(d, dt, out=stage)
        stage += y
        rhs(b, stage, fb)                               # k4
        np.multiply(d, dt / 6.0, out=stage)
        np.add(acc, stage, out=y)
        if fb == 1.0:
            np.maximum(k_max, y[1], out=k_max)
        else:
            np.multiply(y[1], fb, out=tmp)
            np.maximum(k_max, tmp, out=k_max)
        j = slot.get(i + 1)
        if j is not None:
            out_psi[j] = y[0]
            if sensitivity:
                out_jac[j] = y[2:5]
    k_tip[:] = y[1]


def _cold_start(target, sig, q):
    """Start u (3, n) from the cubic heading through the readings and the equilibrium equation.

    target : (3, n) headings at ``sig`` (3,); q : (2, n) or (2, 1). The cubic
    ``psi = a s + b s^2/2 + c s^3/3`` (in sigma) gives k0 = a and k'(sigma) = b + 2 c sigma;
    f then solves, by least squares over points along the rod (lightly damped toward 0),
    ``k' = nx sin psi - ny cos psi``. By the compiled kernel where :func:`_kernel` gives one
    (the same formulas, cos and sin from tan of the half angle, on the batch's threads).
    """
    design = np.column_stack([sig, sig**2 / 2.0, sig**3 / 3.0])
    kernel = _kernel(target.shape[1])
    if kernel is not None:
        out = np.empty((3, target.shape[1]))
        target, q = _f64(target), _f64(q)
        inverse, pts = np.linalg.inv(design), np.linspace(0.05, 0.95, 10)
        _run_blocks(lambda lo, hi: kernel.cold_start(lo, hi, target, inverse, pts, q, out),
                    target.shape[1])
        return out
    q = np.broadcast_to(q, (2, target.shape[1]))
    coef = np.linalg.solve(design, target)                           # (3, n)
    pts = np.linspace(0.05, 0.95, 10)[:, None]                       # (P, 1)
    psi = coef[0] * pts + coef[1] * pts**2 / 2.0 + coef[2] * pts**3 / 3.0
    dk = coef[1] + 2.0 * coef[2] * pts
    sin, cos = np.sin(psi), np.cos(psi)
    rest = 1.0 - pts
    rhs = dk - (q[0] * rest * sin - q[1] * rest * cos)
    # Normal equations of [sin, -cos] [fx, fy] = rhs, with a small ridge.
    a11 = (sin * sin).sum(0) + 1e-3
    a12 = -(sin * cos).sum(0)
    a22 = (cos * cos).sum(0) + 1e-3
    b1 = (sin * rhs).sum(0)
    b2 = -(cos * rhs).sum(0)
    det = a11 * a22 - a12 * a12
    fx = (a22 * b1 - a12 * b2) / det
    fy = (a11 * b2 - a12 * b1) / det
    return np.stack([coef[0], fx, fy])


def _condition(jac):
    """Frobenius-norm condition number of each (3, 3, n) Jacobian (inf where singular):
    ``|J| |adj J| / |det J|``, closed form (an SVD per sample costs 10x more)."""
    j = jac
    cof = np.stack([
        j[1, 1] * j[2, 2] - j[1, 2] * j[2, 1], j[1, 2] * j[2, 0] - j[1, 0] * j[2, 2],
        j[1, 0] * j[2, 1] - j[1, 1] * j[2, 0], j[0, 2] * j[2, 1] - j[0, 1] * j[2, 2],
        j[0, 0] * j[2, 2] - j[0, 2] * j[2, 0], j[0, 1] * j[2, 0] - j[0, 0] * j[2, 1],
        j[0, 1] * j[1, 2] - j[0, 2] * j[1, 1], j[0, 2] * j[1, 0] - j[0, 0] * j[1, 2],
        j[0, 0] * j[1, 1] - j[0, 1] * j[1, 0]])
    det = j[0, 0] * cof[0] + j[0, 1] * cof[1] + j[0, 2] * cof[2]
    norm = np.sqrt((j * j).sum((0, 1)) * (cof * cof).sum(0))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(det != 0, norm / np.abs(det), np.inf)


def _solve3(a, b):
    """Batched solve of a (n, 3, 3) x = b (n, 3), by the adjugate (closed form: the batched
    LAPACK call costs ~10x more for 3 x 3 systems); the matrices here are symmetric positive
    definite (damped normal equations), inf/NaN where one is singular."""
    m = np.moveaxis(a, 0, -1)                                         # (3, 3, n)
    c00 = m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1]
    c01 = m[1, 2] * m[2, 0] - m[1, 0] * m[2, 2]
    c02 = m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0]
    c10 = m[0, 2] * m[2, 1] - m[0, 1] * m[2, 2]
    c11 = m[0, 0] * m[2, 2] - m[0, 2] * m[2, 0]
    c12 = m[0, 1] * m[2, 0] - m[0, 0] * m[2, 1]
    c20 = m[0, 1] * m[1, 2] - m[0, 2] * m[1, 1]
    c21 = m[0, 2] * m[1, 0] - m[0, 0] * m[1, 2]
    c22 = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
    det = m[0, 0] * c00 + m[0, 1] * c01 + m[0, 2] * c02
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        return np.stack([(c00 * b0 + c10 * b1 + c20 * b2) * inv,
                         (c01 * b0 + c11 * b1 + c21 * b2) * inv,
                         (c02 * b0 + c12 * b1 + c22 * b2) * inv], axis=-1)


_compiled = None          # the kernel module once imported; False: numba is not there
_used = False             # the kernel was chosen once in this process (it is compiled)


def _kernel(n):
    """The compiled kernel module for a batch of ``n`` samples, or None (the numpy path).

    "auto" (:data:`KERNEL`): the kernel where numba imports and the batch has at least
    :data:`KERNEL_MIN_SAMPLES` samples, or once it was chosen in this process (it compiles on
    first use, ~6-8 s, unless the user's cache holds it: a smaller batch is done sooner by the
    numpy path). "numba": always,
    an ImportError without numba; "numpy": never.
    """
    global _compiled, _used
    if KERNEL == "numpy" or n == 0:
        return None
    if KERNEL not in ("auto", "numba"):
        raise ValueError(f"softlab.models.rod.KERNEL (SOFTLAB_ROD_KERNEL) must be 'auto', "
                         f"'numpy' or 'numba', got {KERNEL!r}")
    if KERNEL == "auto" and not _used and n < KERNEL_MIN_SAMPLES:
        return None
    if _compiled is None:
        try:
            from softlab.models import _rod_kernel
        except ImportError:
            _compiled = False
        else:
            _compiled = _rod_kernel
    if _compiled is False:
        if KERNEL == "numba":
            raise ImportError("the rod's compiled kernel (SOFTLAB_ROD_KERNEL=numba) needs "
                              "numba: pip install 'softlab[fast]'")
        return None
    if KERNEL == "auto":
        _used = True
    return _compiled


def expect(total) -> None:
    """A caller about to estimate ``total`` samples in batches of any size (``softlab
    estimate``'s blocks) says so: "auto" then takes the compiled kernel for all of them where
    ``total`` reaches :data:`KERNEL_MIN_SAMPLES`."""
    _kernel(int(total))


def _threads(n):
    """Threads worth starting for a compiled batch of n samples (the kernel releases the GIL;
    one in a thread that runs beside others: :func:`softlab.numerics.threads.thread_budget`)."""
    return max(1, min(thread_budget(), n // KERNEL_BLOCK))


_pool = None              # the threads of compiled batches, started on first use
_pool_size = 0
_pool_lock = threading.Lock()


def _forget_pool():
    """After a fork: the parent's threads are not in the child; it starts its own."""
    global _pool, _pool_size, _pool_lock
    _pool, _pool_size, _pool_lock = None, 0, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def _run_blocks(func, n):
    """``func(lo, hi)`` over [0, n) on :func:`_threads` threads, in contiguous pieces taken in
    turn by whichever thread is free (up to :data:`KERNEL_PIECES` per thread, at least
    :data:`KERNEL_BLOCK` samples each): a thread whose samples cost more iterations does not
    leave the other idle at the batch's tail."""
    global _pool, _pool_size
    count = _threads(n)
    if count == 1:
        func(0, n)
        return
    pieces = max(count, min(count * KERNEL_PIECES, n // KERNEL_BLOCK))
    bounds = np.linspace(0, n, pieces + 1).round().astype(int).tolist()
    with _pool_lock:      # (callers on several threads share it; one too small is left idle)
        if _pool is None or _pool_size < count:
            _pool, _pool_size = ThreadPoolExecutor(count, thread_name_prefix="softlab-rod"), count
        pool = _pool
    for done in [pool.submit(func, lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:],
                                                             strict=True)]:
        done.result()


def _f64(a):
    return np.ascontiguousarray(a, dtype=np.float64)


class _Compiled(NamedTuple):
    """A batch's arrays as the compiled kernel takes them, and its outputs (for every column)."""

    target: np.ndarray
    q: np.ndarray
    grid: np.ndarray
    slot: np.ndarray
    flex: np.ndarray
    prior: np.ndarray
    r: np.ndarray
    jac: np.ndarray
    k_tip: np.ndarray
    k_max: np.ndarray
    its: np.ndarray
    cost: np.ndarray

    @classmethod
    def of(cls, n, target, q, grid, wanted, flex, prior):
        w = len(wanted)
        grid = _f64(grid)
        slot = np.full(grid.size, -1, np.int64)
        slot[np.asarray(wanted)] = np.arange(w)
        return cls(_f64(target), _f64(q), grid, slot,
                   np.empty((3, 0)) if flex is None else _f64(flex),
                   np.empty((3, 0)) if prior is None else _f64(prior),
                   np.empty((w, n)), np.empty((w, 3, n)), np.empty(n), np.empty(n),
                   np.empty(n, np.int64), np.empty(n))

    def solve(self, kernel, cols, work, weight, tol, max_iterations):
        """The kernel's LM on the columns ``cols`` of ``work`` (3, n), in place, on threads."""
        def block(lo, hi):
            kernel.lm(cols, lo, hi, work, self.target, self.q, self.grid, self.slot,
                      self.flex, self.prior, float(weight), float(tol), int(max_iterations),
                      MAX_STEP, STEP_TOL, COST_RTOL, REFRESH_RATIO, self.r, self.jac,
                      self.k_tip, self.k_max, self.its, self.cost)

        _run_blocks(block, cols.size)

    def outputs(self, work):
        return work, self.r, self.jac, self.k_tip, self.k_max, self.its, self.cost


def _lm_kernel(kernel, u, target, q, grid, wanted, flex, prior, weight, tol, max_iterations):
    """:func:`_lm_numpy` by the compiled kernel (same arguments, same results to the solver's
    tolerance); ``u`` is updated in place as there."""
    n = u.shape[1]
    work = _f64(u)
    batch = _Compiled.of(n, target, q, grid, wanted, flex, prior)
    batch.solve(kernel, np.arange(n), work, weight, tol, max_iterations)
    u[...] = work
    return batch.outputs(u)


def _lm_stream_kernel(kernel, u, target, q, grid, wanted, flex, prior, weight, tol,
                      max_iterations, limit, finite):
    """:func:`_lm_stream` by the compiled kernel: the same anchors, warm starts and
    verification, every column solved in place in the batch's own arrays (no gathering of the
    anchors' and followers' columns nor scattering of their results), each stage on the
    batch's threads."""
    n = u.shape[1]
    work = _f64(u)
    cold = work.copy()
    batch = _Compiled.of(n, target, q, grid, wanted, flex, prior)
    cols = np.arange(n)
    anchors = cols[::WARM_SPACING]
    rest = np.flatnonzero(cols % WARM_SPACING)
    batch.solve(kernel, anchors, work, weight, tol, max_iterations)
    near = np.zeros(rest.size, bool)
    finite = np.ascontiguousarray(finite, dtype=bool)
    _run_blocks(lambda lo, hi: kernel.warm_start(
        rest, lo, hi, WARM_SPACING, work, batch.r, batch.jac, batch.target, batch.q,
        batch.prior, float(weight), float(limit), WARM_RADIUS, MAX_STEP, finite, near),
        rest.size)
    batch.solve(kernel, rest, work, weight, tol, max_iterations)
    return _verify_warm_starts(list(batch.outputs(work)), rest, near, limit, cold, target, q,
                               grid, wanted, flex, prior, weight, tol, max_iterations)


def _verify_warm_starts(out, rest, near, limit, cold, target, q, grid, wanted, flex, prior,
                        weight, tol, max_iterations):
    """A stream's outputs ``out`` (list, :func:`_lm`'s order) with every warm-started column
    (``rest[near]``) left with a misfit over ``limit`` solved again from its cold start, the
    better of the two kept (the iterations of both counted)."""
    res = out[1][:, rest]
    again = rest[near & (np.sqrt((res * res).sum(0)) > limit)]
    if again.size:
        c_out = _lm(cold[:, again], target[:, again], _columns(q, again), grid, wanted, flex,
                    _columns(prior, again), weight, tol, max_iterations)
        win = c_out[6] < out[6][again]
        for full, part in zip(out, c_out, strict=True):
            full[..., again[win]] = part[..., win]
        out[5][again[~win]] += c_out[5][~win]
    return tuple(out)


def _lm(u, target, q, grid, wanted, flex, prior, weight, tol, max_iterations):
    """:func:`_lm_numpy`, by the compiled kernel where :func:`_kernel` gives one."""
    kernel = _kernel(u.shape[1])
    if kernel is not None and len(set(np.asarray(wanted).tolist())) == len(wanted):
        return _lm_kernel(kernel, u, target, q, grid, wanted, flex, prior, weight, tol,
                          max_iterations)
    return _lm_numpy(u, target, q, grid, wanted, flex, prior, weight, tol, max_iterations)


def _lm_numpy(u, target, q, grid, wanted, flex, prior, weight, tol, max_iterations):
    """Levenberg-Marquardt on every column of u at once, with a lazily refreshed Jacobian.

    A trial step is shot without the variational equations (the heading only, a quarter of the
    work); the Jacobian is refreshed, by a shot with them, only where it is needed: after a
    rejected step, when a step made with a stale Jacobian is not ``REFRESH_RATIO`` times
    smaller than the one before it, and before a stationary point is accepted (checked with
    the Jacobian there). An exact fit is converged when its residual is below ``tol``,
    whichever Jacobian led there; a least-squares fit when its cost moved less than
    ``COST_RTOL`` relatively, or where a rejected step (at a fresh Jacobian) promised a cost
    reduction below the cost's rounding.

    Returns u, residuals r (W, n), J (W, 3, n), k at the tip, the largest k, iterations, cost.
    J is the last one computed: at the solution or within the last few (small) steps of it.
    """
    n = u.shape[1]
    psi, jac, k_tip, k_max = _shoot(u, q, grid, wanted, flex)
    r = psi - target
    cost = (r * r).sum(0)
    if prior is not None:
        d = u - prior
        cost = cost + weight**2 * (d * d).sum(0)
    lam = np.full(n, 1e-10)
    last = np.full(n, np.inf)          # size of each sample's last accepted step
    its = np.zeros(n, np.int64)
    fresh = np.ones(n, bool)           # J evaluated at the current u
    refresh = np.zeros(n, bool)        # J to be recomputed before the next step
    stalled = np.zeros(n, bool)
    eye = np.eye(3)
    q_cols = q.shape[1] > 1
    active = np.flatnonzero(np.isfinite(cost))
    for _ in range(max_iterations):
        # Done: an exact fit, or a stationary point of the cost (least squares), with a
        # Jacobian at that point.
        g = np.einsum("wpn,wn->pn", jac[:, :, active], r[:, active])
        if prior is not None:
            g += weight**2 * (u[:, active] - prior[:, active])
        stationary = (np.sqrt((g * g).sum(0)) <= 1e-3 * tol) | (last[active] <= STEP_TOL)
        if prior is None:
            exact = np.sqrt(cost[active]) <= tol
        else:
            exact = np.zeros(active.size, bool)
        done = exact | stalled[active] | (stationary & fresh[active])
        refresh[active[stationary & ~done]] = True
        active = active[~done & (lam[active] < 1e3)]   # 1e3: stalled at a least-squares point
        if active.size == 0:
            break
        stale = active[refresh[active] & ~fresh[active]]
        if stale.size:
            s_psi, s_jac, s_tip, s_max = _shoot(u[:, stale], q[:, stale] if q_cols else q,
                                                grid, wanted, flex)
            r[:, stale] = s_psi - target[:, stale]
            jac[:, :, stale] = s_jac
            k_tip[stale], k_max[stale] = s_tip, s_max
            fresh[stale] = True
        refresh[active] = False
        J = jac[:, :, active]                                        # (W, 3, a)
        ra = r[:, active]
        jtj = np.einsum("wpa,wqa->apq", J, J)                         # (a, 3, 3)
        grad = np.einsum("wpa,wa->ap", J, ra)                         # (a, 3)
        if prior is not None:
            jtj = jtj + weight**2 * eye
            grad = grad + weight**2 * (u[:, active] - prior[:, active]).T
        scale = np.maximum(np.trace(jtj, axis1=1, axis2=2) / 3.0, 1e-12)
        step = -_solve3(jtj + (lam[active] * scale)[:, None, None] * eye, grad).T  # (3, a)
        size = np.sqrt((step * step).sum(0))
        step *= np.minimum(1.0, MAX_STEP / np.maximum(size, 1e-300))
        size = np.minimum(size, MAX_STEP)
        # The Gauss-Newton model's cost reduction for this step (>= 0).
        jstep = np.einsum("apq,qa->pa", jtj, step)
        promised = -(grad.T * step).sum(0) - 0.5 * (step * jstep).sum(0)
        trial = u[:, active] + step
        t_psi, _, t_tip, t_max = _shoot(trial, q[:, active] if q_cols else q, grid, wanted,
                                        flex, sensitivity=False)
        t_r = t_psi - target[:, active]
        t_cost = (t_r * t_r).sum(0)
        if prior is not None:
            d = trial - prior[:, active]
            t_cost = t_cost + weight**2 * (d * d).sum(0)
        old_cost = cost[active]
        better = np.isfinite(t_cost) & (t_cost < old_cost)
        its[active] += 1
        take = active[better]
        u[:, take] = trial[:, better]
        r[:, take] = t_r[:, better]
        cost[take] = t_cost[better]
        k_tip[take] = t_tip[better]
        k_max[take] = t_max[better]
        lam[take] = np.maximum(lam[take] * 0.1, 1e-16)
        # A chord step (stale J) that shrank less than REFRESH_RATIO times: refresh J.
        slow = ~fresh[take] & (size[better] * REFRESH_RATIO > last[take])
        refresh[take[slow]] = True
        last[take] = size[better]
        fresh[take] = False
        # A least-squares fit whose cost no longer moves (relative COST_RTOL) is done.
        settled = old_cost[better] - t_cost[better] <= COST_RTOL * old_cost[better]
        stalled[take[settled]] = True
        worse = active[~better]
        was_fresh = fresh[worse]
        # A rejected step at a fresh Jacobian: damp more, or stop where the model promised
        # less than the cost's rounding; at a stale one: refresh it and try again.
        lam[worse[was_fresh]] *= 10.0
        tiny = promised[~better] <= 1e-14 * old_cost[~better]
        stalled[worse[was_fresh & tiny]] = True
        refresh[worse[~was_fresh]] = True
    return u, r, jac, k_tip, k_max, its, cost


def _columns(a, idx):
    """Columns ``idx`` of a (k, n) array, or the array itself where it is one broadcast column."""
    return a if a is None or a.shape[1] == 1 else a[:, idx]


def _lm_stream(u, target, q, grid, wanted, flex, prior, weight, tol, max_iterations, limit,
               finite):
    """:func:`_lm` on a stream: solve every ``WARM_SPACING``-th sample (the anchors) from its
    cold start ``u``, then start each other sample from its anchor's solution moved by the
    first-order change of the solution with the readings (the anchor's Jacobian: one Newton
    step for free), where its readings lie within ``WARM_RADIUS`` of the anchor's; the others
    keep their cold start. A warm-started sample left with a misfit above ``limit`` is solved
    again from its cold start, and the better fit of the two is kept."""
    kernel = _kernel(u.shape[1])
    if kernel is not None and len(set(np.asarray(wanted).tolist())) == len(wanted):
        return _lm_stream_kernel(kernel, u, target, q, grid, wanted, flex, prior, weight, tol,
                                 max_iterations, limit, finite)
    n = u.shape[1]
    cold = u.copy()
    anchors = np.arange(0, n, WARM_SPACING)
    rest = np.flatnonzero(np.arange(n) % WARM_SPACING)
    a_out = _lm(u[:, anchors], target[:, anchors], _columns(q, anchors), grid, wanted, flex,
                _columns(prior, anchors), weight, tol, max_iterations)
    ua, ra, ja = a_out[0], a_out[1], a_out[2]
    # Solution sensitivity at each anchor: (J^T J + w^2 I) du = J^T dt + w^2 dprior.
    jtj = np.einsum("wpa,wqa->apq", ja, ja) + weight**2 * np.eye(3)
    owner = rest // WARM_SPACING                      # index into anchors
    dt = target[:, rest] - target[:, anchors[owner]]
    rhs = np.einsum("wpa,wa->ap", ja[:, :, owner], dt)
    if prior is not None:
        rhs += weight**2 * (prior[:, rest] - prior[:, anchors[owner]]).T
    with np.errstate(all="ignore"):
        ok = np.abs(np.linalg.det(jtj)) > 0
        du = np.full((rest.size, 3), np.nan)
        good = ok[owner]
        du[good] = _solve3(jtj[owner[good]], rhs[good])
    residual_a = np.sqrt((ra * ra).sum(0))
    near = (finite[rest] & finite[anchors[owner]] & (residual_a[owner] <= limit)
            & (np.abs(dt).max(0) <= WARM_RADIUS) & np.isfinite(du).all(1)
            & (np.sqrt((du * du).sum(1)) <= MAX_STEP))
    if q.shape[1] > 1:
        near &= (q[:, rest] == q[:, anchors[owner]]).all(0)
    start = cold[:, rest]
    start[:, near] = ua[:, owner[near]] + du[near].T
    r_out = _lm(start, target[:, rest], _columns(q, rest), grid, wanted, flex,
                _columns(prior, rest), weight, tol, max_iterations)
    out = [np.empty((3, n)), np.empty((len(wanted), n)), np.empty((len(wanted), 3, n)),
           np.empty(n), np.empty(n), np.empty(n, np.int64), np.empty(n)]
    for full, a_part, r_part in zip(out, a_out, r_out, strict=True):
        full[..., anchors] = a_part
        full[..., rest] = r_part
    return _verify_warm_starts(out, rest, near, limit, cold, target, q, grid, wanted, flex,
                               prior, weight, tol, max_iterations)


def readings(M1, M2, alpha, h, r, P1, P2):
    """The measured headings ``(psi(P1 h), psi((1 - P2) h), alpha)``, rad, each shape ``(...)``."""
    M1, M2, alpha = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (M1, M2, alpha)))
    with np.errstate(invalid="ignore"):     # inf - inf: an invalid sample, flagged later
        return (P1 * h - M1) / r, alpha - (P2 * h - M2) / r, alpha


def _check(h, r, P1, P2):
    for name, value in (("h", h), ("r", r)):
        if not (np.ndim(value) == 0 and float(value) > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")
    for name, value in (("P1", P1), ("P2", P2)):
        if not (np.ndim(value) == 0 and 0 < float(value) < 1):
            raise ValueError(f"sensor fraction {name} must lie in (0, 1), got {value!r}")
    if abs((1.0 - float(P2)) - float(P1)) < 1e-6:
        raise ValueError("the sensors' inner ends coincide (P1 + P2 = 1): only two headings "
                         "are measured, the three tip loads are undetermined")


def estimate(M1, M2, alpha, h, r, P1, P2, *, w_over_ei=None, gravity_angle=None,
             profile=None, initial=None, prior=None, prior_weight=0.0, residual_tol=None,
             steps=None, tol=TOLERANCE, max_iterations=MAX_ITERATIONS,
             max_condition=MAX_CONDITION) -> RodEstimate:
    """Tip loads (per unit stiffness) of the clamped elastica that matches the three readings.

    Parameters
    ----------
    M1, M2 : ndarray, shape (...), metres
        String-pot lengths (M1 from the base over ``P1 h``, M2 from the tip over ``P2 h``).
    alpha : ndarray, shape (...), rad
        Tip angle, positive toward the sensors.
    h, r : float, metres
        Centre-line length; sensors' offset from the centre line (+y side).
    P1, P2 : float
        Straight-length fractions of M1 and M2, in (0, 1), ``P1 + P2 != 1``.
    w_over_ei : float or ndarray (...), 1/m^3, optional
        Weight per unit length over the bending stiffness (``mass_per_length g / EI``); with
        ``gravity_angle`` (rad, direction of gravity in the base frame; pi = upright joint).
        Omitted: no distributed load.
    profile : callable, optional
        ``profile(sigma)`` -> ``EI(s) / EI_ref`` at ``sigma = s / h`` (ndarray in, ndarray out):
        a known stiffness variation along the rod (the bellows' ripple); the loads are then per
        unit ``EI_ref``. Omitted: uniform.
    initial : RodEstimate, optional
        A previous estimate of the same sample shape to start from (a stream's warm start).
    prior, prior_weight : RodEstimate or None, float
        Tikhonov regularization: minimize ``|r|^2 + prior_weight^2 |u - u_prior|^2`` over the
        dimensionless ``u = (kappa0 h, fx h^2, fy h^2)``, toward ``prior``'s loads (zero loads
        when None). 0 (the default): the exact fit.
    residual_tol : float, rad, optional
        Heading misfit above which a sample is flagged ``RESIDUAL`` (default ``tol``; raise it
        to the readings' noise when regularizing).
    steps : int, optional
        RK4 steps per rod length (default :data:`STEPS`, :data:`PROFILE_STEPS` with a
        ``profile``).
    tol : float
        Convergence: residual norm (rad) of an exact fit, or gradient norm with a prior.

    Returns
    -------
    RodEstimate
        Per-sample arrays of shape ``(...)``.
    """
    _check(h, r, P1, P2)
    h, r, P1, P2 = float(h), float(r), float(P1), float(P2)
    psi1, psi2, alpha = readings(M1, M2, alpha, h, r, P1, P2)
    shape = psi1.shape
    target = np.stack([psi1.reshape(-1), psi2.reshape(-1), alpha.reshape(-1)])
    n = target.shape[1]
    finite = np.isfinite(target).all(0)
    target = np.where(finite, target, 0.0)
    if w_over_ei is None:
        q = np.zeros((2, 1))
    else:
        if gravity_angle is None:
            raise ValueError("w_over_ei needs gravity_angle (the direction of gravity)")
        qx, qy = gravity_load(w_over_ei, gravity_angle)
        if np.ndim(qx) == 0 and np.ndim(qy) == 0:
            q = np.array([[float(qx)], [float(qy)]]) * h**3
        else:
            q = np.stack([np.broadcast_to(a, shape).reshape(-1) * h**3 for a in (qx, qy)])
    sig = np.array([P1, 1.0 - P2, 1.0])
    grid, wanted = _grid(sig, _steps(steps, profile))
    flex = _flexibility(grid, profile)

    def to_u(est):
        return np.stack([np.broadcast_to(np.asarray(a, float), shape).reshape(-1) * s
                         for a, s in ((est.kappa0, h), (est.fx, h * h), (est.fy, h * h))])

    if initial is not None:
        u = to_u(initial)
    else:
        u = _cold_start(target, sig, q)
        if profile is not None:   # the cubic gives the curvature; u[0] is the moment
            u[0] *= float(np.asarray(profile(np.array([0.0])), float).reshape(-1)[0])
    u = np.where(np.isfinite(u), u, 0.0)
    weight = float(prior_weight)
    prior_u = None
    if weight > 0.0:
        prior_u = np.zeros((3, n)) if prior is None else to_u(prior)
        prior_u = np.where(np.isfinite(prior_u), prior_u, 0.0)
    limit = tol if residual_tol is None else max(float(residual_tol), tol)
    _kernel(n)      # chosen for the whole batch, so for its parts (anchors, followers) too
    if initial is None and n >= 2 * WARM_SPACING:
        u, res, jac, k_tip, k_max, its, cost = _lm_stream(u, target, q, grid, wanted, flex,
                                                          prior_u, weight, tol,
                                                          max_iterations, limit, finite)
    else:
        u, res, jac, k_tip, k_max, its, cost = _lm(u, target, q, grid, wanted, flex, prior_u,
                                                   weight, tol, max_iterations)
    residual = np.sqrt((res * res).sum(0))
    flags = np.zeros(n, np.int64)
    # Stream warm start: a sample left with a misfit restarts from its predecessor's solution.
    for _ in range(RESTART_SWEEPS if n > 1 else 0):
        bad = np.flatnonzero((residual > limit) & finite)
        bad = bad[bad > 0]
        bad = bad[residual[bad - 1] <= limit]
        if bad.size == 0:
            break
        qb = q if q.shape[1] == 1 else q[:, bad]
        pb = None if prior_u is None else prior_u[:, bad]
        ub, rb, jb, tb, mb, ib, cb = _lm(u[:, bad - 1].copy(), target[:, bad], qb, grid,
                                         wanted, flex, pb, weight, tol, max_iterations)
        win = cb < cost[bad]
        sel = bad[win]
        u[:, sel], res[:, sel], jac[:, :, sel] = ub[:, win], rb[:, win], jb[:, :, win]
        k_tip[sel], k_max[sel], cost[sel] = tb[win], mb[win], cb[win]
        residual[sel] = np.sqrt((rb[:, win] ** 2).sum(0))
        its[bad] += ib
        flags[sel] |= RESTARTED
    flags |= np.where(residual > limit, RESIDUAL, 0)
    cond = _condition(jac)
    flags |= np.where(~(cond <= max_condition), ILL_CONDITIONED, 0)
    flags |= np.where(k_max / h * r >= 1.0, FOLD, 0)
    ok = finite & np.isfinite(u).all(0) & np.isfinite(k_tip)
    flags = np.where(ok, flags, INVALID).astype(np.int64)
    nan = np.where(ok, 0.0, np.nan)

    def out(a):
        return (np.broadcast_to(a, (n,)) + nan).reshape(shape)

    return RodEstimate(out(u[0] / h), out(u[1] / h**2), out(u[2] / h**2), out(k_tip / h),
                       out(q[0] / h**3), out(q[1] / h**3), out(residual), its.reshape(shape),
                       flags.reshape(shape))


def reading_covariance(noise_m1, noise_m2, noise_alpha, r):
    """(3, 3) covariance, rad^2, of the readings ``(psi1, psi2, alpha)`` from the sensor noise.

    ``psi1 = (P1 h - M1) / r``, ``psi2 = alpha - (P2 h - M2) / r``: psi2 and alpha share the
    IMU's noise.
    """
    a, b, c = (float(noise_m1) / r) ** 2, (float(noise_m2) / r) ** 2, float(noise_alpha) ** 2
    return np.array([[a, 0.0, 0.0], [0.0, b + c, c], [0.0, c, c]])


def smooth_readings(M1, M2, alpha, h, r, P1, P2, *, covariance, window=SMOOTHING_WINDOW,
                    gate=CHI2_GATE):
    """Readings averaged over the previous samples of a stream, where they agree with them.

    The regularization toward the previous samples: each sample's readings ``(psi1, psi2,
    alpha)`` are replaced by their mean over the ``window`` samples up to and including it
    (causal), unless the sample departs from that mean by more than the sensors' noise explains
    (``chi^2 = d^T (C (1 - 1/N))^-1 d > gate``, 3 degrees of freedom, ``C`` = ``covariance``):
    a load that changed, a step, the first samples after one. Fitting the rod to the averaged
    readings is the infinite-weight limit of a Tikhonov term toward the fits of the previous
    samples, without the loads' own (strongly correlated) noise. Samples run along the last
    axis; a window reaching before the first sample uses the samples there are.

    Returns
    -------
    (M1, M2, alpha, used) : each of the readings' shape; ``used`` (bool) marks the samples
    that took the average.
    """
    M1, M2, alpha = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (M1, M2, alpha)))
    window = int(window)
    if M1.size == 0 or window <= 1:
        return M1, M2, alpha, np.zeros(M1.shape, bool)
    stack = np.stack([M1, M2, alpha])                                 # (3, ..., n)
    finite = np.isfinite(stack).all(0)
    clean = np.where(finite, stack, 0.0)
    n = stack.shape[-1]
    total = np.cumsum(clean, axis=-1)
    count = np.cumsum(finite, axis=-1).astype(float)
    lag_total = np.zeros_like(total)
    lag_count = np.zeros_like(count)
    if n > window:
        lag_total[..., window:] = total[..., :-window]
        lag_count[..., window:] = count[..., :-window]
    number = np.maximum(count - lag_count, 1.0)
    mean = (total - lag_total) / number
    psi_now = np.stack(readings(*stack, h, r, P1, P2))
    psi_mean = np.stack(readings(*mean, h, r, P1, P2))
    d = np.moveaxis(psi_now - psi_mean, 0, -1)[..., None]             # (..., n, 3, 1)
    inverse = np.linalg.inv(np.asarray(covariance, dtype=float))
    shrink = np.maximum(1.0 - 1.0 / number, 1e-12)
    chi2 = (d[..., 0] * (d[..., 0] @ inverse)).sum(-1) / shrink
    used = finite & (number > 1) & (chi2 <= gate)
    out = np.where(used, mean, stack)
    return out[0], out[1], out[2], used


def backbone(est: RodEstimate, h, fractions, *, profile=None, steps=None):
    """Planar centre-line points of fitted rods, frame and signs of :func:`lvpcc.backbone`.

    Parameters
    ----------
    est : RodEstimate
        From :func:`estimate` (its sample shape ``(...)``).
    h : float, metres
        Centre-line length.
    fractions : ndarray, shape (F,)
        Arc-length fractions ``s / h`` of the wanted points, in [0, 1].
    profile : callable, optional
        The stiffness profile the estimate was made with (see :func:`estimate`).

    Returns
    -------
    ndarray, shape (..., F, 2), metres
        ``(x, y)``: base at the origin, ``x`` along the undeformed axis, ``y`` toward the
        sensors. NaN where the estimate is NaN.
    """
    fractions = np.asarray(fractions, dtype=float)
    if fractions.ndim != 1 or np.any(~((fractions >= 0) & (fractions <= 1))):
        raise ValueError(f"fractions must have shape (F,) in [0, 1], got {fractions!r}")
    h = float(h)
    k0 = np.asarray(est.kappa0, dtype=float)
    shape = k0.shape
    u = np.stack([k0.reshape(-1) * h, np.asarray(est.fx, float).reshape(-1) * h * h,
                  np.asarray(est.fy, float).reshape(-1) * h * h])
    qx = np.broadcast_to(np.asarray(est.qx, float), shape).reshape(-1) * h**3
    qy = np.broadcast_to(np.asarray(est.qy, float), shape).reshape(-1) * h**3
    n = u.shape[1]
    grid, wanted = _grid(fractions, _steps(steps, profile))
    flex = _flexibility(grid, profile)
    out = np.empty((fractions.size, 2, n))
    kernel = _kernel(n)
    if kernel is not None:
        u, q = _f64(u), _f64(np.stack([qx, qy]))
        flex = np.empty((3, 0)) if flex is None else _f64(flex)
        grid, wanted = _f64(grid), np.asarray(wanted, np.int64)
        _run_blocks(lambda lo, hi: kernel.backbone(lo, hi, u, q, grid, wanted, flex, out), n)
        return (np.moveaxis(out, -1, 0) * h).reshape(shape + (fractions.size, 2))
    out[wanted == 0] = 0.0
    for lo in range(0, n, CHUNK):     # cache-sized blocks of samples
        hi = min(n, lo + CHUNK)
        y = np.zeros((4, hi - lo))       # psi, k, x, y
        y[1] = u[0, lo:hi]
        fx, fy, qxc, qyc = u[1, lo:hi], u[2, lo:hi], qx[lo:hi], qy[lo:hi]

        def rhs(sig, y, f, fx=fx, fy=fy, qx=qxc, qy=qyc):
            cos, sin = _cos_sin(y[0])
            rest = 1.0 - sig
            d = np.empty_like(y)
            d[0] = y[1] if f == 1.0 else f * y[1]
            d[1] = (fx + qx * rest) * sin - (fy + qy * rest) * cos
            d[2] = cos
            d[3] = sin
            return d

        for i in range(len(grid) - 1):
            a, b = grid[i], grid[i + 1]
            fa, fm, fb = (1.0, 1.0, 1.0) if flex is None else flex[:, i]
            _rk4_step(rhs, a, b, y, fa, fm, fb)
            hit = wanted == i + 1
            if hit.any():
                out[hit, :, lo:hi] = y[2:4]
    return (np.moveaxis(out, -1, 0) * h).reshape(shape + (fractions.size, 2))
