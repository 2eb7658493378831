"""Physics of the simulated ``growing-robot`` (the growing-robot paper): an inflated beam steered by
one cable.

The plant is independent of the model it is used to test (``softlab.models.continuous``, the
paper's order-n curvature): the body is a planar inflated-beam elastica, solved on its own.

Chain, vectorized over the samples of a batch (every motor state is a closed-form function of the
time since the last command):

1. **Motors** (steering and length). Speed mode (``s``): ``dω/dt = (u ω_max − ω)/τ``, exact.
   Target mode (``t``, integer counters): the board's position loop
   ``ω = clip(k (target − θ), ±ω_max)``, exact (a saturated run, then an exponential approach).
   Each motor stops at its mechanical limits: the steering motor at the rig's ``motor_angle_rad``
   limits, the length motor where the body reaches the ``length_m`` limits. Counters:
   ``floor(θ counts_per_rev / 2π) + offset``.
2. **Length.** The tail reel pays out ``spool_radius θ_length``; the body grows by
   ``growth_per_payout_ratio`` of it: ``L0 = length_at_zero_count_m + growth spool θ_length``,
   with the unit's own ``length_at_zero_count_m`` (within ``unit_length_error_m`` of the rig
   file's, drawn from ``unit``; the estimators read the rig file's).
3. **Body** (:func:`solve_body`). A planar Kirchhoff rod of length ``L0`` lying on the bench,
   clamped at the base, with one cable in a pocket at ``r`` from the centre line, clamped at the
   tip. A cable parallel to the centre line puts a moment ``T(s) r`` on every cross-section and
   compresses the body by ``T`` (Rucker & Webster 2011, straight routing); the pocket's friction
   lowers the tension toward the tip as the cable wraps (capstan, ``T(s) = T e^{−μ θ(s)}``). The
   bench resists the sliding body with Coulomb friction ``q`` per metre, opposite each point's
   motion (sections where the cable's moment cannot overcome it stick: no curvature). The
   bending stiffness of the thin-walled inflated tube is ``EI = (E t) π r³`` (``E t`` the
   effective, wrinkled membrane stiffness), higher near the base where the everted wall is
   doubled over the base ring: ``EI (1 + a e^{−s/λ})``. Axially the pressurised body is a spring:
   ``L = L0 (1 − T / EA)``. The bench friction's moment grows as ``q (L − s)² / 2``, so a short
   body bends almost uniformly and a long one tip-heavy: the best order of the growing-robot paper's
   model changes with the length (Table I), and the body shortens as it steers (Fig. 3).
   Solved by continuation in the tension (each step warm-started, friction directions from the
   previous step's motion, relaxed fixed-point iterations), once per rig into a table over
   ``(L0, T)`` that the samples interpolate. Released, the friction turns round (each section
   sticks until the cable's moment falls below ``EI kappa - M_f``, then slides back): release
   branches from every ``TURN_EVERY``-th tension are part of the table, and the tracker follows
   the one from the last turn (pull/release hysteresis, a residual bend at slack; a re-pull
   reloads toward the pulled branch: :meth:`GrowingRobot.pose`).
4. **Cable.** The motor pulls ``spool θ_steering`` of cable (a slack cable, below zero, does not
   pull); the cable's path shortens by ``r θ_tip`` (bending) plus ``L0 − L`` (the body's
   compression), which fixes the tension.
5. **Tracker** ("Optitrack at 120 Hz", sec. IV-A): the truth channels report the pose of the
   latest tracker frame (``geometry.truth_rate_hz``) at or before each sample, with each truth
   channel's ``noise`` (rms) drawn once per frame. ``noise=0`` gives exact frames.

The encoder channels carry no noise beyond their quantization (one count).
"""

from __future__ import annotations

import math
from dataclasses import astuple, dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np

from softlab.device.sim import tables
from softlab.device.sim.board import Plant, WireChannel
from softlab.errors import RigError
from softlab.rigs import Rig

TARGET_GAIN_PER_S = 8.0        # position loop gain of the ``t`` command (1/s)
TARGET_DEADBAND_RAD = 1e-3
BODY_NODES = 80                # cross-sections of the body solve
TENSION_STEPS = 120            # continuation steps from a slack cable to the largest tension
LENGTH_STEP_M = 0.02           # the table's spacing in L0
RELAX = 0.8                    # fixed-point relaxation
ITERATIONS = 40                # at most, per continuation step (stops at 1e-7 / m)
TURN_EVERY = 20                # release branches from every 20th tension of the pulled one
RELEASE_STEPS = 30             # continuation steps of a release, to a slack cable
TABLE_FORMAT = 2               # the body table file's layout (the key also hashes the above)
TABLE_PATH = Path(__file__).with_name("growing_robot_table.npz")  # the built-in rig's, shipped


@dataclass(frozen=True)
class BodyParameters:
    """The body's physics (SI), from the rig's geometry (docs/simulators.md)."""

    cable_offset: float        # r, m
    stiffness: float           # EI, N m^2
    base_stiffening: float     # a
    base_length: float         # lambda, m
    bench_friction: float      # q, N/m
    pocket_friction: float     # mu
    axial_stiffness: float     # EA, N
    max_tension: float         # N, the table's range


def solve_body(length0, tension, body: BodyParameters, nodes: int = BODY_NODES, start=None,
               states: bool = False):
    """Planar elastica of the steered body by continuation in the cable tension.

    length0 : ndarray, shape (m,), m     straight lengths
    tension : ndarray, shape (k,), N     increasing from 0 (the cable pulled, ``start`` None),
              or (m, k), one path per row, decreasing from ``start``'s (the cable released)
    start   : kappa (m, nodes), 1/m: a pulled state (``states=True``) to release from
    states  : also return each step's curvature (m, k, nodes)
    returns : tip (m, k, 3) as (x, y, theta) in m, m, rad; length (m, k), m [; curvature]

    Pulled, the bench's friction opposes each section's motion over the last step (the body
    bends). Released, each section sticks until the cable's moment less the stiffness's
    falls below the friction's, then slides back with the friction the other way round
    (sideways toward the straight body): ``EI kappa = min(EI kappa_held, T r e^{-mu theta} +
    M_f)``, the release branch of the pull/release hysteresis (``M_f`` the moment of the
    bench friction on the body beyond the section).
    """
    length0 = np.asarray(length0, dtype=float)
    m, u = len(length0), (np.arange(nodes) + 0.5) / nodes
    tension = np.broadcast_to(np.asarray(tension, dtype=float), (m, np.shape(tension)[-1]))
    steps = tension.shape[1]
    tips = np.zeros((m, steps, 3))
    lengths = np.zeros((m, steps))
    saved = np.zeros((m, steps, nodes)) if states else None
    release = start is not None
    kappa = np.zeros((m, nodes)) if start is None else np.array(start, dtype=float)
    prev = None

    def distal(a):  # integral from each node's midpoint to the tip
        return np.cumsum(a[:, ::-1], axis=1)[:, ::-1] - 0.5 * a

    direction = None  # each section's direction of motion over the last step
    for k in range(steps):
        t = tension[:, k:k + 1]
        length = length0 * (1.0 - t[:, 0] / body.axial_stiffness)
        ds = (length / nodes)[:, None]
        s = u[None, :] * length[:, None]
        stiffness = body.stiffness * (1.0 + body.base_stiffening * np.exp(-s / body.base_length))
        held = kappa.copy()
        for _ in range(ITERATIONS):
            theta, x, y = _integrate(kappa, ds)
            if release:
                ux, uy = np.sin(theta), -np.cos(theta)    # sliding back, sideways
            elif direction is None:
                ux, uy = -np.sin(theta), np.cos(theta)    # before any motion: sideways
            else:
                ux, uy = direction
            fx, fy = -body.bench_friction * ux * ds, -body.bench_friction * uy * ds
            # moment about each section of the friction beyond it: int (p(σ) − p(s)) × f dσ
            friction = distal(x * fy - y * fx) - (x * distal(fy) - y * distal(fx))
            cable = t * body.cable_offset * np.exp(-body.pocket_friction * theta)
            new = np.maximum(cable + friction, 0.0) / stiffness
            if release:
                new = np.minimum(held, new)
            change = float(np.max(np.abs(new - kappa)))
            kappa = (1.0 - RELAX) * kappa + RELAX * new
            if change < 1e-7:
                break
        theta, x, y = _integrate(kappa, ds)
        if prev is not None and not release:
            # motion of the bent shape; the axial compression crumples the wall in place
            # rather than sliding it (assumed), so it is left out: shapes compared per unit length
            dx, dy = x / length[:, None] - prev[0], y / length[:, None] - prev[1]
            norm = np.hypot(dx, dy)
            moved = norm > 1e-12
            safe = np.where(moved, norm, 1.0)
            old = direction if direction is not None else (-np.sin(theta), np.cos(theta))
            direction = (np.where(moved, dx / safe, old[0]), np.where(moved, dy / safe, old[1]))
        end = theta[:, -1] + 0.5 * kappa[:, -1] * ds[:, 0]
        tips[:, k] = np.column_stack([x[:, -1] + 0.5 * ds[:, 0] * np.cos(end),
                                      y[:, -1] + 0.5 * ds[:, 0] * np.sin(end), end])
        lengths[:, k] = length
        prev = (x / length[:, None], y / length[:, None])
        if saved is not None:
            saved[:, k] = kappa
    if saved is not None:
        return tips, lengths, saved
    return tips, lengths


def _integrate(kappa, ds):
    """Heading and position at the section midpoints of curvatures (m, N), steps ds (m, 1)."""
    theta = np.cumsum(kappa * ds, axis=1) - 0.5 * kappa * ds
    c, s = np.cos(theta) * ds, np.sin(theta) * ds
    return theta, np.cumsum(c, axis=1) - 0.5 * c, np.cumsum(s, axis=1) - 0.5 * s


def body_table_key(body: BodyParameters, low: float, high: float) -> str:
    """The body table's key: a hash of exactly :func:`_body_table`'s inputs (bit for bit), the
    solver's constants and :data:`TABLE_FORMAT`."""
    return tables.table_key("growing-robot", TABLE_FORMAT, (*astuple(body), low, high),
                            (BODY_NODES, TENSION_STEPS, LENGTH_STEP_M, RELAX, ITERATIONS,
                             TURN_EVERY, RELEASE_STEPS))


def compute_body_table(body: BodyParameters, low: float, high: float) -> dict[str, np.ndarray]:
    """The body table's arrays (about 2 s): L0 grid, tension grid, tips (m, k, 3), cable pulled
    (m, k) over the rig's lengths, pulled from a straight body; and the release branches: from
    every ``TURN_EVERY``-th tension of the pulled branch (``turns``, indices into the tension
    grid), the cable released to slack in ``RELEASE_STEPS``, ``release_tips`` (m, r, j, 3) and
    ``release_pulled`` (m, r, j)."""
    count = int(math.ceil((high - low) / LENGTH_STEP_M)) + 1
    grid = np.linspace(low, high, count)
    tension = np.linspace(0.0, body.max_tension, TENSION_STEPS + 1)
    tips, lengths, kappa = solve_body(grid, tension, body, states=True)
    pulled = body.cable_offset * tips[..., 2] + (grid[:, None] - lengths)
    turns = np.arange(0, TENSION_STEPS + 1, TURN_EVERY)
    rows = np.repeat(np.arange(count), len(turns))            # (L0, turn) pairs, one batch
    at = np.tile(turns, count)
    path = tension[at][:, None] * np.linspace(1.0, 0.0, RELEASE_STEPS + 1)[None, :]
    back, back_lengths = solve_body(grid[rows], path, body, start=kappa[rows, at])
    release_pulled = body.cable_offset * back[..., 2] + (grid[rows][:, None] - back_lengths)
    shape = (count, len(turns), RELEASE_STEPS + 1)
    return {"key": np.array(body_table_key(body, low, high)), "grid": grid, "tension": tension,
            "tips": tips, "pulled": pulled, "turns": turns,
            "release_tips": back.reshape(*shape, 3), "release_pulled": release_pulled.reshape(
                shape)}


class BodyTable(NamedTuple):
    """The body's table (:func:`compute_body_table`'s arrays)."""

    grid: np.ndarray
    tension: np.ndarray
    tips: np.ndarray
    pulled: np.ndarray
    turns: np.ndarray
    release_tips: np.ndarray
    release_pulled: np.ndarray


@lru_cache(maxsize=8)
def _body_table(body: BodyParameters, low: float, high: float):
    """(L0 grid, tension grid, tips (m, k, 3), cable pulled (m, k)) over the rig's lengths: the
    built-in rig's shipped with the package, others computed once and cached in the user's
    cache folder (:mod:`softlab.device.sim.tables`)."""
    key = body_table_key(body, low, high)
    data = tables.load_table("growing-robot", key, TABLE_PATH,
                             lambda: compute_body_table(body, low, high))
    return BodyTable(data["grid"], data["tension"], data["tips"], data["pulled"],
                     data["turns"], data["release_tips"], data["release_pulled"])


def body_parameters(rig: Rig) -> BodyParameters:
    """The body's physics from a rig's geometry."""
    def geo(key):
        return float(rig.geometry_value(key))

    radius = 0.5 * geo("diameter_m")
    membrane = geo("membrane_stiffness_n_per_m")
    return BodyParameters(
        cable_offset=radius, stiffness=membrane * math.pi * radius**3,
        base_stiffening=geo("base_stiffening_ratio"), base_length=geo("base_stiffening_m"),
        bench_friction=geo("bench_friction_n_per_m"),
        pocket_friction=geo("pocket_friction_ratio"),
        axial_stiffness=geo("axial_stiffness_n"), max_tension=geo("max_cable_tension_n"))


def body_table_inputs(rig: Rig) -> tuple[BodyParameters, float, float]:
    """:func:`_body_table`'s inputs for a rig: the body and the L0 range (the length-motor's
    limits, one table step beyond each end)."""
    (grow,) = [a for a in rig.actuators if a.kind == "length-motor"]
    lengths = grow.limits["length_m"]
    return (body_parameters(rig), float(lengths[0]) - LENGTH_STEP_M,
            float(lengths[1]) + LENGTH_STEP_M)


@dataclass(frozen=True)
class _Segment:
    """The motors' state from time ``t`` on (until the next command), arrays (2,)."""

    t: float
    angle: np.ndarray
    omega: np.ndarray
    mode: str            # "speed" or "target"
    command: np.ndarray  # speed fraction u, or the target angle (rad)


class GrowingRobot(Plant):
    """The growing-robot paper's tendon-steered robot, planar, with its tip tracked at 120 Hz."""

    firmware = "sim-growing-robot-1.0.0"

    def __init__(self, rig: Rig, rng: np.random.Generator, noise: float = 1.0, unit: int = 0):
        super().__init__(rig, rng, noise)

        def geo(key):
            return float(rig.geometry_value(key))

        self.body = body_parameters(rig)
        # The unit's body length at count 0 differs from the rig file's (which the estimators
        # read) by up to unit_length_error_m (uniform, drawn from the unit; 0 with noise=0).
        self.length_zero_nominal = geo("length_at_zero_count_m")
        self.length_zero = self.length_zero_nominal + np.random.default_rng(
            [unit, 0x6A0E]).uniform(-1.0, 1.0) * float(
            rig.geometry.get("unit_length_error_m", 0.0)) * float(noise)
        self.frame_hz = geo("truth_rate_hz")
        acts = {a.kind: a for a in rig.actuators}
        if sorted(acts) != ["cable-motor", "length-motor"] or len(rig.actuators) != 2:
            raise RigError(f"rig '{rig.name}': the growing-robot simulator needs one cable-motor "
                           "(steering) and one length-motor actuator")
        self.actuators = list(rig.actuators)   # wire order
        steer = [i for i, a in enumerate(self.actuators) if a.kind == "cable-motor"][0]
        self.steer, self.grow = steer, 1 - steer
        p = [a.parameters or {} for a in self.actuators]
        self.counts_per_rev = np.array([float(x["counts_per_rev"]) for x in p])
        self.spool = np.array([float(x["spool_radius_m"]) for x in p])
        self.max_speed = np.array([float(x["max_speed_rad_per_s"]) for x in p])
        self.tau = np.array([float(x["time_constant_s"]) for x in p])
        self.growth = float(self.actuators[self.grow].parameter("growth_per_payout_ratio"))
        lo_hi = np.zeros((2, 2))
        lo_hi[steer] = self.actuators[steer].limits["motor_angle_rad"]
        lengths = self.actuators[self.grow].limits["length_m"]
        scale = self.growth * self.spool[self.grow]
        lo_hi[self.grow] = [(lengths[0] - self.length_zero) / scale,
                            (lengths[1] - self.length_zero) / scale]
        self.low, self.high = lo_hi[:, 0], lo_hi[:, 1]
        self.table = _body_table(*body_table_inputs(rig))
        self.count_offset = np.zeros(2)
        start = np.clip(np.zeros(2), self.low, self.high)
        self.segments = [_Segment(0.0, start, np.zeros(2), "speed", np.zeros(2))]
        # Channels: the counters (in the actuators' order by name) then the tracker.
        counters = [c for c in rig.channels if c.kind == "count"]
        if len(counters) != 2:
            raise RigError(f"rig '{rig.name}': the growing-robot simulator needs two counters")
        self.counter_of = [self.actuators.index(self._actuator_for(c)) for c in counters]
        self.truth = list(rig.truth)
        self.truth_noise = np.array([float(c.noise or 0.0) for c in self.truth])
        self._frame = (-1, None)   # last tracker frame index and its values
        self._turn = 0.0           # m: the most cable pulled at this length (the release's turn)
        self._turn_grow = 0.0      # rad: the length motor's angle it was pulled at
        self._low = 0.0            # m: the least cable pulled since that turn
        formats = ["%d"] * len(rig.channels) + ["%.7f"] * len(self.truth)
        names = [*rig.channel_names, *rig.truth_names]
        self._channels = tuple(WireChannel(n, rig.channel(n).unit, f)
                               for n, f in zip(names, formats, strict=True))

    def describe(self) -> dict:
        """The unit against its rig file: name -> (nominal, actual, unit)."""
        return {"body length at count 0": (np.array([self.length_zero_nominal]),
                                           np.array([self.length_zero]), "m")}

    def _actuator_for(self, channel):
        for a in self.actuators:
            if channel.name.startswith(a.name):
                return a
        raise RigError(f"rig '{self.rig.name}': counter '{channel.name}' matches no actuator "
                       "(name it <actuator>_count)")


    # --- motors -----------------------------------------------------------------------------
    def motor_angles(self, times: np.ndarray) -> np.ndarray:
        """Both motor angles (rad) at each time, shape (n, 2), in the actuators' order."""
        times = np.asarray(times, dtype=float)
        out = np.empty((len(times), 2))
        starts = np.array([s.t for s in self.segments])
        which = np.clip(np.searchsorted(starts, times, side="right") - 1, 0, None)
        for k in np.unique(which):  # one per command segment in the batch
            sel = which == k
            out[sel] = self._segment_angles(self.segments[k], times[sel])[0]
        return out

    def _segment_angles(self, seg: _Segment, times: np.ndarray):
        dt = np.maximum(times - seg.t, 0.0)[:, None]
        if seg.mode == "speed":
            target_speed = seg.command * self.max_speed
            decay = np.exp(-dt / self.tau)
            angle = seg.angle + target_speed * dt + (seg.omega - target_speed) * self.tau * (
                1.0 - decay)
            omega = target_speed + (seg.omega - target_speed) * decay
        else:
            error0 = seg.command - seg.angle
            knee = self.max_speed / TARGET_GAIN_PER_S          # error where saturation ends
            run = np.maximum(np.abs(error0) - knee, 0.0) / self.max_speed   # saturated time
            sign = np.sign(error0)
            saturated = dt < run
            error_sat = error0 - sign * self.max_speed * dt
            error_exp = np.where(np.abs(error0) > knee, sign * knee, error0) * np.exp(
                -TARGET_GAIN_PER_S * np.maximum(dt - run, 0.0))
            error = np.where(saturated, error_sat, error_exp)
            angle = seg.command - error
            omega = np.where(saturated, sign * self.max_speed, TARGET_GAIN_PER_S * error)
        stopped = (angle <= self.low) | (angle >= self.high)
        return np.clip(angle, self.low, self.high), np.where(stopped, 0.0, omega)

    def _rebase(self, mode: str, command: np.ndarray) -> None:
        angle, omega = self._segment_angles(self.segments[-1], np.array([self.t]))
        self.segments.append(_Segment(self.t, angle[0], omega[0], mode, command))
        del self.segments[:-4]  # the tracker looks back at most one frame

    def counts(self, angles: np.ndarray) -> np.ndarray:
        """Encoder counters of motor angles (n, 2), in the actuators' order."""
        return np.floor(angles * self.counts_per_rev / (2 * math.pi) + 1e-9) + self.count_offset

    def speeds(self, values):
        if len(values) != 2:
            return 2
        self._rebase("speed", np.clip(np.asarray(values, dtype=float), -1.0, 1.0))
        return None

    def targets(self, values):
        if len(values) != 2:
            return 2
        angle = (np.asarray(values, dtype=float) - self.count_offset) * (
            2 * math.pi / self.counts_per_rev)
        self._rebase("target", np.clip(angle, self.low, self.high))
        return None

    def set_counters(self, value):
        now = self.motor_angles(np.array([self.t]))
        self.count_offset = self.count_offset + (value - self.counts(now)[0])
        return None

    def stop(self) -> None:
        self._rebase("speed", np.zeros(2))
        last = self.segments[-1]
        self.segments[-1] = replace(last, omega=np.zeros(2))

    @property
    def moving(self) -> bool:
        seg = self.segments[-1]
        angle, omega = self._segment_angles(seg, np.array([self.t]))
        if seg.mode == "target":
            return bool(np.any(np.abs(seg.command - angle[0]) > TARGET_DEADBAND_RAD))
        return bool(np.any(seg.command != 0) or np.any(np.abs(omega) > 1e-9))

    def advance(self, t: float) -> None:
        self.t = max(self.t, t)

    # --- shape --------------------------------------------------------------------------------
    def pose(self, angles: np.ndarray, turn: np.ndarray | None = None,
             low: np.ndarray | None = None) -> np.ndarray:
        """Tip (x, y, theta) and L0 of motor angles (n, 2): shape (n, 4).

        turn : ndarray (n,) or None, m: the most cable pulled so far (where the cable last
               turned from pulling to releasing; >= what is pulled now); None: what is pulled
               now (the pulled branch).
        low  : ndarray (n,) or None, m: the least cable pulled since that turn (where a
               re-pull began; <= what is pulled now); None: what is pulled now (released).

        Pulled: the body's table is interpolated linearly in L0 and, along the cable pulled, in
        the tension: the tension that pulls this much cable at each bracketing L0, then the tip
        there. Released from ``turn``: the pulled pose at ``turn`` plus the release branches'
        change over the same share of their cable (from the bracketing turning tensions,
        linear in tension), continuous at the turn. Pulled again from ``low``: the pulled
        branch plus the release's departure from it at ``low``, fading linearly to none at
        ``turn`` (an approximate reload branch: continuous at ``low``, rejoining the pulled
        branch at ``turn``, which wipes the memory); a release short of ``low`` goes back down
        the same way. The tracker starts a new history whenever the body's length changes.
        """
        length0 = self.length_zero + self.growth * self.spool[self.grow] * angles[:, self.grow]
        pulled = self.spool[self.steer] * np.maximum(angles[:, self.steer], 0.0)
        at = pulled if turn is None else np.maximum(np.asarray(turn, dtype=float), pulled)
        low = pulled if low is None else np.minimum(np.asarray(low, dtype=float), pulled)
        out = self._branch(length0, low, at)                   # released to low
        again = np.flatnonzero(pulled > low)
        if len(again):
            lo, now = low[again], pulled[again]
            gap = out[again] - self._branch(length0[again], lo, lo)
            fade = (at[again] - now) / np.maximum(at[again] - lo, 1e-15)
            out[again] = self._branch(length0[again], now, now) + fade[:, None] * gap
        return np.column_stack([out, length0])

    def _branch(self, length0, pulled, at):
        """Tip (n, 3) with ``pulled`` m of cable, released from ``at`` m (>= pulled)."""
        released = at - pulled
        table = self.table
        grid, tips = table.grid, table.tips
        where = np.clip((length0 - grid[0]) / (grid[1] - grid[0]), 0.0, len(grid) - 1.000001)
        row = np.floor(where).astype(int)
        frac = where - row
        out = np.zeros((len(length0), 3))
        back = np.flatnonzero(released > 0)
        for side, weight in ((row, 1.0 - frac), (row + 1, frac)):
            column = self._column(table.pulled, side, at)
            lo = np.floor(column).astype(int)
            hi = np.minimum(lo + 1, table.pulled.shape[1] - 1)
            f = (column - lo)[:, None]
            out += weight[:, None] * ((1.0 - f) * tips[side, lo] + f * tips[side, hi])
            if len(back):
                out[back] += weight[back, None] * self._released(
                    side[back], column[back], released[back], at[back])
        return out

    def _released(self, rows, column, released, at):
        """The release branches' change of the tip (r, 3) after ``released`` m of the ``at`` m
        of cable pulled at the turn, at fractional tension index ``column`` of L0 grid ``rows``
        (each branch from its own turn, by the same share of its cable)."""
        table = self.table
        turn = np.clip(column / (table.turns[1] - table.turns[0]), 0.0,
                       len(table.turns) - 1.000001)
        share = np.clip(released / np.maximum(at, 1e-15), 0.0, 1.0)
        k = np.floor(turn).astype(int)
        w = turn - k
        change = np.zeros((len(rows), 3))
        for branch, weight in ((k, 1.0 - w), (k + 1, w)):
            pulled = table.release_pulled[rows, branch][:, ::-1]      # increasing to the turn
            tips = table.release_tips[rows, branch][:, ::-1]
            # the same share of the turn's cable released on each branch
            c = np.clip(pulled[:, -1] * (1.0 - share), pulled[:, 0], pulled[:, -1])
            index = self._column(pulled, np.arange(len(rows)), c)
            lo = np.floor(index).astype(int)
            hi = np.minimum(lo + 1, pulled.shape[1] - 1)
            f = (index - lo)[:, None]
            i = np.arange(len(rows))
            here = (1.0 - f) * tips[i, lo] + f * tips[i, hi]
            change += weight[:, None] * (here - tips[:, -1])
        return change

    @staticmethod
    def _column(table, rows, pulled):
        """Fractional tension index where each row of ``table`` (increasing) reaches ``pulled``."""
        values = table[rows]                                   # (n, k)
        above = np.sum(values <= pulled[:, None], axis=1)      # first index beyond
        hi = np.clip(above, 1, values.shape[1] - 1)
        lo = hi - 1
        a = np.take_along_axis(values, lo[:, None], axis=1)[:, 0]
        b = np.take_along_axis(values, hi[:, None], axis=1)[:, 0]
        f = np.clip((pulled - a) / np.maximum(b - a, 1e-15), 0.0, 1.0)
        return lo + f

    def _tracker(self, times: np.ndarray) -> np.ndarray:
        frames = np.floor(times * self.frame_hz + 1e-9).astype(np.int64)
        unique, inverse = np.unique(frames, return_inverse=True)
        angles = self.motor_angles(unique / self.frame_hz)
        # the cable pulled at the last turn to a release: the running maximum of what it pulled
        # since the body last changed its length (the table's body at each L0 is pulled from
        # straight, so a new length starts a new history; assumed)
        # and the least it pulled since (where a re-pull began)
        pulled = self.spool[self.steer] * np.maximum(angles[:, self.steer], 0.0)
        grow = angles[:, self.grow]
        group = np.cumsum(np.abs(np.diff(grow, prepend=self._turn_grow)) > 1e-12)
        carried = group == 0                              # the history carried over, if any
        lift = 10.0 * group                               # m, above any cable pulled
        turn = np.maximum.accumulate(np.maximum(pulled, np.where(carried, self._turn, 0.0))
                                     + lift) - lift
        before = np.r_[self._turn, turn[:-1]]
        epoch = np.cumsum((turn > before) | (np.diff(group, prepend=0) > 0))
        fresh = epoch == 0
        lift = 10.0 * epoch
        low = -(np.maximum.accumulate(np.maximum(-pulled, np.where(
            fresh & carried, -self._low, -np.inf)) + lift) - lift)
        self._turn, self._low, self._turn_grow = float(turn[-1]), float(low[-1]), float(grow[-1])
        values = self.pose(angles, turn, low)[:, :3]
        by_name = {"tip_x": values[:, 0], "tip_y": values[:, 1], "tip_theta": values[:, 2]}
        table = np.column_stack([by_name[c.name] for c in self.truth])
        if self.noise:
            table = table + self.rng.normal(0.0, 1.0, table.shape) * self.truth_noise * self.noise
            last_index, last_values = self._frame
            if last_values is not None and unique[0] == last_index:
                table[0] = last_values   # the frame already reported keeps its noise
        self._frame = (int(unique[-1]), table[-1].copy())
        return table[inverse.reshape(-1)]

    def outputs(self, times: np.ndarray) -> np.ndarray:
        times = np.asarray(times, dtype=float)
        self.t = max(self.t, float(times[-1]))
        counts = self.counts(self.motor_angles(times))
        columns = [counts[:, self.counter_of[i]] for i in range(len(self.counter_of))]
        return np.column_stack([*columns, self._tracker(times)])


__all__ = ["GrowingRobot"]


def _compute_builtin() -> dict:
    from softlab.rigs import load_rig

    return compute_body_table(*body_table_inputs(load_rig("growing-robot")))


def _main(argv: list[str] | None = None) -> int:
    return tables.table_command("softlab.device.sim.growing_robot",
                                "The growing-robot twin's shipped body table.", TABLE_PATH,
                                _compute_builtin, argv)


if __name__ == "__main__":
    raise SystemExit(_main())
