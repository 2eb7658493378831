"""Rig look-ups the estimators share: which channels are which, where the tracked points are.

Every failure is a one-line :class:`~softlab.errors.BadInput` naming the rig, the model and what
is missing, so ``softlab estimate --model X`` on an unsuitable rig says why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from softlab.errors import BadInput
from softlab.rigs import Channel, Rig

AXES = ("x", "y", "z")


@dataclass(frozen=True)
class TrackedPoint:
    """A ground-truth point: truth columns ``f"{name}_x"`` (``_y``, ``_z``).

    position_m : arc length from the base, or None for the tip (the whole length)
    axes : which of x, y, z the tracker reports (a planar rig has no z)
    """

    name: str
    position_m: float | None
    axes: tuple[str, ...]


def tracked_points(rig: Rig) -> list[TrackedPoint]:
    """The points the rig's truth channels track, in the rig's order."""
    found: dict[str, dict] = {}
    for c in rig.truth:
        stem, _, axis = c.name.rpartition("_")
        if not stem or axis not in AXES or c.kind != "position":
            continue
        entry = found.setdefault(stem, {"axes": [], "position": c.position_m})
        entry["axes"].append(axis)
    return [TrackedPoint(name, info["position"], tuple(a for a in AXES if a in info["axes"]))
            for name, info in found.items()]



def truth_points(rig: Rig, names, truth: dict, lo: int = 0, hi: int | None = None) -> np.ndarray:
    """(hi - lo, M, 3) true positions of the points ``names`` from the truth columns
    (``NAME_x``...), rows ``lo:hi``; NaN where a point is not tracked, 0 for the axis a planar
    rig does not have."""
    if hi is None:
        hi = len(next(iter(truth.values()))) if truth else 0
    out = np.full((hi - lo, len(names), 3), np.nan)
    known = {p.name: p for p in tracked_points(rig)}
    for j, name in enumerate(names):
        point = known.get(name)
        if point is None:
            continue
        for k, axis in enumerate("xyz"):
            column = f"{name}_{axis}"
            if column in truth:
                out[:, j, k] = truth[column][lo:hi]
            elif axis not in point.axes:
                out[:, j, k] = 0.0   # a planar rig: z = 0 on both sides
    return out


def column(samples: dict, name: str, model: str) -> np.ndarray:
    """A sensor column as float64, or a BadInput naming the missing channel."""
    if name not in samples:
        raise BadInput(f"model '{model}': the recording has no channel '{name}'")
    return np.asarray(samples[name], dtype=float)


def geometry(rig: Rig, key: str, model: str) -> float:
    if key not in rig.geometry:
        raise BadInput(f"model '{model}' does not apply to rig '{rig.name}': its geometry has no "
                       f"'{key}'")
    return float(rig.geometry[key])


def sample_count(samples: dict) -> int:
    for key in ("t", "seq"):
        if key in samples:
            return len(samples[key])
    return min((len(v) for v in samples.values()), default=0)


@dataclass(frozen=True)
class PlanarSensors:
    """The LVPCC sensor set of a planar rig (Sorensen & Killpack's M1, M2, alpha)."""

    base_length: Channel   # M1, from the base over P1 h
    tip_length: Channel    # M2, from the tip back over P2 h
    tip_angle: Channel     # alpha
    length: float          # h, m
    offset: float          # r, m
    fraction1: float       # P1
    fraction2: float       # P2


def tip_angle_channel(rig: Rig, model: str) -> tuple[Channel, float]:
    """The one angle channel at the tip of a planar rig, and the rig's length."""
    length = geometry(rig, "length_m", model)
    angles = [c for c in rig.channels if c.kind == "angle"]
    at_tip = [c for c in angles if c.position_m is not None
              and math.isclose(c.position_m, length, abs_tol=1e-9)]
    if len(angles) != 1 or len(at_tip) != 1:
        raise BadInput(f"model '{model}' does not apply to rig '{rig.name}': it needs one tip "
                       "angle channel (kind 'angle' at position_m = length_m) on a planar rig")
    return at_tip[0], length


def planar_sensors(rig: Rig, model: str) -> PlanarSensors:
    """M1, M2 and alpha with the geometry they need, or a BadInput saying what is missing."""
    angle, length = tip_angle_channel(rig, model)
    lengths = [c for c in rig.channels if c.kind == "length" and c.position_m is not None]
    base = [c for c in lengths if math.isclose(c.position_m, 0.0, abs_tol=1e-9)]
    tip = [c for c in lengths if math.isclose(c.position_m, length, abs_tol=1e-9)]
    if len(base) != 1 or len(tip) != 1:
        raise BadInput(f"model '{model}' does not apply to rig '{rig.name}': it needs two length "
                       "sensors, one anchored at the base (position_m = 0) and one at the tip")
    return PlanarSensors(base[0], tip[0], angle, length,
                         geometry(rig, "sensor_offset_m", model),
                         geometry(rig, "sensor1_fraction_ratio", model),
                         geometry(rig, "sensor2_fraction_ratio", model))


def planar_points(rig: Rig, model: str, length: float) -> tuple[list[str], np.ndarray]:
    """Names and arc-length fractions of the tracked points of a planar rig (tip: 1)."""
    points = tracked_points(rig)
    names = [p.name for p in points]
    fractions = np.array([1.0 if p.position_m is None else p.position_m / length
                          for p in points], dtype=float)
    if np.any((fractions < 0) | (fractions > 1 + 1e-12)):
        raise BadInput(f"rig '{rig.name}': a tracked point lies beyond the length {length:g} m")
    return names, np.clip(fractions, 0.0, 1.0)


def planar_to_points(xy: np.ndarray, y: np.ndarray | None = None) -> np.ndarray:
    """(..., 2) planar points to (..., 3) with z = 0 (NaN where the point is unknown); or,
    with ``y``, the points of x = ``xy`` and y given apart (no stacked copy of them first)."""
    x, y = (xy[..., 0], xy[..., 1]) if y is None else (xy, y)
    out = np.zeros(x.shape + (3,))
    out[..., 0], out[..., 1] = x, y
    if not (np.isfinite(x.sum()) and np.isfinite(y.sum())):  # rare: find the unknown points
        out[..., 2] = np.where(np.isfinite(x) & np.isfinite(y), 0.0, np.nan)
    return out
