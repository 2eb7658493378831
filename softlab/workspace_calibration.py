"""A stretch-sensor calibration that covers the tendon arm's working space (``sperling-workspace``).

Seed 003's Algorithm 2 (``sperling-cycles``) steps all three tendons together: the arm only
shortens, straight, and the sensors see 187-200 mm of length, while a bent arm (the thesis's
circle) stretches the sensors on its outer side and shortens those on its inner side. This
protocol steps **each tendon alone, then each pair** (``groups``), from released up to
``c_max_counts`` and back, in ``steps`` steps per direction, the other tendons held released;
at every step it waits ``settle_s`` and reads for ``read_s`` (a ``read`` phase with ``cycle``,
``step``, ``counter``, ``direction`` and ``group``), exactly as Algorithm 2 reads, so the same
analysis fits each sensor's length(resistance) (3rd order; the first cycle discarded).

``c_max_counts`` (170 by default on the simulated arm) bends the arm enough to stretch the outer
sensors to about 207 mm while keeping the inner ones taut (a slack sensor reads the same
resistance at any length and cannot be calibrated; beyond about 190 counts of one tendon the
sensor beside it goes slack).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from typing import Any

from softlab.errors import BadInput

DEFAULT_GROUPS = ["1", "2", "3", "1+2", "2+3", "1+3"]


def parse_groups(groups: Sequence[str], tendons: int) -> list[list[int]]:
    """``["1", "2+3"]`` -> ``[[0], [1, 2]]`` (0-based), checked against the tendon count."""
    out = []
    for g in groups:
        try:
            members = [int(v) - 1 for v in str(g).split("+")]
        except ValueError:
            raise BadInput(f"groups: '{g}' is not tendon numbers joined by + (e.g. 1, 2+3)"
                           ) from None
        if not members or any(m < 0 or m >= tendons for m in members) or len(set(members)) != \
                len(members):
            raise BadInput(f"groups: '{g}' names tendons outside 1..{tendons} (or twice)")
        out.append(members)
    if not out:
        raise BadInput("groups: no tendon group to step")
    return out


def workspace_levels(p: Mapping[str, Any]) -> tuple[list[float], list[float]]:
    """Counter levels of one group: up from 0 to c_max, then back down to 0."""
    up = [p["c_max_counts"] * k / p["steps"] for k in range(p["steps"] + 1)]
    return up, up[::-1][1:]


def workspace_plan(p: Mapping[str, Any], rig, tendons: int) -> Iterator:
    from softlab.protocols.runner import acquire, command, phase, stop_stream, stream

    groups = parse_groups(p.get("groups") or DEFAULT_GROUPS, tendons)
    up, down = workspace_levels(p)
    yield phase("calibrate", protocol="sperling-workspace", cycles=p["cycles"],
                steps=p["steps"], groups=list(p.get("groups") or DEFAULT_GROUPS))
    yield stream(p["rate_hz"])
    for cycle in range(p["cycles"]):
        yield phase("cycle", cycle=cycle)
        step = 0
        for members in groups:
            label = "+".join(str(m + 1) for m in members)
            for direction, levels in (("pull", up), ("release", down)):
                for level in levels:
                    counts = [0] * tendons
                    for m in members:
                        counts[m] = int(round(level))
                    yield command("targets", *counts)
                    yield acquire(p["settle_s"])
                    yield phase("read", cycle=cycle, step=step, counter=int(round(level)),
                                direction=direction, group=label)
                    yield acquire(p["read_s"])
                    step += 1
    if p["release_at_end"]:
        yield phase("release")
        yield command("targets", *([0] * tendons))
        yield acquire(p["settle_s"])
    yield stop_stream()





#: A sensor this close to its rest length may already be slack (the rig's value is assumed).
SLACK_MARGIN_M = 0.0005


def taut_reads(lengths, slack_length_m: float, rig) -> Any:
    """Which reads (reference lengths, m) a sensor was taut for: longer than ``slack_length_m``,
    or, when that is 0, than the rig's ``sensor_rest_length_m`` + 0.5 mm (all, without one).

    A slack sensor reads the same resistance at any length: its reads would bend the fit.
    """
    import numpy as np

    lengths = np.asarray(lengths, dtype=float)
    limit = float(slack_length_m)
    if limit <= 0:
        rest = rig.geometry.get("sensor_rest_length_m")
        if rest is None:
            return np.ones(lengths.shape, bool)
        limit = float(rest) + SLACK_MARGIN_M
    return lengths > limit


__all__ = ["DEFAULT_GROUPS", "SLACK_MARGIN_M", "parse_groups", "taut_reads", "workspace_levels",
           "workspace_plan"]
