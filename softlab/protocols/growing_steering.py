"""Static steering of the growing robot at several everted lengths (the growing-robot paper,
sec. IV-B).

The paper's system-identification experiment: the body is everted to each of four lengths
(0.5, 0.8, 1.0, 1.2 m), and at each one the steering cable is pulled in steps from a straight
body to a 90 degree tip angle; at every step the tip position and angle (Optitrack) and the
steering motor's position are recorded ("twenty sets of tip positions and angles" per length).
:mod:`softlab.numerics.growing_fit` fits the continuous-curvature model to the result (Table I,
Fig. 3, eq. (4)).

A protocol file (``protocols/growing-steering.toml``)::

    protocol = "growing-steering"
    rig = "growing-robot"
    lengths_m = [0.526, 0.792, 0.987, 1.23]   # everted lengths L0 (the tail reel's target)
    steps_count = 20                           # poses per length, straight one included
    max_tip_angle_rad = 1.5708                 # the last pose's nominal tip angle
    rate_hz = 100.0
    dwell_s = 0.5                              # held at each pose; its samples are averaged

The steering motor angle of the pose with nominal tip angle ``theta`` is eq. (4) of the rig,
``P = (a L0^2 + b L0 + g) theta``; the *measured* tip angle is what the fit uses. Before every
change of length the cable is released (the body straight), then the reel moves. Each pose is a
``pose`` phase (``index``, ``length0_m``, ``pull_rad``, ``nominal_tip_angle_rad``) followed by its
dwell; the phase's window is what the fit averages. Every command of the whole plan is checked
against the rig's limits before anything moves.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from softlab.errors import BadInput
from softlab.numerics.growing_fit import ORDERS, Poses, SteeringFit, fit_steering
from softlab.params import growing as declared_params
from softlab.protocols import files
from softlab.protocols.runner import MOVING_CHUNK_S, Runner, check_limits, planned_duration
from softlab.rigs import counter_channels

PROTOCOL = "growing-steering"

#: The growing-steering protocol, declared (one table, softlab.params.growing: the file's top
#: level).
STEERING = files.ProtocolSpec(PROTOCOL, declared_params.STEERING,
                              "static steering at several everted lengths (the growing-robot "
                              "paper, sec. IV-B)")
_D = STEERING.params


@dataclass(frozen=True)
class SteeringSpec:
    """A parsed growing-steering protocol (see the module docstring); SI units; defaults,
    units and ranges: :data:`STEERING`."""

    lengths_m: tuple[float, ...]
    steps: int = _D["steps"].default
    max_tip_angle_rad: float = _D["max_tip_angle_rad"].default
    rate_hz: float = _D["rate_hz"].default
    dwell_s: float = _D["dwell_s"].default
    tolerance_counts: float = _D["tolerance_counts"].default
    settle_hold_s: float = _D["settle_hold_s"].default
    rig: str = "growing-robot"
    source: str = "command line"

    @property
    def nominal_angles(self) -> np.ndarray:
        """(steps,) rad: the poses' nominal tip angles, 0 to ``max_tip_angle_rad``."""
        return np.linspace(0.0, self.max_tip_angle_rad, self.steps)

    def params(self) -> dict[str, Any]:
        return {"source": self.source, "lengths_m": list(self.lengths_m), "steps": self.steps,
                "max_tip_angle_rad": self.max_tip_angle_rad, "rate_hz": self.rate_hz,
                "dwell_s": self.dwell_s, "tolerance_counts": self.tolerance_counts,
                "settle_hold_s": self.settle_hold_s}


def load_spec(path: str | os.PathLike, overrides: dict[str, Any] | None = None
              ) -> SteeringSpec:
    """Read a growing-steering protocol file (``--set`` in ``overrides``); one-line errors name
    the file and the key."""
    loaded = files.load(STEERING, path, overrides)
    v = loaded.values
    return SteeringSpec(tuple(v["lengths_m"]), **{k: v[k] for k in _D if k != "lengths_m"},
                        rig=loaded.rig or "growing-robot", source=loaded.where)


def _actuators(rig):
    steering = [a for a in rig.actuators if a.kind == "cable-motor"]
    length = [a for a in rig.actuators if a.kind == "length-motor"]
    if not steering or not length:
        raise BadInput(f"rig '{rig.name}' has no steering cable and length motor: "
                       f"{PROTOCOL} is for the growing robot")
    return steering[0], length[0]


def pose_counts(rig, length0, pull) -> np.ndarray:
    """Counter targets (..., 2) in the rig's actuator order for L0 (m) and motor angle P (rad).

    As ``softlab move`` does for the growing robot: the steering counter turns
    ``counts_per_rev`` per motor revolution; the reel pays out tail, growing the body by
    ``growth_per_payout_ratio`` of it from ``length_at_zero_count_m`` at count 0.
    """
    steering, reel = _actuators(rig)
    length0, pull = np.broadcast_arrays(np.asarray(length0, float), np.asarray(pull, float))
    cols = {}
    sp = steering.parameters or {}
    cols[steering.name] = pull * sp["counts_per_rev"] / (2 * math.pi)
    rp = reel.parameters or {}
    zero = rig.geometry.get("length_at_zero_count_m", reel.limits.get("length_m", (0.0,))[0])
    payout = (length0 - float(zero)) / rp.get("growth_per_payout_ratio", 1.0)
    cols[reel.name] = payout * rp["counts_per_rev"] / (2 * math.pi * rp["spool_radius_m"])
    return np.rint(np.stack([cols[a.name] for a in rig.actuators
                             if a.name in cols], axis=-1)).astype(np.int64)


def plan(spec: SteeringSpec, rig, start_counts=None) -> list:
    """The whole plan (a list of runner steps), checked against the rig's limits."""
    from softlab.models.ik import GrowingRobot
    from softlab.protocols.motion import actuator_motion, auto_time
    from softlab.protocols.runner import (
        acquire,
        collect,
        command,
        phase,
        settle,
        stop_stream,
        stream,
    )

    if spec.rig != rig.name:
        raise BadInput(f"{spec.source} is written for rig '{spec.rig}', not '{rig.name}'")
    _actuators(rig)
    robot = GrowingRobot.from_rig(rig)
    lo, hi = robot.length_limits
    for length0 in spec.lengths_m:
        if not lo - 1e-12 <= length0 <= hi + 1e-12:
            from softlab.errors import LimitError

            raise LimitError(f"{spec.source}: everted length {length0:g} m is outside the "
                             f"length motor's limits [{lo:g}, {hi:g}] m")
    motion = actuator_motion(rig)
    start = np.zeros(len(rig.actuators)) if start_counts is None else np.asarray(start_counts,
                                                                                 float)

    def steps() -> Iterator:
        yield phase(PROTOCOL, lengths=list(spec.lengths_m), steps=spec.steps)
        yield stream(spec.rate_hz)
        yield acquire(0.2)
        previous = start.copy()
        index = 0
        for group, length0 in enumerate(spec.lengths_m):
            gain = float(robot.pull_per_angle(length0))
            straight = pose_counts(rig, length0, 0.0)
            release = previous.copy()
            release[[i for i, a in enumerate(rig.actuators) if a.kind == "cable-motor"]] = 0
            for target, label in ((release, f"L0 {length0:g} m: release the cable"),
                                  (straight, f"L0 {length0:g} m: evert")):
                yield command("targets", *[int(v) for v in target])
                yield settle(target, spec.tolerance_counts, spec.settle_hold_s,
                                auto_time(np.asarray(target) - previous, motion), label)
                previous = np.asarray(target, float)
            for k, theta in enumerate(spec.nominal_angles):
                pull = gain * theta
                target = pose_counts(rig, length0, pull)
                label = f"L0 {length0:g} m, pose {k}"
                yield command("targets", *[int(v) for v in target])
                yield settle(target, spec.tolerance_counts, spec.settle_hold_s,
                                auto_time(target - previous, motion), label)
                previous = target.astype(float)
                yield phase("pose", index=index, group=group, length0_m=length0,
                            pull_rad=pull, nominal_tip_angle_rad=float(theta))
                yield acquire(spec.dwell_s)
                index += 1
        yield phase("release")
        final = previous.copy()
        final[[i for i, a in enumerate(rig.actuators) if a.kind == "cable-motor"]] = 0
        yield command("targets", *[int(v) for v in final])
        yield settle(final, spec.tolerance_counts, spec.settle_hold_s,
                        auto_time(final - previous, motion), "release the cable")
        yield stop_stream()

    steps_list = collect(steps())
    check_limits(steps_list, rig, start)
    return steps_list


def expected_duration(steps) -> float:
    """An upper bound of the plan's length, s (acquisitions and settle timeouts)."""
    return planned_duration(steps)


def run(device, spec: SteeringSpec, output: str | os.PathLike, *, force: bool = False,
        wire: bool = True, subscribers: Iterable = ()):
    """Plan, check, then run the static-steering experiment on ``device`` into ``output``."""
    from softlab.protocols.session import create_session

    reading = device.read_now()
    start = [reading[c] for _, c in counter_channels(device.rig) if c in reading]
    steps = plan(spec, device.rig, start)
    session = create_session(device, Path(output), PROTOCOL, spec.params(), force=force,
                             wire=wire)
    runner = Runner(device, session, subscribers, moving_chunk_s=MOVING_CHUNK_S,
                    expected_s=expected_duration(steps))
    return runner.run(iter(steps))


# --- reading a session --------------------------------------------------------------------
def read_poses(path: str | os.PathLike) -> Poses:
    """Window-averaged tip and steering angle of every ``pose`` phase of a session."""
    from softlab.numerics import metrics
    from softlab.store import SessionReader

    path = Path(path)
    with SessionReader(path) as reader:
        rig = reader.rig()
        events = reader.events()
        truth_names = reader.channel_names("truth")
        need = ("tip_x", "tip_y", "tip_theta")
        if not all(c in truth_names for c in need):
            raise BadInput(f"'{path}' has no tracked tip (truth tip_x, tip_y, tip_theta): the "
                           "fit needs the tip position and angle")
        truth = reader.stream("truth", ["t", *need])
        steering = [a for a in rig.actuators if a.kind == "cable-motor"]
        counter = f"{steering[0].name}_count" if steering else None
        samples = (reader.stream("samples", ["t", counter])
                   if counter in reader.channel_names("samples") else None)
    poses = [(t, info) for t, kind, info in events if kind == "phase"
             and info.get("name") == "pose"]
    if len(poses) < 2:
        raise BadInput(f"'{path}' has no static-steering poses (no 'pose' phases): record one "
                       "with softlab steer protocols/growing-steering.toml")
    later = [t for t, _, _ in events]
    windows = []
    for t, _ in poses:
        after = [u for u in later if u > t]
        windows.append((t, min(after) if after else math.inf))
    labels = metrics.configuration_labels(truth["t"], windows)
    tip = metrics.window_average(np.column_stack([truth[c] for c in need]), labels,
                                 len(windows))
    if samples is not None:
        per_rev = (steering[0].parameters or {}).get("counts_per_rev", math.nan)
        count = metrics.window_average(samples[counter],
                                       metrics.configuration_labels(samples["t"], windows),
                                       len(windows))
        pull = count * 2 * math.pi / per_rev
    else:
        pull = np.array([float(info.get("pull_rad", math.nan)) for _, info in poses])
    return Poses(group=np.array([int(info.get("group", 0)) for _, info in poses]),
                 length0_nominal=np.array([float(info.get("length0_m", math.nan))
                                           for _, info in poses]),
                 x=tip[:, 0], y=tip[:, 1], theta=tip[:, 2], pull=pull)


def fit_session(path: str | os.PathLike, orders=ORDERS) -> SteeringFit:
    return fit_steering(read_poses(path), orders, source=str(path))


__all__ = ["PROTOCOL", "SteeringSpec", "expected_duration", "fit_session", "load_spec", "plan",
           "pose_counts", "read_poses", "run"]
