"""``softlab move``: inverse-kinematics moves, open loop, checked whole before anything moves.

A move is a plan (:mod:`softlab.protocols.runner`): stream, optionally home (pull every tendon
to its stop with ``c``, then release with ``t`` to zero, as the thesis's sec. 6.2), then for each
target point a ``t`` command with the IK's counter targets, a wait until the counters arrive
(:func:`settle`), a dwell, and a :func:`mark` that records the point: commanded and reached
counts, the forward model's tip from the reached counts, the ground-truth tip (where the rig has
a tracker) and the tracking error. Those rows form the session's ``move`` stream group.

Safety: every target is solved and the *whole* plan is checked against the rig's limits
(:func:`~softlab.protocols.runner.check_limits`: counters, tendon travel, the speed each
step needs) before the session is created or anything moves; one bad point refuses the whole
move with a message naming it.
The :class:`~softlab.protocols.runner.Runner` gives a moving protocol what it needs:
acquisition in short chunks (``moving_chunk_s``: a Ctrl-C stops the motors within ~50 ms), the
``settle`` step, and a board watchdog alert (``E5``) turned into a failure; the ``mark`` step
and its state (the points, the dwell's samples) are this module's :class:`PointMarks`,
registered on the move's runner.
Ctrl-C, an exception, a lost device or a watchdog trip send stop-all and close the session
``interrupted`` or ``failed`` (the Runner's finalization).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from softlab.device.base import Device
from softlab.errors import BadInput
from softlab.models import ik
from softlab.params import Param
from softlab.params import move as declared_params
from softlab.protocols import files as protocol_files
from softlab.protocols.motion import actuator_motion, auto_time
from softlab.protocols.move.marks import PointMarks, add_stream, mark, move_stream_specs
from softlab.protocols.runner import (
    MOVING_CHUNK_S,
    Msg,
    Runner,
    RunResult,
    Subscriber,
    acquire,
    check_limits,
    collect,
    command,
    phase,
    planned_duration,
    settle,
    stop_stream,
    stream,
)
from softlab.protocols.session import create_session
from softlab.rigs import Rig, counter_channels

# --- the protocol file ----------------------------------------------------------------------
#: At most this many target points in one move (the plan is solved and checked whole).
MAX_POINTS = declared_params.MAX_POINTS

#: The move protocol, declared: every parameter of a move file (softlab.params.move: [stream],
#: [home], [motion], [circle]) and the schema of each [[points]] table.
MOVE = protocol_files.ProtocolSpec(
    "move", declared_params.MOVE, "open-loop IK move through target points (Sperling 2018, "
    "sec. 6.2)", rows={"points": {
    "xyz_m": Param("floats", None, unit="m", doc="tendon arm: tip target x, y, z", min=-10,
                   max=10),
    "xy_m": Param("floats", None, unit="m", doc="growing robot: tip target x, y", min=-10,
                  max=10),
    "label": Param(str, None, doc="the point's name"),
}}, max_rows=MAX_POINTS)


@dataclass(frozen=True)
class Homing:
    """Pull every tendon to its stop (``c``), then release to ``release_counts`` (thesis 6.2).

    stop_travel_m : tendon travel at the stop; the board sets the counters to that many counts
    there (one value for all, as ``c<n>`` does).
    """

    stop_travel_m: float = MOVE.params["stop_travel_m"].default
    hold_s: float = MOVE.params["home_hold_s"].default
    timeout_s: float = MOVE.params["home_timeout_s"].default


@dataclass(frozen=True)
class Trajectory:
    """What to move through, and how (``protocols/circle.toml`` is an example).

    points : (M, D) m, D = 3 (tendon arm x, y, z) or 2 (growing robot x, y);  labels : (M,)
    """

    points: np.ndarray
    labels: tuple[str, ...]
    home: Homing | None = None
    rate_hz: float = MOVE.params["rate_hz"].default
    point_time_s: float | None = None   # None: what the slowest actuator needs (auto_time)
    dwell_s: float = MOVE.params["dwell_s"].default
    tolerance_counts: float = MOVE.params["tolerance_counts"].default
    settle_hold_s: float = MOVE.params["settle_hold_s"].default
    max_travel_m: float | None = None
    length_at_zero_count_m: float | None = None
    source: str = "command line"
    rig: str | None = None
    params: dict[str, Any] = field(default_factory=dict)


def circle_points(centre, radius_m: float, height_m: float, points: int,
                  start_angle_rad: float = 0.0, turns: float = 1.0) -> np.ndarray:
    """``points`` tip targets (points, 3), m, evenly spaced on a horizontal circle."""
    angles = start_angle_rad + 2 * np.pi * turns * np.arange(points) / points
    cx, cy = centre
    return np.column_stack([cx + radius_m * np.cos(angles), cy + radius_m * np.sin(angles),
                            np.full(points, float(height_m))])


def load_trajectory(path: str | os.PathLike, overrides: dict[str, Any] | None = None
                    ) -> Trajectory:
    """Read a move protocol file (TOML): a ``[circle]`` or ``[[points]]``, homing, motion;
    ``overrides`` (``--set``) by parameter name.

    Strict: an unknown key or a wrong type is a BadInput naming the file and the key.
    """
    loaded = protocol_files.load(MOVE, path, overrides, what="trajectory file",
                                 default_name=MOVE.name)
    source, v = loaded.where, loaded.values
    circle = loaded.section("circle", given_only=True)
    if circle and "points" in loaded.rows:
        raise BadInput(f"{source}: give either [circle] or [[points]], not both")
    if circle:
        for key in ("radius_m", "height_m", "points_count"):
            if v[key] is None:
                raise BadInput(f"{source}: key 'circle.{key}' is required")
        points = circle_points(v["centre_m"], v["radius_m"], v["height_m"], v["points_count"],
                               v["start_angle_rad"], v["turns_count"])
        labels = tuple(f"point {i + 1}" for i in range(len(points)))
    elif "points" in loaded.rows:
        pts, labels_ = [], []
        for i, p in enumerate(loaded.rows["points"]):
            xyz = p["xyz_m"] if p["xyz_m"] is not None else p["xy_m"]
            if xyz is None or (p["xyz_m"] is not None and p["xy_m"] is not None):
                raise BadInput(f"{source}: points[{i}]: give xyz_m (tendon arm) or xy_m "
                               "(growing robot)")
            pts.append(xyz)
            labels_.append(p["label"] or f"point {i + 1}")
        if len({len(p) for p in pts}) != 1 or len(pts[0]) not in (2, 3):
            raise BadInput(f"{source}: every point needs the same 2 (x, y) or 3 (x, y, z) "
                           "coordinates")
        points, labels = np.array(pts, dtype=float), tuple(labels_)
    else:
        raise BadInput(f"{source}: no targets: add a [circle] table or [[points]]")
    homing = Homing(v["stop_travel_m"], v["home_hold_s"], v["home_timeout_s"]) if v[
        "home"] else None
    trajectory = Trajectory(
        points=points, labels=labels, home=homing, rate_hz=v["rate_hz"],
        point_time_s=v["point_time_s"], dwell_s=v["dwell_s"],
        tolerance_counts=v["tolerance_counts"], settle_hold_s=v["settle_hold_s"],
        max_travel_m=v["max_travel_m"], length_at_zero_count_m=v["length_at_zero_count_m"],
        source=source, rig=loaded.rig,
        params={"stream": loaded.section("stream"), "home": loaded.section("home"),
                "motion": loaded.section("motion"), **({"circle": circle} if circle else {})})
    check_trajectory(trajectory)
    return trajectory


def check_trajectory(tr: Trajectory) -> None:
    """Parameter sanity after CLI overrides (the file's ranges): BadInput naming it."""
    where = tr.source
    for name in ("point_time_s", "rate_hz", "dwell_s", "tolerance_counts", "settle_hold_s"):
        value = getattr(tr, name)
        if value is not None:
            MOVE.params[name].coerce(value, f"{where}: {name}")
    if len(tr.points) > MAX_POINTS:
        raise BadInput(f"{where}: at most {MAX_POINTS} target points, got {len(tr.points)}")


#: The move parameters a single target (``--to``) takes from ``--set``: the Trajectory's fields.
TARGET_SETTINGS = ("rate_hz", "point_time_s", "dwell_s", "tolerance_counts", "settle_hold_s",
                   "max_travel_m", "length_at_zero_count_m")


def target_settings(texts: dict[str, Any]) -> dict[str, Any]:
    """``--set`` values for a single target, checked by their declarations."""
    values = protocol_files.check_values(MOVE, texts)
    for key in values:
        if key not in TARGET_SETTINGS:
            raise BadInput(f"--set {key}: a single target (--to) takes only "
                           f"{', '.join(TARGET_SETTINGS)}; use a trajectory file for the rest")
    return values


def single_target(point: Sequence[float], home: bool = False, **overrides) -> Trajectory:
    """A trajectory of one point (``softlab move --to X,Y,Z``)."""
    point = np.asarray(point, dtype=float).reshape(1, -1)
    tr = Trajectory(points=point, labels=("target",), home=Homing() if home else None)
    return replace(tr, **overrides)


# --- planning and checking ------------------------------------------------------------------
@dataclass
class MovePlan:
    """A solved, checked move: the plan steps and what they came from."""

    rig: Rig
    trajectory: Trajectory
    model: str                        # "cc-tendon" | "growing"
    counts: np.ndarray                # (M, N) int counter targets
    solution: Any                     # ik.TendonSolution | ik.GrowingSolution
    solve_times_s: np.ndarray         # (M,) per-target solve time
    point_times_s: np.ndarray         # (M,) time allowed to reach each point
    model_residual_m: np.ndarray      # (M,)
    steps: list[Msg]
    start_counts: np.ndarray
    forward: Callable[[np.ndarray], np.ndarray] | None
    point_names: tuple[str, ...]

    @property
    def targets(self) -> np.ndarray:
        return self.trajectory.points


def _solve_timed(solver, points: np.ndarray) -> np.ndarray:
    """Each target solved alone, timed (after one warm-up solve: imports, one-time checks)."""
    solver(points[:1])
    times = np.empty(len(points))
    for i, p in enumerate(points):
        start = time.perf_counter()
        solver(p[None, :])
        times[i] = time.perf_counter() - start
    return times


def point_times(tr: Trajectory, counts: np.ndarray, start: np.ndarray, rig: Rig,
                homed: bool) -> np.ndarray:
    """The time allowed for each point: the trajectory's ``point_time_s`` or :func:`auto_time`."""
    if tr.point_time_s is not None:
        return np.full(len(counts), float(tr.point_time_s))
    motion = actuator_motion(rig)
    previous = np.zeros(counts.shape[1]) if homed else np.asarray(start, float)
    out = []
    for c in counts:
        out.append(auto_time(c - previous, motion))
        previous = c
    return np.array(out)


def build_steps(tr: Trajectory, counts: np.ndarray, home_count: int | None,
                n_actuators: int, labels: Sequence[str],
                times: Sequence[float] | None = None) -> Iterator[Msg]:
    """The move plan: stream, [home, release], then target / settle / dwell / mark per point.

    ``times``: the time allowed to reach each point (default ``tr.point_time_s``).
    """
    if times is None:
        times = [tr.point_time_s] * len(counts)
    yield phase("move", points=len(counts), source=tr.source)
    yield stream(tr.rate_hz)
    yield acquire(0.2)
    zeros = [0] * n_actuators
    if tr.home is not None and home_count is not None:
        yield phase("home", stop_count=home_count)
        yield command("calibrate_counters", home_count)
        yield settle([home_count] * n_actuators, 1.0, tr.home.hold_s, tr.home.timeout_s,
                     label="homing (pull to the stop)")
        yield command("targets", *zeros)
        yield settle(zeros, tr.tolerance_counts, tr.settle_hold_s, tr.home.timeout_s,
                     label="homing (release)")
    yield phase("trajectory", points=len(counts))
    for i, c in enumerate(counts):
        yield command("targets", *[int(v) for v in c])
        yield settle(c, tr.tolerance_counts, tr.settle_hold_s, float(times[i]),
                     label=labels[i])
        if tr.dwell_s > 0:
            yield acquire(tr.dwell_s)
        yield mark(i, labels[i], tr.points[i], c)
    yield stop_stream()


def plan_move(rig: Rig, tr: Trajectory, start_counts: Sequence[float] | None = None) -> MovePlan:
    """Solve every target, build the plan and check all of it; nothing is sent.

    ``start_counts``: the counters before the move (needed without homing, for the speed
    check); zeros by default. Raises LimitError / BadInput naming the first bad point.
    """
    if tr.rig is not None and tr.rig != rig.name:
        raise BadInput(f"{tr.source} is written for rig '{tr.rig}', not '{rig.name}'")
    points = tr.points
    labels = list(tr.labels)
    kinds = {a.kind for a in rig.actuators}
    if "tendon-motor" in kinds:
        if points.shape[1] != 3:
            raise BadInput(f"rig '{rig.name}' takes (x, y, z) targets; got {points.shape[1]} "
                           "coordinates per point")
        arm = ik.TendonArm.from_rig(rig, max_travel_m=tr.max_travel_m)
        solve_times = _solve_timed(lambda p: arm.solve(p, check=False), points)
        solution = arm.solve(points, check=False)
        arm.check(solution, labels=labels)
        counts = solution.counts
        residual = solution.residual_m
        forward, names, model = arm.tip_from_counts, ("x", "y", "z"), "cc-tendon"
        per = float(arm.travel_per_count[0])
        home_count = (int(math.floor(tr.home.stop_travel_m / per + 1e-9))
                      if tr.home is not None else None)
    elif {"cable-motor", "length-motor"} <= kinds:
        if points.shape[1] != 2:
            raise BadInput(f"rig '{rig.name}' takes (x, y) targets; got {points.shape[1]} "
                           "coordinates per point")
        robot = ik.GrowingRobot.from_rig(rig)
        solve_times = _solve_timed(lambda p: robot.solve(p, check=False), points)
        solution = robot.solve(points, labels=labels)
        counts = _growing_counts(rig, solution, tr)
        residual = solution.residual_m
        forward, names, model = _growing_forward(rig, robot, tr), ("x", "y"), "growing"
        home_count = None
    else:
        raise BadInput(f"rig '{rig.name}' has no actuators softlab can plan a move for "
                       "(tendon motors, or a cable and a length motor)")
    n_act = counts.shape[1]
    start = np.zeros(n_act) if start_counts is None else np.asarray(start_counts, float)[:n_act]
    homed = tr.home is not None and home_count is not None
    times = point_times(tr, counts, start, rig, homed)
    steps = collect(build_steps(tr, counts, home_count, n_act, labels, times))
    check_limits(steps, rig, start, tr.max_travel_m)
    return MovePlan(rig, tr, model, counts, solution, solve_times, times,
                    np.asarray(residual), steps, start, forward, names)


def _length_zero(rig: Rig, tr: Trajectory, actuator) -> float:
    zero = tr.length_at_zero_count_m
    if zero is None:
        zero = rig.geometry.get("length_at_zero_count_m")
    if zero is None:
        zero = actuator.limits.get("length_m", (0.0, 0.0))[0]
    return float(zero)


def _growing_forward(rig: Rig, robot: ik.GrowingRobot, tr: Trajectory):
    """Counters (steering, length) -> the model's tip (x, y): the inverse of _growing_counts."""
    acts = list(rig.actuators)

    def forward(counts):
        pull = length0 = None
        for a, c in zip(acts, counts, strict=False):
            p = a.parameters or {}
            if a.kind == "cable-motor":
                pull = max(float(c), 0.0) * 2 * math.pi / p["counts_per_rev"]
            elif a.kind == "length-motor":
                payout = float(c) * 2 * math.pi * p["spool_radius_m"] / p["counts_per_rev"]
                length0 = _length_zero(rig, tr, a) + payout * p.get("growth_per_payout_ratio",
                                                                    1.0)
        theta = pull / float(robot.pull_per_angle(length0))
        return robot.forward(np.array(length0), np.array(theta))

    return forward


def _growing_counts(rig: Rig, solution: ik.GrowingSolution, tr: Trajectory) -> np.ndarray:
    """Counter targets (M, 2) for the growing robot: steering angle P, tail-reel length L0.

    The steering counter turns ``counts_per_rev`` per motor revolution (P is the motor angle,
    eq 4); the reel's counter pays out tail, growing the body by ``growth_per_payout_ratio``
    of it, from ``length_at_zero_count_m`` at count 0 (the motion table's, else the rig
    geometry's, else the reel's lower ``length_m`` limit).
    """
    cols = []
    for a in rig.actuators:
        p = a.parameters or {}
        if a.kind == "cable-motor":
            cols.append(solution.pull * p["counts_per_rev"] / (2 * math.pi))
        elif a.kind == "length-motor":
            zero = _length_zero(rig, tr, a)
            payout = (solution.length0 - zero) / p.get("growth_per_payout_ratio", 1.0)
            cols.append(payout * p["counts_per_rev"] / (2 * math.pi * p["spool_radius_m"]))
    return np.rint(np.column_stack(cols)).astype(np.int64)


# --- running --------------------------------------------------------------------------------
def expected_duration(plan: MovePlan) -> float:
    """An upper bound of the move's length, s (for progress displays)."""
    return planned_duration(plan.steps)

@dataclass
class MoveResult:
    run: RunResult
    plan: MovePlan
    points: list[dict[str, Any]]

    @property
    def summary(self) -> dict[str, Any]:
        """The ``--json`` summary (SI units)."""
        errors = np.array([p["tracking_error_m"] for p in self.points], dtype=float)
        have_truth = errors.size and np.all(np.isfinite(errors))
        return {
            "targets": len(self.plan.targets),
            "reached": int(sum(p["reached"] for p in self.points)),
            "model_residual_m": float(np.max(self.plan.model_residual_m)),
            "solve_time_s": float(np.median(self.plan.solve_times_s)),
            "tracking_rmse_m": float(np.sqrt(np.mean(errors**2))) if have_truth else None,
            "model": self.plan.model,
            "exit_status": self.run.exit_status,
            "points": self.points,
        }


def move(device: Device, output: str | os.PathLike, trajectory: Trajectory, *,
         force: bool = False, wire: bool = True,
         subscribers: Iterable[Subscriber] = ()) -> MoveResult:
    """Plan, check, then run a move on ``device``, writing the session to ``output``.

    Raises LimitError / BadInput before the session exists (and before anything moves) when a
    target is out of reach or a step breaks a limit.
    """
    start_counts = None
    if trajectory.home is None:
        reading = device.read_now()
        start_counts = [reading[c] for _, c in counter_channels(device.rig) if c in reading]
    plan = plan_move(device.rig, trajectory, start_counts)
    params = {"source": trajectory.source, "model": plan.model,
              "targets": trajectory.points.tolist(), "labels": list(trajectory.labels),
              "counts": plan.counts.tolist(), "homing": trajectory.home is not None,
              "point_times_s": plan.point_times_s.tolist(), "dwell_s": trajectory.dwell_s,
              "tolerance_counts": trajectory.tolerance_counts, "rate_hz": trajectory.rate_hz,
              **trajectory.params}
    session = create_session(device, output, "move", params, force=force, wire=wire)
    runner = Runner(device, session, subscribers, moving_chunk_s=MOVING_CHUNK_S,
                    expected_s=expected_duration(plan))
    marks = PointMarks(plan.forward, plan.point_names).install(runner)
    try:
        add_stream(session, "move", move_stream_specs(plan.point_names, runner.actuators))
        session.set_attrs("move", description="one row per target point: target, commanded "
                          "and reached counters, model and ground-truth tip, errors (m)")
    except Exception:
        session.close("failed", "could not create the move group")
        raise
    result = runner.run(iter(plan.steps))
    return MoveResult(result, plan, marks.rows)
