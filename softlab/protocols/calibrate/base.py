"""What every calibration protocol shares: bounded counts, the declaration (ProtocolDef), a loaded
protocol, the rig's tendons and sensors, reading a calibration session back (Recording) and
the per-sensor report rows.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from softlab.errors import BadInput
from softlab.numerics.calibration import (
    Calibration,
    CalibrationError,
)
from softlab.params import Param
from softlab.params import calibrate as declared_params
from softlab.protocols import files as protocol_files
from softlab.protocols.runner import (
    RunResult,
)
from softlab.rigs import Rig

# --- protocol files -----------------------------------------------------------------------------
#: Counts are bounded so that no protocol file can ask for an absurd plan (memory, hours); the
#: parameters of every calibration protocol are declared in softlab.params.calibrate.
MAX_CYCLES, MAX_STEPS, RATE = declared_params.MAX_CYCLES, declared_params.MAX_STEPS, \
    declared_params.RATE
_pos, _nonneg = declared_params._pos, declared_params._nonneg


@dataclass(frozen=True)
class ProtocolDef(protocol_files.ProtocolSpec):
    """A calibration protocol: its declaration (parameters in the file's ``[parameters]``),
    what the rig must offer (``rig_kind``: "tendon", "tensile", "isupport"), its plan
    ``plan(params, rig)`` and its fit ``analyse(recording, params)``."""

    rig_kind: str = ""


def _declared(name: str, params: Mapping[str, Param], rig_kind: str, title: str, plan_,
              analyse_) -> ProtocolDef:
    return ProtocolDef(name, {k: replace(p, section="parameters") for k, p in params.items()},
                       title, plan_, analyse_, rig_kind=rig_kind)


@dataclass
class Protocol:
    """A protocol file, validated: its name, rig and parameters (defaults filled in)."""

    name: str
    params: dict[str, Any]
    rig: str | None = None
    title: str = ""
    path: Path | None = None

    @property
    def definition(self) -> ProtocolDef:
        from softlab.protocols.calibrate import PROTOCOLS  # the package's registry

        return PROTOCOLS[self.name]


# --- plans ----------------------------------------------------------------------------------
def _tendons(rig: Rig):
    return [a for a in rig.actuators if a.kind in ("tendon-motor", "cable-motor")]


def _sensors(rig: Rig, params: Mapping[str, Any]) -> list[str]:
    names = list(params.get("sensors") or [c.name for c in rig.channels
                                            if c.kind == "resistance"])
    for n in names:
        ch = rig.channel(n)
        if ch.kind != "resistance":
            raise BadInput(f"channel '{n}' of rig '{rig.name}' is a {ch.kind}, not a resistance")
    if not names:
        raise BadInput(f"rig '{rig.name}' has no resistance channels to calibrate")
    return names


# --- running ----------------------------------------------------------------------------------
@dataclass
class Outcome:
    """What a calibration run gives: the run, the calibration (None if it failed), a report."""

    result: RunResult
    session: Path
    calibration: Calibration | None = None
    report: dict[str, Any] = field(default_factory=dict)
    error: BaseException | None = None


def _open_rw(path):
    from softlab.store import open_h5_update

    return open_h5_update(path)


# --- analysis ---------------------------------------------------------------------------------
@dataclass
class Recording:
    """The columns and phase events of a calibration session."""

    rig: Rig
    t: np.ndarray
    columns: dict[str, np.ndarray]
    events: list[tuple[float, str, dict]]
    url: str = ""

    def phases(self, name: str) -> list[tuple[float, float, dict]]:
        """(start, end, info) of every ``phase`` event called ``name``; a phase ends where the
        next phase starts (or the recording ends)."""
        starts = [(t, info) for t, kind, info in self.events if kind == "phase"]
        out = []
        for i, (t, info) in enumerate(starts):
            if info.get("name") != name:
                continue
            end = starts[i + 1][0] if i + 1 < len(starts) else math.inf
            out.append((t, end, info))
        return out

    def window(self, start: float, end: float) -> np.ndarray:
        return (self.t >= start) & (self.t < end)


def read_recording(path: Path) -> Recording:
    from softlab.store import SessionReader

    with SessionReader(path) as reader:
        rig = reader.rig()
        samples = reader.stream("samples")
        n = len(samples["t"])
        columns = dict(samples)
        if reader.has_stream("truth"):  # the tracker's channels, at the samples' times
            truth = reader.truth_on_samples(stop=n)
            m = min([n, *(len(v) for v in truth.values())])
            columns = {k: v[:m] for k, v in columns.items()}
            columns.update({k: v[:m] for k, v in truth.items()})
        events = reader.events()
        url = reader.attr("device_url", "")
    rec = Recording(rig, columns["t"], columns, events, url)
    tracker_reference_lengths(rec, [c.name for c in rig.channels if c.kind == "resistance"
                                    and c.radius_m is not None and c.angle_rad is not None])
    return rec


def _reference(rig: Rig, sensors: list[str], params: Mapping[str, Any],
               recording: Recording) -> dict[str, str | None]:
    given = dict(params.get("reference") or {})
    only_sim = set(rig.simulator_truth_names)
    lengths = [c.name for c in rig.truth if c.kind == "length" and c.name not in only_sim]
    out: dict[str, str | None] = {}
    for i, s in enumerate(sensors):
        ref = given.get(s)
        if ref is None and len(lengths) == len(sensors):
            ref = lengths[i]
        elif ref is None and len(lengths) == 1:
            ref = lengths[0]
        if ref in rig.simulator_truth_names:
            raise CalibrationError(f"reference '{ref}' for sensor '{s}' is a channel only the "
                                   "simulator has (source = \"simulator\" in the rig): leave "
                                   "'reference' out to use the tracker")
        if ref is not None and ref not in recording.columns:
            raise CalibrationError(f"reference channel '{ref}' for sensor '{s}' is not in the "
                                   "recording")
        out[s] = ref
    return out


#: What a sensor's reference length is called when it comes from the tracker's tip.
TIP_REFERENCE = "tracker tip, constant-curvature kinematics"


def tracker_reference_lengths(rec: Recording, sensors: list[str]) -> dict[str, str]:
    """Each sensor's length from the tracked tip (and base, where the rig tracks one) through
    the arm's kinematics (Sperling 2018 sec. 6.1;
    :func:`softlab.models.ik.sensor_lengths_from_tracker`), added to the recording's columns;
    {sensor: its column}. Empty without a tracked tip."""
    from softlab.models.ik import sensor_lengths_from_tracker

    cols = rec.columns
    if not all(f"tip_{a}" in cols for a in "xyz"):
        return {}
    tip = np.column_stack([cols[f"tip_{a}"] for a in "xyz"])
    base = (np.column_stack([cols[f"base_{a}"] for a in "xyz"])
            if all(f"base_{a}" in cols for a in "xyz") else None)
    quat = (np.column_stack([cols[f"base_{a}"] for a in ("qx", "qy", "qz", "qw")])
            if all(f"base_{a}" in cols for a in ("qx", "qy", "qz", "qw")) else None)
    chans = [rec.rig.channel(s) for s in sensors]
    if any(c.radius_m is None or c.angle_rad is None for c in chans):
        return {}
    lengths = sensor_lengths_from_tracker(tip, np.array([c.radius_m for c in chans]),
                                          np.array([c.angle_rad for c in chans]), base, quat)
    out = {}
    for i, s in enumerate(sensors):
        cols[f"{s}_reference_length"] = lengths[:, i]
        out[s] = f"{s}_reference_length"
    return out


def sensor_rows(cal: Calibration) -> list[dict[str, Any]]:
    """The per-sensor rows of ``softlab calibrate --json``."""
    rows = []
    for s in cal.sensors:
        q = s.quality
        rows.append({"sensor": s.sensor, "kind": s.kind, "coefficients": s.coefficients(),
                     "r2": q.get("r2"), "residual_rmse_m": q.get("residual_rmse_m"),
                     "range": s.range, "reference": s.reference,
                     **{k: v for k, v in q.items() if k not in ("r2", "residual_rmse_m")}})
    return rows

