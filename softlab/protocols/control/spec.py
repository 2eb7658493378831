"""The control protocol's declaration (:data:`CONTROL`: the gains and the targets, one Param
each), its file, and the checked specification a run carries (gains, schedule, limits).
"""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from softlab.errors import BadInput, LimitError
from softlab.models import ik
from softlab.params.control import GAINS, TARGET
from softlab.protocols import files as protocol_files
from softlab.protocols.control.measurement import Measurement
from softlab.protocols.runner import (
    Msg,
)
from softlab.rigs import Rig
from softlab.store import ColumnSpec

# --- the protocol, declared (its parameters: softlab.params.control) -------------------------
CONTROL = protocol_files.ProtocolSpec("control", {**GAINS, **TARGET},
                                      "PI control of tendon lengths (Sperling 2018, sec. 6.3)")


# --- the controller specification -----------------------------------------------------------
@dataclass(frozen=True)
class Gains:
    """The controller's gains (defaults, units and ranges: :data:`GAINS`)."""

    kp_per_m: float = GAINS["kp_per_m"].default
    ki_per_m_s: float = GAINS["ki_per_m_s"].default
    filter_samples: int = GAINS["filter_samples"].default
    rate_hz: float = GAINS["rate_hz"].default
    stream_rate_hz: float = GAINS["stream_rate_hz"].default
    max_speed_fraction: float = GAINS["max_speed_fraction"].default
    integral_band_m: float = GAINS["integral_band_m"].default


@dataclass(frozen=True)
class Schedule:
    """Piecewise-constant targets: ``values[j]`` (K tendons, m) from ``times[j]`` (s)."""

    times: np.ndarray      # (J,), s from the start of the control phase, times[0] == 0
    values: np.ndarray     # (J, K) tendon lengths, m

    def at(self, t: float) -> np.ndarray:
        j = int(np.searchsorted(self.times, t, side="right")) - 1
        return self.values[max(j, 0)]


@dataclass
class ControlSpec:
    """Everything the ``control`` step needs (the plan carries it)."""

    tendons: list[int]             # actuator indices controlled, 0-based
    names: list[str]               # their names
    schedule: Schedule
    duration_s: float
    gains: Gains
    measurement: Measurement
    arm: ik.TendonArm
    u_limits: np.ndarray           # (K, 2)

    def describe(self) -> dict[str, Any]:
        g = self.gains
        return {"tendons": self.names, "duration_s": self.duration_s,
                "kp_per_m": g.kp_per_m, "ki_per_m_s": g.ki_per_m_s,
                "filter_samples": g.filter_samples, "rate_hz": g.rate_hz,
                "stream_rate_hz": g.stream_rate_hz,
                "max_speed_fraction": g.max_speed_fraction,
                "integral_band_m": g.integral_band_m,
                "measurement": self.measurement.kind, "measurement_label":
                self.measurement.label, "target_times_s": self.schedule.times.tolist(),
                "target_lengths_m": self.schedule.values.tolist()}


def control_step(spec: ControlSpec) -> Msg:
    """Run the fixed-rate PI loop for ``spec.duration_s``."""
    return Msg("control", {"spec": spec})


def control_stream_specs(names: Sequence[str]) -> list[ColumnSpec]:
    specs = []
    for n in names:
        specs += [
            ColumnSpec(f"target_{n}", "m", "length", f"target length of {n}"),
            ColumnSpec(f"measured_{n}", "m", "length", f"measured length of {n} (newest)"),
            ColumnSpec(f"filtered_{n}", "m", "length", f"moving-average length of {n}"),
            ColumnSpec(f"speed_{n}", "1", "other", f"speed command of {n}, [-1, 1]"),
        ]
    specs += [
        ColumnSpec("period", "s", "time", "time since the previous tick started"),
        ColumnSpec("lateness", "s", "time", "tick start minus its due time"),
        ColumnSpec("samples_used", "1", "other", "samples that arrived since the last tick"),
    ]
    return specs


# --- protocol file and targets ---------------------------------------------------------------
@dataclass(frozen=True)
class ControlProtocol:
    """A control protocol file (``protocols/pi-step.toml``): the gains (every one, defaults
    filled in) and the targets the file (or ``--set``) gives."""

    gains: dict[str, Any]
    target: dict[str, Any]
    source: str
    rig: str | None = None


def load_protocol(path: str | os.PathLike | None,
                  overrides: dict[str, Any] | None = None) -> ControlProtocol:
    """Read a control protocol file (None: the declared defaults) with ``overrides`` (``--set``
    and the named options); unknown keys and wrong types name the file and key."""
    loaded = (protocol_files.load(CONTROL, path, overrides, default_name=CONTROL.name)
              if path is not None
              else protocol_files.declared(CONTROL, overrides))
    values = loaded.values
    return ControlProtocol({k: values[k] for k in GAINS},
                           {k: values[k] for k in TARGET if k in loaded.given},
                           loaded.where, loaded.rig)


def check_protocol_rig(proto: ControlProtocol | None, rig: Rig) -> None:
    """A protocol file written for one rig is refused on another (its gains and targets are
    that rig's): one line naming both."""
    if proto is not None and proto.rig is not None and proto.rig != rig.name:
        raise BadInput(f"{proto.source}: this protocol is for rig '{proto.rig}', but the "
                       f"device is a '{rig.name}'")


def read_targets_file(path: str | os.PathLike, tendons: int) -> Schedule:
    """Targets from a CSV file: a header, then rows ``t_s, length_m[, length_m, ...]``.

    One length column applies to every controlled tendon; otherwise one per tendon.
    """
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"targets file '{path}' does not exist")
    if b"\0" in path.read_bytes()[:4096]:
        raise BadInput(f"targets file '{path}' is not a CSV text file (an HDF5 file?)")
    rows = []
    with path.open(newline="", encoding="utf-8", errors="replace") as fh:
        reader = csv.reader(fh)
        for line_no, row in enumerate(reader, start=1):
            if not row or row[0].strip().startswith("#"):
                continue
            try:
                rows.append([float(x) for x in row])
            except ValueError:
                if line_no == 1 or not rows:
                    continue  # the header
                raise BadInput(f"{path}: line {line_no}: expected numbers, got {row}") from None
    if not rows:
        raise BadInput(f"{path}: no target rows (expected t_s, length_m, ...)")
    widths = {len(r) for r in rows}
    if len(widths) != 1 or (widths.pop() - 1) not in (1, tendons):
        raise BadInput(f"{path}: every row needs t_s and 1 or {tendons} length(s)")
    table = np.array(rows)
    return _schedule(table[:, 0], table[:, 1:], tendons, str(path))


def schedule_from_rows(rows, tendons: int, source: str) -> Schedule:
    """Targets from rows ``[t_s, length_m, ...]`` (a protocol file's ``target.sequence``)."""
    seq = np.asarray(rows, dtype=float) if rows and len({len(r) for r in rows}) == 1 else None
    if seq is None or seq.ndim != 2 or seq.shape[1] < 2:
        raise BadInput(f"{source}: target.sequence must be [[t_s, length_m, ...], ...]")
    return _schedule(seq[:, 0], seq[:, 1:], tendons, source)


def _schedule(times, values, tendons: int, source: str) -> Schedule:
    times = np.asarray(times, dtype=float)
    values = np.asarray(values, dtype=float).reshape(len(times), -1)
    if values.shape[1] == 1 and tendons > 1:
        values = np.repeat(values, tendons, axis=1)
    if times[0] != 0.0:
        raise BadInput(f"{source}: the first target must start at t = 0 s, got {times[0]:g}")
    if np.any(np.diff(times) <= 0):
        raise BadInput(f"{source}: target times must increase")
    return Schedule(times, values)


def sequence_schedule(lengths: Sequence[float], hold_s: float, tendons: int) -> Schedule:
    """Targets held ``hold_s`` each, in order (``--targets L1,L2,...``)."""
    if not hold_s > 0:
        raise BadInput(f"--hold must be more than 0 s, got {hold_s:g}")
    times = np.arange(len(lengths)) * hold_s
    return _schedule(times, np.asarray(lengths, float)[:, None], tendons, "--targets")


def step_schedule(initial: np.ndarray, step_m: float | None, length_m: float | None,
                  step_at_s: float) -> Schedule:
    """Hold ``initial`` (K,) until ``step_at_s``, then ``initial + step_m`` (or ``length_m``)."""
    initial = np.asarray(initial, dtype=float)
    final = initial + step_m if length_m is None else np.full_like(initial, length_m)
    if step_at_s <= 0:
        return Schedule(np.array([0.0]), final[None, :])
    return Schedule(np.array([0.0, step_at_s]), np.vstack([initial, final]))


def check_targets(spec: ControlSpec) -> None:
    """Every target length must lie within the tendon's travel (and counter) limits."""
    for name, value in [("--duration", spec.duration_s), ("targets", spec.schedule.values),
                        *vars(spec.gains).items()]:  # NaN and infinities: never a setting
        if not np.all(np.isfinite(np.asarray(value, float))):
            shown = value if np.ndim(value) == 0 else "NaN or infinity"
            words = "a finite number" if np.ndim(value) == 0 else "finite numbers"
            raise BadInput(f"{name} must be {words}, got {shown}")
    if spec.duration_s > 1e7:
        raise BadInput(f"--duration must be at most 1e7 s, got {spec.duration_s:g}")
    arm = spec.arm
    for j, row in enumerate(spec.schedule.values):
        for i, tendon in enumerate(spec.tendons):
            length = row[i]
            travel = arm.rest_length - length
            lo, hi = arm.travel_limits[tendon]
            if not lo - 1e-12 <= travel <= hi + 1e-12:
                what = (f"target {j + 1} ({length * 1000:.2f} mm at "
                        f"{spec.schedule.times[j]:g} s) for {spec.names[i]}")
                if travel < lo:
                    raise LimitError(
                        f"{what} is out of reach: longer than the slack arm's "
                        f"{arm.rest_length * 1000:.1f} mm (a tendon can pull, not push; a "
                        "negative --step pulls it in)")
                raise LimitError(
                    f"{what} is out of reach: it needs {travel * 1000:.1f} mm of tendon "
                    f"travel, beyond the limit {hi * 1000:.1f} mm")
    if not spec.duration_s > 0:
        raise BadInput(f"--duration must be more than 0 s, got {spec.duration_s:g}")
    for name, param in GAINS.items():
        param.coerce(getattr(spec.gains, name), name)


def parse_tendons(text: str | Sequence[int], arm: ik.TendonArm) -> list[int]:
    """'1', '1,3' or 'all' -> 0-based actuator indices (tendons numbered from 1)."""
    if isinstance(text, str):
        if text.strip().lower() == "all":
            return list(range(len(arm.names)))
        try:
            numbers = [int(x) for x in text.split(",") if x.strip()]
        except ValueError:
            raise BadInput(f"--tendon must be numbers like 1 or 1,2,3 or 'all', got "
                           f"'{text}'") from None
    else:
        numbers = [int(x) for x in text]
    if not numbers:
        raise BadInput("--tendon names no tendon")
    for n in numbers:
        if not 1 <= n <= len(arm.names):
            raise BadInput(f"--tendon {n}: the rig has tendons 1 to {len(arm.names)} "
                           f"({', '.join(arm.names)})")
    if len(set(numbers)) != len(numbers):
        raise BadInput(f"--tendon names a tendon twice: '{text}'")
    return [n - 1 for n in numbers]


def make_spec(device_rig: Rig, tendons: list[int], schedule_or_initial, *, duration_s: float,
              gains: Gains, measurement: Measurement, arm: ik.TendonArm) -> ControlSpec:
    lo = np.maximum(arm.speed_limits[tendons, 0], -gains.max_speed_fraction)
    hi = np.minimum(arm.speed_limits[tendons, 1], gains.max_speed_fraction)
    spec = ControlSpec(tendons, [arm.names[i] for i in tendons], schedule_or_initial,
                       duration_s, gains, measurement, arm, np.column_stack([lo, hi]))
    check_targets(spec)
    return spec

