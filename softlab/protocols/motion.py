"""Motion limits shared by the moving protocols (``move``, ``growing-steering``).

Per counted actuator, the travel per count and the top speed (:func:`actuator_motion`); the
whole-plan check of every ``targets``/``speeds``/counter command and the speed each move needs
against the rig's limits (:func:`check_plan`); the time to allow for a move (:func:`auto_time`).
A shared module of the protocol layer (``tests/test_layers.py``): protocols import it, not each
other.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from softlab.errors import LimitError
from softlab.protocols.runner import Msg
from softlab.rigs import Rig


def actuator_motion(rig: Rig):
    """Per counted actuator: (name, travel per count m, max speed m/s, speed limits)."""
    out = []
    for a in rig.actuators:
        p = a.parameters or {}
        if "counts_per_rev" not in p or "spool_radius_m" not in p:
            continue
        per = 2 * math.pi * p["spool_radius_m"] / p["counts_per_rev"]
        speed = p.get("max_speed_rad_per_s", math.inf) * p["spool_radius_m"]
        out.append((a.name, per, speed, a.limits.get("speed_fraction", (-1.0, 1.0)), a))
    return out


def check_plan(steps: list[Msg], rig: Rig, start_counts: Sequence[float],
               max_travel_m: float | None = None) -> None:
    """Check every actuator command of a collected plan against the rig's limits.

    * ``targets``: each counter within ``counter_counts``, its travel within
      ``tendon_travel_m`` / ``cable_travel_m`` (and ``max_travel_m``);
    * the speed each ``targets`` step needs: the largest counter change over the time its
      following ``settle`` allows must not exceed the motor's full speed (rig parameter
      ``max_speed_rad_per_s`` times the spool radius, times the ``speed_fraction`` limit);
    * ``speeds``: within ``speed_fraction``; ``calibrate_counters``/``set_counters``: the
      value within ``counter_counts``.

    Raises LimitError naming the step's label (the following ``settle``'s) and the actuator.
    """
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


def auto_time(distance_counts: np.ndarray, motion) -> float:
    """Time to allow for a move: the slowest actuator at full speed, x 1.5, plus 1 s."""
    need = 0.0
    for i, (_name, per, speed, (lo, hi), _a) in enumerate(motion[:len(distance_counts)]):
        top = speed * max(abs(lo), abs(hi))
        need = max(need, abs(distance_counts[i]) * per / top if top > 0 else math.inf)
    return 1.5 * need + 1.0


__all__ = ["actuator_motion", "auto_time", "check_plan"]
