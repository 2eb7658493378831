"""Physics of the simulated ``lvpcc-joint`` (seed 000): a loaded planar soft joint.

The joint is a planar, inextensible **Kirchhoff rod** of length ``h`` clamped at the base (heading
0 along +x), loaded at the tip by the winch cable's force ``F`` and a moment ``M`` (the moment the
experimenter applies at the top plate). With ``psi(s)`` the heading and ``m(s)`` the bending
moment at arc length ``s``::

    psi'(s) = m(s) / EI(s)                 m'(s) = F_x sin psi - F_y cos psi
    psi(0) = 0                             m(h) = M

(``m(s) = M + (p(h) - p(s)) x F``: the moment of the tip loads about the point ``p(s)``). A tip
force alone gives a curvature falling from the base to zero at the tip, a moment alone a circular
arc, and a moment against the force an S-shape: loaded shapes that are clearly not constant
curvature. :func:`solve_rod` solves this boundary value problem for many load cases at once by
shooting on the base moment ``m(0)``: a classical fourth-order Runge-Kutta integration over a
fixed grid (breakpoints at every marker and sensor end) with the variational equations alongside,
and Newton's method, all vectorized over the load cases. The bending stiffness grows with the
bellows pressure and ripples along the joint with its bellows (softer convolutions, stiffer
rings)::

    EI(s) = EI0 (1 + p / p_stiffen) (1 + ripple cos(2 pi n_bellows s / h))

so no estimator's shape family holds exactly.

Actuators (the rig's ``[[actuators]]``, in wire order): ``s<e_bellows>,<e_winch>,<e_hand>`` sets
*efforts* (this board's meaning of ``s``): the bellows pressure ``e max_pressure_pa`` (0 <= e),
the winch cable's tension ``e max_tension_n`` (0 <= e: a cable cannot push) pulling the tip along
the fixed pulley direction ``direction_rad``, and the tip moment ``e max_moment_nm`` (e in
[-1, 1]). Each load moves linearly from its present value to the new one over the actuator's
``ramp_s``, then holds exactly, so a held configuration is solved once and cached. Stop-all and
the watchdog release the winch and the moment (the bellows keep their pressure). ``t``, ``a``
and ``c`` are not supported by this board (``E1``).

Sensors: the string potentiometers measure the offset curves at ``r`` on the +y side, exactly
``M1 = P1 h - r psi(P1 h)`` and ``M2 = P2 h - r (alpha - psi((1 - P2) h))`` for any shape
without folds (``r |kappa| < 1``), with Gaussian noise of the channel's ``noise`` (0.5 mm) and the
string-pot conversion's ADC quantization; the tip IMU reports ``alpha = psi(h)`` with its noise
(1 deg). ``noise=0`` in the device URL gives exact sensors (wire rounding only, 0.1 um). Ground
truth: every ``[[truth]]`` channel named ``<point>_x`` / ``<point>_y`` with a ``position_m`` is the
centre line's position at that arc length (the ten mocap markers), exact.

Not modelled: the string pots' 2.2 N spring, gravity, bellows inflation dynamics beyond the ramp,
contact with the backstop (the deflection stays in the plane by construction).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from softlab.device.sim.board import Plant, WireChannel
from softlab.errors import RigError
from softlab.rigs import Rig

ROD_STEP_M = 0.0025        # largest integration step of the rod (RK4): error < 1e-9 m here
NEWTON_TOL_NM = 1e-12      # |m(h) - M| at convergence
NEWTON_ITERATIONS = 30
CONTINUATION_STEPS = 8     # load steps for cases plain Newton does not converge on
CACHE_SIZE = 4096          # solved load states kept
WIRE_FORMAT = "%.7f"       # 0.1 um, 0.1 urad on the wire


class RodSolution(NamedTuple):
    """Shapes of :func:`solve_rod`; arrays of shape ``(..., G)`` over the grid ``s``.

    s : ndarray (G,), metres      the grid
    heading : (..., G), rad       psi(s), from +x toward +y
    x, y : (..., G), metres       centre-line position, base at the origin
    moment : (..., G), N m        bending moment m(s)
    """

    s: np.ndarray
    heading: np.ndarray
    x: np.ndarray
    y: np.ndarray
    moment: np.ndarray


def rod_grid(length: float, points=(), max_step: float = ROD_STEP_M) -> np.ndarray:
    """An integration grid over ``[0, length]`` with a node at every one of ``points``.

    Each interval between consecutive breakpoints is split into equal steps of at most
    ``max_step``. Returns ndarray (G,), metres, starting at 0 and ending at ``length``.
    """
    breaks = np.unique(np.concatenate([[0.0, float(length)], np.asarray(points, dtype=float)]))
    if breaks[0] < 0 or breaks[-1] > length:
        raise ValueError(f"grid points must lie in [0, {length}]")
    nodes = [breaks[:1]]
    for a, b in zip(breaks[:-1], breaks[1:], strict=True):
        steps = max(1, math.ceil((b - a) / max_step - 1e-9))
        nodes.append(a + (b - a) * np.arange(1, steps + 1) / steps)
    out = np.concatenate(nodes)
    out[-1] = length
    return out


def _flexibility(s, length, ripple, ripple_count, profile=None):
    """1 / (EI(s) / EI0) at arc lengths ``s``."""
    s = np.asarray(s, dtype=float)
    relative = np.ones_like(s) if profile is None else np.asarray(profile(s), dtype=float)
    if ripple:
        relative = relative * (1.0 + ripple * np.cos(2.0 * np.pi * ripple_count * s / length))
    return 1.0 / relative


def _shoot(base_moment, force_x, force_y, stiffness, grid, flex, sensitivity=True):
    """RK4 over the grid from psi(0) = 0, m(0) = base_moment (all arrays (K,)).

    ``flex`` is (start, middle, end) of each step's 1 / relative stiffness, (G - 1,) each
    (one-sided at the ends, so a stiffness jump on a node is integrated exactly). Returns psi(h),
    m(h), dm(h)/dm(0) (the last None without ``sensitivity``).
    """
    flex_lo, flex_mid, flex_hi = flex
    psi = np.zeros_like(base_moment)
    m = base_moment.copy()
    dpsi = np.zeros_like(base_moment)
    dm = np.ones_like(base_moment)
    inv_ei = 1.0 / stiffness

    def rhs(psi, m, dpsi, dm, f):
        sin, cos = np.sin(psi), np.cos(psi)
        g = f * inv_ei
        d_psi = m * g
        d_m = force_x * sin - force_y * cos
        if not sensitivity:
            return d_psi, d_m, None, None
        return d_psi, d_m, dm * g, (force_x * cos + force_y * sin) * dpsi

    for i in range(len(grid) - 1):
        d = grid[i + 1] - grid[i]
        half = 0.5 * d
        k1 = rhs(psi, m, dpsi, dm, flex_lo[i])
        if sensitivity:
            k2 = rhs(psi + half * k1[0], m + half * k1[1], dpsi + half * k1[2],
                     dm + half * k1[3], flex_mid[i])
            k3 = rhs(psi + half * k2[0], m + half * k2[1], dpsi + half * k2[2],
                     dm + half * k2[3], flex_mid[i])
            k4 = rhs(psi + d * k3[0], m + d * k3[1], dpsi + d * k3[2], dm + d * k3[3],
                     flex_hi[i])
            dpsi = dpsi + d / 6.0 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
            dm = dm + d / 6.0 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
        else:
            k2 = rhs(psi + half * k1[0], m + half * k1[1], None, None, flex_mid[i])
            k3 = rhs(psi + half * k2[0], m + half * k2[1], None, None, flex_mid[i])
            k4 = rhs(psi + d * k3[0], m + d * k3[1], None, None, flex_hi[i])
        psi = psi + d / 6.0 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
        m = m + d / 6.0 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
    return psi, m, (dm if sensitivity else None)


def _newton(base_moment, force_x, force_y, moment, stiffness, grid, flex):
    """Newton on m(0); returns (base_moment, converged mask)."""
    converged = np.zeros(base_moment.shape, bool)
    for _ in range(NEWTON_ITERATIONS):
        _, m_tip, dm_tip = _shoot(base_moment, force_x, force_y, stiffness, grid, flex)
        residual = m_tip - moment
        converged = np.abs(residual) <= NEWTON_TOL_NM * np.maximum(1.0, np.abs(moment))
        if converged.all():
            break
        step = np.zeros_like(residual)
        np.divide(residual, dm_tip, out=step, where=dm_tip != 0)
        # A damped step: never more than the scale of the loads (keeps far guesses sane).
        limit = 0.5 * (np.abs(moment) + np.hypot(force_x, force_y) * grid[-1]) + 1e-3
        base_moment = np.where(converged, base_moment,
                               base_moment - np.clip(step, -limit, limit))
    return base_moment, converged & np.isfinite(base_moment)


def solve_rod(force_x, force_y, moment, stiffness, length, grid=None, *, ripple=0.0,
              ripple_count=4.0, profile=None) -> RodSolution:
    """Static planar Kirchhoff rod, clamped at the base, loaded by a tip force and moment.

    Parameters
    ----------
    force_x, force_y : ndarray, shape (...), N
        Tip force in the base frame (x along the undeformed rod, y lateral).
    moment : ndarray, shape (...), N m
        Tip moment, positive counter-clockwise (bends toward +y).
    stiffness : ndarray, shape (...), N m^2
        Bending stiffness EI0 (before the ripple).
    length : float, metres
        Rod length h.
    grid : ndarray (G,), metres, optional
        Integration grid from 0 to ``length`` (see :func:`rod_grid`); by default steps of
        ``ROD_STEP_M``. Outputs are given at its nodes.
    ripple : float
        Relative stiffness ripple: ``EI(s) = EI0 (1 + ripple cos(2 pi ripple_count s / h))``.
    ripple_count : float
        Ripple periods over the length (the bellows).
    profile : callable, optional
        ``profile(s)`` -> relative stiffness along the rod (ndarray (G,) from (G,)), multiplying
        ``EI0`` (and the ripple): e.g. a joint stiffer over its base half. Put the profile's
        jumps on grid nodes.

    Returns
    -------
    RodSolution
        heading, x, y, moment with shape ``(..., G)``.

    Raises
    ------
    RuntimeError
        If the shooting does not converge for a load case (a load past buckling).
    """
    force_x, force_y, moment, stiffness = np.broadcast_arrays(
        *(np.asarray(a, dtype=float) for a in (force_x, force_y, moment, stiffness)))
    shape = force_x.shape
    fx, fy, mt, ei = (a.reshape(-1) for a in (force_x, force_y, moment, stiffness))
    if np.any(~(ei > 0)):
        raise ValueError("the bending stiffness must be positive")
    grid = rod_grid(length) if grid is None else np.asarray(grid, dtype=float)
    eps = 1e-12 * length
    flex = tuple(_flexibility(at, length, ripple, ripple_count, profile) for at in
                 (grid[:-1] + eps, 0.5 * (grid[1:] + grid[:-1]), grid[1:] - eps))
    # Small-deflection guess: m(0) = M + F_y h.
    base = mt + fy * length
    base, ok = _newton(base, fx, fy, mt, ei, grid, flex)
    if not ok.all():
        # Continuation in the load for the hard cases: from straight, in CONTINUATION_STEPS.
        bad = ~ok
        b = np.zeros(int(bad.sum()))
        for k in range(1, CONTINUATION_STEPS + 1):
            lam = k / CONTINUATION_STEPS
            b, good = _newton(b, lam * fx[bad], lam * fy[bad], lam * mt[bad], ei[bad], grid,
                              flex)
        if not good.all():
            raise RuntimeError("the rod's shooting did not converge (a load past buckling?)")
        base[bad] = b
    # Final pass: heading, moment and position on the grid.
    count = len(grid)
    heading = np.zeros((count, fx.size))
    bending = np.zeros((count, fx.size))
    x = np.zeros((count, fx.size))
    y = np.zeros((count, fx.size))
    psi = np.zeros(fx.size)
    m = base.copy()
    px = np.zeros(fx.size)
    py = np.zeros(fx.size)
    bending[0] = m
    inv_ei = 1.0 / ei
    for i in range(count - 1):
        d = grid[i + 1] - grid[i]
        half = 0.5 * d
        fa, fm, fb = flex[0][i] * inv_ei, flex[1][i] * inv_ei, flex[2][i] * inv_ei
        s1, c1 = np.sin(psi), np.cos(psi)
        a_psi, a_m = m * fa, fx * s1 - fy * c1
        p2, m2 = psi + half * a_psi, m + half * a_m
        s2, c2 = np.sin(p2), np.cos(p2)
        b_psi, b_m = m2 * fm, fx * s2 - fy * c2
        p3, m3 = psi + half * b_psi, m + half * b_m
        s3, c3 = np.sin(p3), np.cos(p3)
        c_psi, c_m = m3 * fm, fx * s3 - fy * c3
        p4, m4 = psi + d * c_psi, m + d * c_m
        s4, c4 = np.sin(p4), np.cos(p4)
        d_psi, d_m = m4 * fb, fx * s4 - fy * c4
        px = px + d / 6.0 * (c1 + 2.0 * (c2 + c3) + c4)
        py = py + d / 6.0 * (s1 + 2.0 * (s2 + s3) + s4)
        psi = psi + d / 6.0 * (a_psi + 2.0 * (b_psi + c_psi) + d_psi)
        m = m + d / 6.0 * (a_m + 2.0 * (b_m + c_m) + d_m)
        heading[i + 1], bending[i + 1], x[i + 1], y[i + 1] = psi, m, px, py

    def out(a):
        return np.moveaxis(a, 0, -1).reshape(shape + (count,))

    return RodSolution(grid, out(heading), out(x), out(y), out(bending))


class LVPCCJoint(Plant):
    """The loaded bellows joint of seed 000 with two string pots, a tip IMU and mocap markers."""

    firmware = "sim-lvpcc-joint-1.0.0"

    def __init__(self, rig: Rig, rng: np.random.Generator, noise: float = 1.0):
        super().__init__(rig, rng, noise)
        g = rig.geometry
        name = rig.name

        def geo(key):
            return float(rig.geometry_value(key))

        self.length = geo("length_m")
        self.offset = geo("sensor_offset_m")
        self.fraction1 = geo("sensor1_fraction_ratio")
        self.fraction2 = geo("sensor2_fraction_ratio")
        self.end1 = self.fraction1 * self.length           # inner end of M1, from the base
        self.end2 = (1.0 - self.fraction2) * self.length   # inner end of M2
        self.stiffness0 = geo("unit_bend_moment_nm") * self.length   # EI0 = M(1 rad) h
        self.stiffen_pa = geo("stiffening_pressure_pa")
        self.ripple = float(g.get("stiffness_ripple_ratio", 0.0))
        self.ripple_count = float(g.get("bellows_count", 4.0))
        # Sensors: two length channels (at the base and at the tip) and the tip angle.
        lengths = [c for c in rig.channels if c.kind == "length"]
        angles = [c for c in rig.channels if c.kind == "angle"]
        if len(lengths) != 2 or len(angles) != 1 or len(rig.channels) != 3:
            raise RigError(f"rig '{name}': the lvpcc-joint simulator needs two length channels "
                           "and one angle channel")
        self.base_sensor = next((c for c in lengths if (c.position_m or 0.0) == 0.0), None)
        self.tip_sensor = next((c for c in lengths if c is not self.base_sensor), None)
        if self.base_sensor is None or self.tip_sensor is None:
            raise RigError(f"rig '{name}': one length channel must sit at position_m = 0 (M1)")
        self.sensor_noise = {c.name: float(c.noise or 0.0) for c in rig.channels}
        # Truth: <point>_x / <point>_y at arc positions.
        self.truth_points = []
        for c in rig.truth:
            if c.position_m is None or not c.name.endswith(("_x", "_y")):
                raise RigError(f"rig '{name}': truth channel '{c.name}' must be <point>_x or "
                               "<point>_y with a position_m")
            self.truth_points.append((c.name, float(c.position_m), c.name.endswith("_y")))
        points = [p for _, p, _ in self.truth_points]
        self.grid = rod_grid(self.length, [*points, self.end1, self.end2])
        self._node = {float(v): int(np.argmin(np.abs(self.grid - v)))
                      for v in (*points, self.end1, self.end2, self.length)}
        # Actuators: pressure -> stiffness, cable-motor -> tip force, other -> tip moment.
        kinds = [a.kind for a in rig.actuators]
        if sorted(kinds) != ["cable-motor", "other", "pressure"]:
            raise RigError(f"rig '{name}': the lvpcc-joint simulator needs one pressure, one "
                           f"cable-motor and one 'other' (tip moment) actuator, got {kinds}")
        self.order = kinds
        acts = {a.kind: a for a in rig.actuators}
        self.max_pressure = float(acts["pressure"].parameter("max_pressure_pa"))
        self.max_tension = float(acts["cable-motor"].parameter("max_tension_n"))
        self.pull_direction = float(acts["cable-motor"].parameter("direction_rad"))
        self.max_moment = float(acts["other"].parameter("max_moment_nm"))
        self.ramp = np.array([float(a.parameter("ramp_s")) for a in rig.actuators])
        self.allow_negative = np.array([k == "other" for k in kinds])
        # Load state: efforts ramp from `start` (at t_command) to `target`.
        n = len(kinds)
        self.start = np.zeros(n)
        self.target = np.zeros(n)
        self.t_command = np.zeros(n)
        self._cache: dict[bytes, np.ndarray] = {}
        self.solves = 0   # rod solves done (for tests and benchmarks)
        names = [*rig.channel_names, *rig.truth_names]
        self._channels = tuple(WireChannel(n_, rig.channel(n_).unit, WIRE_FORMAT)
                               for n_ in names)
        self._conversions = {c.name: c.conversion for c in rig.channels}


    # --- loads ------------------------------------------------------------------------------
    def efforts_at(self, times: np.ndarray) -> np.ndarray:
        """Effort of each actuator at each time, shape (n, A)."""
        times = np.asarray(times, dtype=float)[:, None]
        ramp = np.where(self.ramp > 0, self.ramp, 1.0)
        progress = np.clip((times - self.t_command) / ramp, 0.0, 1.0)
        progress = np.where(self.ramp > 0, progress, 1.0)
        return self.start + (self.target - self.start) * progress

    def loads(self, efforts: np.ndarray):
        """(force_x, force_y, moment, EI0) of efforts (n, A): N, N, N m, N m^2."""
        e = dict(zip(self.order, np.moveaxis(np.asarray(efforts, dtype=float), -1, 0),
                     strict=True))
        pressure = e["pressure"] * self.max_pressure
        tension = e["cable-motor"] * self.max_tension
        stiffness = self.stiffness0 * (1.0 + pressure / self.stiffen_pa)
        return (tension * math.cos(self.pull_direction), tension * math.sin(self.pull_direction),
                e["other"] * self.max_moment, stiffness)

    def _set(self, efforts) -> None:
        now = self.t
        current = self.efforts_at(np.array([now]))[0]
        self.start = current
        self.target = np.asarray(efforts, dtype=float)
        self.t_command = np.full(len(efforts), now)

    def speeds(self, values):
        if len(values) != len(self.order):
            return 2
        values = np.asarray(values, dtype=float)
        if np.any((values < 0) & ~self.allow_negative):
            return 3  # a cable cannot push, a pressure is not negative
        self._set(values)
        return None

    def stop(self) -> None:
        """Release the winch and the moment; the bellows keep their pressure."""
        current = self.efforts_at(np.array([self.t]))[0]
        self._set(np.where(np.array(self.order) == "pressure", current, 0.0))

    @property
    def moving(self) -> bool:
        held = np.array(self.order) != "pressure"
        busy = self.t < float(np.max(self.t_command + self.ramp))
        return bool(np.any(self.target[held] != 0)) or busy

    # --- shape ------------------------------------------------------------------------------
    def shape_values(self, efforts: np.ndarray) -> np.ndarray:
        """Exact [psi(end1), psi(end2), alpha, truth...] for efforts (n, A), shape (n, 3 + T).

        Solved states are cached (a held configuration is solved once).
        """
        efforts = np.ascontiguousarray(efforts, dtype=float)
        unique, inverse = np.unique(efforts, axis=0, return_inverse=True)
        keys = [row.tobytes() for row in unique]
        missing = [i for i, k in enumerate(keys) if k not in self._cache]
        if missing:
            fx, fy, mt, ei = self.loads(unique[missing])
            sol = solve_rod(fx, fy, mt, ei, self.length, self.grid, ripple=self.ripple,
                            ripple_count=self.ripple_count)
            self.solves += len(missing)
            node = self._node
            columns = [sol.heading[:, node[self.end1]], sol.heading[:, node[self.end2]],
                       sol.heading[:, node[self.length]]]
            for _, position, is_y in self.truth_points:
                columns.append((sol.y if is_y else sol.x)[:, node[position]])
            values = np.column_stack(columns)
            if len(self._cache) + len(missing) > CACHE_SIZE:
                self._cache.clear()
            for j, i in enumerate(missing):
                self._cache[keys[i]] = values[j]
        table = np.array([self._cache[k] for k in keys])
        return table[inverse.reshape(-1)]

    def advance(self, t: float) -> None:
        self.t = max(self.t, t)  # the state is a closed-form function of time

    def outputs(self, times: np.ndarray) -> np.ndarray:
        times = np.asarray(times, dtype=float)
        exact = self.shape_values(self.efforts_at(times))
        self.t = max(self.t, float(times[-1]))
        psi1, psi2, alpha = exact[:, 0], exact[:, 1], exact[:, 2]
        r, h = self.offset, self.length
        readings = {
            self.base_sensor.name: self.fraction1 * h - r * psi1,
            self.tip_sensor.name: self.fraction2 * h - r * (alpha - psi2),
        }
        angle_name = next(c.name for c in self.rig.channels if c.kind == "angle")
        readings[angle_name] = alpha
        columns = []
        for c in self.rig.channels:
            value = readings[c.name]
            if self.noise and self.sensor_noise[c.name]:
                value = value + self.rng.normal(0.0, self.sensor_noise[c.name] * self.noise,
                                                value.shape)
            columns.append(_quantize(value, self._conversions[c.name]) if self.noise else value)
        return np.column_stack([*columns, exact[:, 3:]])


def _quantize(value: np.ndarray, conversion) -> np.ndarray:
    """A string pot's length through its voltage and ADC (when the conversion has one)."""
    if not conversion or conversion.get("type") != "string-pot" or not conversion.get("adc_bits"):
        return value
    full = 2 ** conversion["adc_bits"] - 1
    supply, gain = conversion["v_supply_v"], conversion["sensitivity_v_per_m"]
    offset = conversion.get("v_offset_v", 0.0)
    counts = np.clip(np.round((offset + gain * value) / supply * full), 0, full)
    return (counts * supply / full - offset) / gain


__all__ = ["LVPCCJoint", "RodSolution", "rod_grid", "solve_rod"]
