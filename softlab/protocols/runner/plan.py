"""Plans as data: the steps (:class:`Msg` and its constructors), and what is known of a whole
plan before it runs: its steps (:func:`collect`), its length (:func:`planned_duration`) and
the one limit check of every actuator command (:func:`check_limits`).

A plan is only data until a :class:`~softlab.protocols.runner.Runner` iterates it, so the same
plan can be checked as a whole before anything moves, dry-run, or run on a simulator or a
replay.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Msg:
    kind: str
    args: dict[str, Any] = field(default_factory=dict)


def phase(name: str, **info: Any) -> Msg:
    return Msg("phase", {"name": name, **info})


def stream(rate_hz: float) -> Msg:
    return Msg("stream", {"rate_hz": rate_hz})


def stop_stream() -> Msg:
    return Msg("stop_stream")


def acquire(duration_s: float, samples: bool = False) -> Msg:
    """Read and store samples for ``duration_s`` seconds of the device's clock.

    Replies with a :class:`Reading` (the newest value of every channel); with ``samples`` it
    also carries every sample the step stored (for short windows a plan analyses itself).
    """
    if samples:
        return Msg("acquire", {"duration_s": duration_s, "samples": True})
    return Msg("acquire", {"duration_s": duration_s})


def command(name: str, *values: float) -> Msg:
    """An actuator command: speeds, targets, set_counters, calibrate_counters, stop_all."""
    return Msg("command", {"name": name, "values": list(values)})


def checkpoint() -> Msg:
    return Msg("checkpoint")


def label(**info: Any) -> Msg:
    """Set what subscribers see in ``RunState.labels`` (nothing is written to the session): a
    simulated plan's ground truth for a live classifier, say. ``label()`` clears them."""
    return Msg("label", dict(info))


def settle(targets: Sequence[float], tolerance_counts: float, hold_s: float, timeout_s: float,
           label: str = "") -> Msg:
    """Acquire until every counter is within ``tolerance_counts`` of ``targets`` and has not
    changed for ``hold_s``, or until ``timeout_s``; records a ``settled`` event either way and
    replies with it (label, reached, after_s, counts, targets)."""
    return Msg("settle", {"targets": [float(c) for c in targets],
                          "tolerance_counts": float(tolerance_counts), "hold_s": float(hold_s),
                          "timeout_s": float(timeout_s), "label": label})


#: The most steps a plan checked whole may have (a few hundred bytes each): a protocol file that
#: asks for more is refused before it allocates an absurd plan.
MAX_PLAN_STEPS = 200_000


def collect(plan: Iterable[Msg]) -> list[Msg]:
    """Every step of a plan, without running it (for limit checks and dry runs).

    Refuses (BadInput) a plan of more than :data:`MAX_PLAN_STEPS` steps, counting as it goes.
    """
    from softlab.errors import BadInput

    steps = []
    for msg in plan:
        steps.append(msg)
        if len(steps) > MAX_PLAN_STEPS:
            raise BadInput(f"the plan has more than {MAX_PLAN_STEPS:,} steps: ask for fewer "
                           "cycles, steps, points or trials")
    return steps


def planned_duration(steps: Iterable[Msg]) -> float:
    """The planned length of a whole plan, s: every acquiring step's duration and every
    ``settle``'s timeout (an upper bound; the progress display's total)."""
    total = 0.0
    for msg in steps:
        if msg.kind == "acquire":
            total += msg.args["duration_s"]
        elif msg.kind == "settle":
            total += msg.args["timeout_s"]
    return total


def actuator_motion(rig):
    """Per counted actuator: (name, travel per count m, max speed m/s, speed limits, actuator)."""
    out = []
    for a in rig.actuators:
        p = a.parameters or {}
        if "counts_per_rev" not in p or "spool_radius_m" not in p:
            continue
        per = 2 * math.pi * p["spool_radius_m"] / p["counts_per_rev"]
        speed = p.get("max_speed_rad_per_s", math.inf) * p["spool_radius_m"]
        out.append((a.name, per, speed, a.limits.get("speed_fraction", (-1.0, 1.0)), a))
    return out


def check_limits(steps: Iterable[Msg], rig, start_counts: Sequence[float] | None = None,
                 max_travel_m: float | None = None) -> int:
    """Refuse a whole plan with any actuator command outside the rig's limits, before it runs.

    The one plan checker of every protocol. Returns the number of ``speeds``/``targets``
    commands checked. Every such command is checked against the actuators' ``speed_fraction``
    (speeds; [-1, 1] where a rig gives none), ``counter_counts`` (targets) and, for pressure
    actuators, ``pressure_pa``; a LimitError names the step, the value and the actuator.

    With ``start_counts`` (the counters before the plan: the moving protocols, ``move`` and
    ``growing-steering``) the motion of the counted actuators is followed step by step and
    checked first, naming the step's label (the following ``settle``'s or ``mark``'s):

    * ``targets``: each counter within ``counter_counts``, its travel within
      ``tendon_travel_m`` / ``cable_travel_m`` (and ``max_travel_m``);
    * the speed each ``targets`` step needs: the largest counter change over the time its
      following ``settle`` allows must not exceed the motor's full speed (rig parameter
      ``max_speed_rad_per_s`` times the spool radius, times the ``speed_fraction`` limit);
    * ``speeds``: within ``speed_fraction``; ``calibrate_counters``/``set_counters``: the
      value within ``counter_counts``.
    """
    steps = list(steps)
    if start_counts is not None:
        _check_motion(steps, rig, start_counts, max_travel_m)
    return _check_commands(steps, rig)


def _check_commands(steps: list[Msg], rig) -> int:
    from softlab.errors import BadInput, LimitError

    checked = 0
    for index, msg in enumerate(steps):
        if msg.kind != "command" or msg.args["name"] not in ("speeds", "targets"):
            continue
        name, values = msg.args["name"], msg.args["values"]
        if len(values) != len(rig.actuators):
            raise BadInput(f"plan step {index}: {len(values)} values for "
                           f"{len(rig.actuators)} actuators")
        for act, value in zip(rig.actuators, values, strict=True):
            keys = ["speed_fraction"] if name == "speeds" else ["counter_counts"]
            if name == "targets" and act.kind == "pressure":
                keys.append("pressure_pa")
            for key in keys:
                default = (-1.0, 1.0) if key == "speed_fraction" else None
                lo, hi = act.limits.get(key, default) or (-math.inf, math.inf)
                if not lo <= value <= hi:
                    raise LimitError(f"plan step {index}: {name} {value:g} for "
                                     f"'{act.name}' is outside its {key} limits "
                                     f"[{lo:g}, {hi:g}]: nothing was moved")
        checked += 1
    return checked


def _check_motion(steps: list[Msg], rig, start_counts: Sequence[float],
                  max_travel_m: float | None) -> None:
    """The counted actuators' motion through a collected plan (:func:`check_limits`)."""
    from softlab.errors import LimitError

    motion = actuator_motion(rig)
    position = np.asarray(start_counts, dtype=float)
    pending: tuple[np.ndarray, int] | None = None
    for k, msg in enumerate(steps):
        label = _label_after(steps, k)
        if msg.kind == "command":
            name, values = msg.args["name"], msg.args["values"]
            if name == "targets":
                values = np.asarray(values, dtype=float)
                for i, (act_name, per, _speed, _lim, act) in enumerate(motion[:len(values)]):
                    c = values[i]
                    lo, hi = act.limits.get("counter_counts", (-math.inf, math.inf))
                    if not lo <= c <= hi:
                        raise LimitError(f"{label}: counter target {c:g} for '{act_name}' is "
                                         f"outside its limits [{lo:g}, {hi:g}]")
                    for key in ("tendon_travel_m", "cable_travel_m"):
                        t_lo, t_hi = act.limits.get(key, (-math.inf, math.inf))
                        if max_travel_m is not None and key == "tendon_travel_m":
                            t_hi = min(t_hi, max_travel_m)
                        travel = c * per
                        if not t_lo - 1e-12 <= travel <= t_hi + 1e-12:
                            raise LimitError(
                                f"{label}: '{act_name}' would travel {travel * 1000:.1f} mm, "
                                f"outside its {key} limits [{t_lo * 1000:g}, "
                                f"{t_hi * 1000:g}] mm")
                pending = (values, k)
            elif name == "speeds":
                for (act_name, _per, _speed, (lo, hi), _a), v in zip(motion, values,
                                                                      strict=False):
                    if not lo <= v <= hi:
                        raise LimitError(f"{label}: speed {v:g} for '{act_name}' is outside "
                                         f"its limits [{lo:g}, {hi:g}]")
            elif name in ("calibrate_counters", "set_counters"):
                for act_name, _per, _speed, _lim, act in motion:
                    lo, hi = act.limits.get("counter_counts", (-math.inf, math.inf))
                    if not lo <= values[0] <= hi:
                        raise LimitError(f"{label}: counter value {values[0]:g} for "
                                         f"'{act_name}' is outside its limits [{lo:g}, {hi:g}]")
                position = np.full(len(motion), float(values[0]))
                pending = None
        elif msg.kind == "settle" and pending is not None:
            values, _ = pending
            allowed = msg.args["timeout_s"]
            for i, (act_name, per, speed, (lo, hi), _a) in enumerate(motion[:len(values)]):
                distance = abs(values[i] - position[i]) * per
                top = speed * max(abs(lo), abs(hi))
                need = distance / allowed if allowed > 0 else math.inf
                if need > top * (1 + 1e-9):
                    raise LimitError(
                        f"{label}: '{act_name}' must move {distance * 1000:.1f} mm within "
                        f"{allowed:g} s ({need * 1000:.1f} mm/s), faster than its motor's "
                        f"{top * 1000:.1f} mm/s at full speed: allow more time per point "
                        "(motion.point_time_s)")
            position = values.copy()
            pending = None


def _label_after(steps: list[Msg], k: int) -> str:
    for msg in steps[k:]:
        if msg.kind in ("settle", "mark") and msg.args.get("label"):
            return msg.args["label"]
    return f"step {k + 1}"


__all__ = ["MAX_PLAN_STEPS", "Msg", "acquire", "actuator_motion", "check_limits", "checkpoint",
           "collect", "command", "label", "phase", "planned_duration", "settle", "stop_stream",
           "stream"]
