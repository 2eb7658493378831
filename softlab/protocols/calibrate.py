"""``softlab calibrate``: the calibration protocols of the papers, as plans for the Runner.

Every protocol is a TOML file in ``protocols/`` (``protocol = NAME`` and a ``[parameters]``
table, SI keys with unit suffixes) and runs in two halves:

1. a **plan** (a generator of Runner steps) that moves the rig and marks, with ``phase`` events,
   the stretches of the recording that the analysis uses. The whole plan is checked against the
   rig's limits before anything moves (:func:`check_plan`);
2. an **analysis** of the session file the Runner wrote (samples, ground truth, events), which
   fits the curves, builds a :class:`~softlab.numerics.calibration.Calibration` and a report.
   Because it reads only the session, the same analysis runs on a recording replayed with
   ``--device replay://RUN.h5``.

Protocols:

``sperling-cycles`` (seed 003, Algorithm 2)
    For N cycles, step every motor together from ``c_max`` down to 0 and back up in N_steps
    (``t`` targets), wait for settling, then read the resistances and the reference lengths
    (EM tracker; the simulator's ``sensor_length*``) over a window. Discard the first cycle
    (Mullins effect) and fit a 3rd-order length(resistance) per sensor. Reports R², residual
    RMSE, and the resistance range of every cycle (the decay of the thesis's Fig. 6.1).
``electrolycra-load-unload`` (seed 002 §II.B, §III.A, Table I)
    Cyclic ramps of the tensile tester to 50 % strain at several crosshead speeds; the first cycle
    of each speed excluded; resistances low-passed by a zero-phase FIR (``fir1`` + ``filtfilt``);
    load and unload data averaged over the cycles, then over speeds, then over the specimens, on a
    common strain grid; each branch restricted to where it is monotonic; a 4th-order load curve
    and a linear unload curve of the strain against R/R0, as Table I.
``isupport-pattern1``, ``isupport-pattern2``, ``isupport-babbling`` (seed 002 §II.C)
    A tare at rest, then the paper's activation patterns (or random pressures at 10 Hz) on the
    I-Support module. The strips' calibration is transferred from the material curves (Table I
    from the rig file, or a tensile calibration file) with each strip's R0 from the tare, and
    stored in the session, ready for ``softlab estimate --model cc``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from softlab.device.base import Device
from softlab.errors import BadInput
from softlab.formats.calibration import load_calibration, write_group
from softlab.numerics import metrics
from softlab.numerics.calibration import (
    Calibration,
    CalibrationError,
    Curve,
    SensorCalibration,
    channel_fingerprint,
    fit_curve,
    monotonic_span,
    quality,
    zero_phase_lowpass,
)
from softlab.numerics.isupport import OUTPUT_FILTER_HZ, filter_estimate, sample_rate
from softlab.params import STREAM_RATE, Param, parse_value
from softlab.protocols import files as protocol_files
from softlab.protocols.runner import (
    Msg,
    Runner,
    RunResult,
    Subscriber,
    acquire,
    check_limits,
    collect,
    command,
    phase,
    stop_stream,
    stream,
)
from softlab.protocols.session import create_session
from softlab.rigs import Rig

MM_PER_MIN = 1.0 / 60000.0  # m/s


# --- protocol files -----------------------------------------------------------------------------
#: Counts are bounded so that no protocol file can ask for an absurd plan (memory, hours).
MAX_CYCLES = 1000
MAX_STEPS = 10_000
RATE = STREAM_RATE


def _pos(default, unit: str, doc: str, max: float | None = None) -> Param:
    return Param(float, default, unit=unit, doc=doc, min=0, min_open=True, max=max)


def _nonneg(default, unit: str, doc: str, max: float | None = None) -> Param:
    return Param(float, default, unit=unit, doc=doc, min=0, max=max)


SPERLING_PARAMS: dict[str, Param] = {
    "cycles": Param(int, 5, unit="1", doc="N_cycles: sweeps down and up", min=2,
                    max=MAX_CYCLES),
    "steps": Param(int, 10, unit="1", doc="N_steps: steps from c_max to 0", min=1,
                   max=MAX_STEPS),
    "c_max_counts": _pos(120.0, "count", "the counter all motors start each cycle from",
                         max=1e7),
    "settle_s": _nonneg(3.0, "s", "wait after each step before reading", max=3600),
    "read_s": _pos(1.0, "s", "reading window at each step (averaged)", max=3600),
    "rate_hz": RATE,
    "discard_cycles": Param(int, 1, unit="1", doc="leading cycles left out of the fit "
                            "(Mullins effect)", min=0, max=MAX_CYCLES),
    "degree": Param(int, 3, unit="1", doc="polynomial degree of length(resistance)", min=1,
                    max=9),
    "monotonic_tolerance_m": _nonneg(1e-4, "m", "largest backward run of a fit tolerated",
                                     max=1),
    "min_span_m": _nonneg(1e-3, "m", "a sensor whose reference length spans less never moved",
                          max=1),
    "release_at_end": Param(bool, True, doc="move every motor back to 0 at the end"),
    "sensors": Param("strings", [], doc="sensor channels (default: every resistance channel)",
                     max_items=64),
    "reference": Param("table", {}, doc="{sensor: truth channel} (default: length truth by "
                       "order)"),
}

TENSILE_PARAMS: dict[str, Param] = {
    "speeds_m_per_s": Param("floats", [200 * MM_PER_MIN, 300 * MM_PER_MIN, 400 * MM_PER_MIN,
                                       500 * MM_PER_MIN], unit="m/s", doc="crosshead speeds",
                            min=0, min_open=True, max=1.0, min_items=1, max_items=100),
    "cycles": Param(int, 5, unit="1", doc="cycles per speed", min=2, max=MAX_CYCLES),
    "max_strain_ratio": Param(float, 0.5, unit="1", doc="peak strain of each cycle", min=0,
                              min_open=True, max=1.0),
    "discard_cycles": Param(int, 1, unit="1", doc="leading cycles of each speed left out",
                            min=0, max=MAX_CYCLES),
    "rest_s": _pos(2.0, "s", "rest before the first cycle (R0)", max=3600),
    "rate_hz": RATE,
    "filter_numtaps": Param(int, 11, unit="1", doc="FIR taps (fir1 order 10; 1: no filter)",
                            min=1, max=1001),
    "filter_cutoff_ratio": Param(float, 0.1, unit="1", doc="normalized cut-off (1 = Nyquist)",
                                 min=0, max=1, min_open=True, max_open=True),
    "load_degree": Param(int, 4, unit="1", doc="degree of the load curve", min=1, max=9),
    "unload_degree": Param(int, 0, unit="1", doc="degree of the unload curve; 0: the lowest "
                           "of 1..4 whose R² reaches unload_min_r2 (Table I's linear where the "
                           "data are)", min=0, max=9),
    "unload_min_r2": Param(float, 0.99, unit="1", doc="auto unload degree: the R² to reach",
                           min=0, min_open=True, max=1),
    "grid_points_count": Param(int, 101, unit="1", doc="strain grid of the averaged curves",
                               min=10, max=100_000),
    "min_slope_ratio": _nonneg(0.05, "1", "|d(R/R0)/d(strain)| below this counts as flat"),
    "dead_band_ratio": _nonneg(0.005, "1", "change of R/R0 that counts as a reversal"),
    "monotonic_tolerance_ratio": _nonneg(0.002, "1", "largest backward run (strain) "
                                         "tolerated"),
    "length_source": Param(str, "crosshead", doc="the channel giving the specimens' "
                           "extension"),
    "sensors": Param("strings", [], doc="specimen channels (default: every resistance "
                     "channel)", max_items=64),
    "reference": Param("table", {}, doc="{sensor: truth channel} (default: the length truth)"),
}

ISUPPORT_PARAMS: dict[str, Param] = {
    "max_pressure_pa": _pos(400000.0, "Pa", "100 % pressure of the patterns", max=1e7),
    "levels_ratio": Param("floats", [0.5, 1.0, 0.5], unit="1", doc="pattern steps, fractions "
                          "of the maximum", min=0, max=1, min_items=1, max_items=1000),
    "holds_s": Param("floats", [2.0, 4.0, 2.0], unit="s", doc="how long each step is held",
                     min=0, max=3600, min_items=1, max_items=1000),
    "rest_s": _nonneg(2.0, "s", "rest at 0 after each activation", max=3600),
    "repeats": Param(int, 3, unit="1", doc="repetitions of the pattern", min=1,
                     max=MAX_CYCLES),
    "duration_s": _pos(1200.0, "s", "babbling: length of the random activation", max=86400),
    "command_rate_hz": _pos(10.0, "Hz", "babbling: command updates per second", max=1000),
    "command_seed": Param(int, 0, unit="1", doc="babbling: seed of the random commands",
                          min=0, max=2**63 - 1),
    "tare_s": _pos(3.0, "s", "rest at the start, giving each strip's R0", max=3600),
    "rate_hz": RATE,
    "material": Param(str, "", doc="material curves: a tensile calibration file (required), "
                      "or 'rig' for Table I"),
    "dead_band_ratio": _nonneg(0.005, "1", "change of R/R0 that counts as a reversal"),
    "slack_band_ratio": _nonneg(0.01, "1", "plain strips within this of R0 read as slack"),
    "filter_numtaps": Param(int, 11, unit="1", doc="FIR taps of the prefilter (1: none)",
                            min=1, max=1001),
    "filter_cutoff_ratio": Param(float, 0.1, unit="1", doc="normalized cut-off of the "
                                 "prefilter", min=0, max=1, min_open=True, max_open=True),
}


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


#: sperling-workspace (workspace_plan, below): each tendon alone, then in pairs.
WORKSPACE_PARAMS: dict[str, Param] = {
    **SPERLING_PARAMS,
    "cycles": Param(int, 2, unit="1", doc="passes over every group (the first is discarded)",
                    min=2, max=MAX_CYCLES),
    "steps": Param(int, 6, unit="1", doc="steps from 0 up to c_max (and back)", min=1,
                   max=MAX_STEPS),
    "c_max_counts": _pos(170.0, "count", "the counter a group's tendons are pulled to",
                         max=1e7),
    "groups": Param("strings", ["1", "2", "3", "1+2", "2+3", "1+3"],
                    doc="tendons stepped together, one group at a time (1, 2+3, ...)",
                    min_items=1, max_items=64),
    "slack_length_m": _nonneg(0.0, "m", "reads of a sensor shorter than this are slack and "
                              "left out (0: the rig's sensor_rest_length_m + 0.5 mm)", max=10),
}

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
        return PROTOCOLS[self.name]


def load_protocol(spec: str | os.PathLike, overrides: Mapping[str, Any] | None = None
                  ) -> Protocol:
    """Read and validate a protocol file (a path, or a name from ``protocols/``).

    ``overrides`` replace parameters (CLI options); unknown keys or wrong types are BadInput
    naming the file and the key.
    """
    loaded = protocol_files.load(PROTOCOLS, spec, overrides)
    return Protocol(loaded.name, loaded.values, loaded.rig, loaded.title, loaded.path)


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


def sperling_levels(p: Mapping[str, Any]) -> tuple[list[float], list[float]]:
    """Counter levels of one cycle: down from c_max to 0, then back up to c_max."""
    down = [p["c_max_counts"] * (1 - k / p["steps"]) for k in range(p["steps"] + 1)]
    return down, down[::-1][1:]


def sperling_plan(p: Mapping[str, Any], rig: Rig) -> Iterator[Msg]:
    n = len(_tendons(rig))
    down, up = sperling_levels(p)
    yield phase("calibrate", protocol="sperling-cycles", cycles=p["cycles"], steps=p["steps"])
    yield stream(p["rate_hz"])
    for cycle in range(p["cycles"]):
        yield phase("cycle", cycle=cycle)
        for direction, levels in (("release", down), ("pull", up)):
            for step, level in enumerate(levels):
                counts = int(round(level))
                yield command("targets", *([counts] * n))
                yield acquire(p["settle_s"])
                yield phase("read", cycle=cycle, step=step, counter=counts, direction=direction)
                yield acquire(p["read_s"])
    if p["release_at_end"]:
        yield phase("release")
        yield command("targets", *([0] * n))
        yield acquire(p["settle_s"])
    yield stop_stream()


def tensile_plan(p: Mapping[str, Any], rig: Rig) -> Iterator[Msg]:
    head = rig.actuators[0]
    v_max = float(head.parameter("max_speed_m_per_s"))
    count = float(head.parameter("count_length_m"))
    gauge = float(rig.geometry_value("gauge_length_m"))
    top = gauge * p["max_strain_ratio"]
    top_counts = int(round(top / count))
    yield phase("calibrate", protocol="electrolycra-load-unload")
    yield stream(p["rate_hz"])
    yield phase("rest")
    yield acquire(p["rest_s"])
    for speed in p["speeds_m_per_s"]:
        ramp_s = top / speed + 0.05
        for cycle in range(p["cycles"]):
            yield phase("ramp", speed_m_per_s=speed, cycle=cycle, direction="load")
            yield command("speeds", speed / v_max)
            yield command("targets", top_counts)
            yield acquire(ramp_s)
            yield phase("ramp", speed_m_per_s=speed, cycle=cycle, direction="unload")
            yield command("speeds", -speed / v_max)
            yield command("targets", 0)
            yield acquire(ramp_s)
    yield phase("end")
    yield stop_stream()


def isupport_schedule(name: str, p: Mapping[str, Any]) -> list[tuple[list[float], float]]:
    """(pressures Pa, hold s) steps of an I-Support pattern, after the tare."""
    pmax = p["max_pressure_pa"]
    levels, holds = p["levels_ratio"], p["holds_s"]
    if len(levels) != len(holds):
        raise BadInput(f"levels_ratio has {len(levels)} steps but holds_s {len(holds)}")
    if name == "isupport-babbling":
        rng = np.random.default_rng([p["command_seed"], 0xBAB])
        period = 1.0 / p["command_rate_hz"]
        count = max(1, int(round(p["duration_s"] * p["command_rate_hz"])))
        commands = np.round(rng.uniform(0.0, pmax, (count, 3)))
        return [(row.tolist(), period) for row in commands]
    groups = ([[0], [1], [2], [0, 1, 2]] if name == "isupport-pattern1"
              else [[0, 1], [1, 2], [0, 2]])
    steps = []
    for _ in range(p["repeats"]):
        for group in groups:
            for level, hold in zip(levels, holds, strict=True):
                pressures = [0.0] * 3
                for i in group:
                    pressures[i] = round(level * pmax)
                steps.append((pressures, hold))
            if p["rest_s"] > 0:
                steps.append(([0.0, 0.0, 0.0], p["rest_s"]))
    return steps


def isupport_plan(name: str, p: Mapping[str, Any], rig: Rig) -> Iterator[Msg]:
    yield phase("calibrate", protocol=name)
    yield stream(p["rate_hz"])
    yield command("targets", 0, 0, 0)
    yield phase("tare")
    yield acquire(p["tare_s"])
    yield phase("pattern", pattern=name)
    for pressures, hold in isupport_schedule(name, p):
        yield command("targets", *pressures)
        yield acquire(hold)
    yield phase("end")
    yield command("targets", 0, 0, 0)
    yield acquire(0.5)
    yield stop_stream()


# --- sperling-workspace ------------------------------------------------------------------------
# A stretch-sensor calibration that covers the tendon arm's working space (``sperling-workspace``).
#
# Seed 003's Algorithm 2 (``sperling-cycles``) steps all three tendons together: the arm only
# shortens, straight, and the sensors see 187-200 mm of length, while a bent arm (the thesis's
# circle) stretches the sensors on its outer side and shortens those on its inner side. This
# protocol steps **each tendon alone, then each pair** (``groups``), from released up to
# ``c_max_counts`` and back, in ``steps`` steps per direction, the other tendons held released;
# at every step it waits ``settle_s`` and reads for ``read_s`` (a ``read`` phase with ``cycle``,
# ``step``, ``counter``, ``direction`` and ``group``), exactly as Algorithm 2 reads, so the same
# analysis fits each sensor's length(resistance) (3rd order; the first cycle discarded).
#
# ``c_max_counts`` (170 by default on the simulated arm) bends the arm enough to stretch the outer
# sensors to about 207 mm while keeping the inner ones taut (a slack sensor reads the same
# resistance at any length and cannot be calibrated; beyond about 190 counts of one tendon the
# sensor beside it goes slack).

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
    lengths = np.asarray(lengths, dtype=float)
    limit = float(slack_length_m)
    if limit <= 0:
        rest = rig.geometry.get("sensor_rest_length_m")
        if rest is None:
            return np.ones(lengths.shape, bool)
        limit = float(rest) + SLACK_MARGIN_M
    return lengths > limit


def plan(protocol: Protocol, rig: Rig) -> Iterator[Msg]:
    """The protocol's plan for ``rig``."""
    return protocol.definition.plan(protocol.params, rig)


def check_rig_for(protocol: Protocol, rig: Rig) -> None:
    """BadInput unless the rig offers what the protocol drives and reads."""
    kind = protocol.definition.rig_kind
    if protocol.rig and protocol.rig != rig.name:
        raise BadInput(f"protocol '{protocol.name}' ({protocol.path}) is written for rig "
                       f"'{protocol.rig}', and the device is a '{rig.name}'")
    if kind == "tendon" and not _tendons(rig):
        raise BadInput(f"protocol '{protocol.name}' steps tendon motors; rig '{rig.name}' has "
                       "none")
    if kind == "tensile":
        if not [a for a in rig.actuators if a.kind == "length-motor"]:
            raise BadInput(f"protocol '{protocol.name}' needs a tensile tester; rig "
                           f"'{rig.name}' has no crosshead")
        rig.geometry_value("gauge_length_m")
    if kind == "isupport":
        if len([a for a in rig.actuators if a.kind == "pressure"]) != 3:
            raise BadInput(f"protocol '{protocol.name}' drives three pressure actuators; rig "
                           f"'{rig.name}' does not have them")
    _sensors(rig, protocol.params)


# --- running ----------------------------------------------------------------------------------
@dataclass
class Outcome:
    """What a calibration run gives: the run, the calibration (None if it failed), a report."""

    result: RunResult
    session: Path
    calibration: Calibration | None = None
    report: dict[str, Any] = field(default_factory=dict)
    error: BaseException | None = None


def run(device: Device, protocol: Protocol, session_path: str | os.PathLike,
        force: bool = False, wire: bool = True, subscribers: Iterable[Subscriber] = (),
        material: str | None = None) -> Outcome:
    """Run ``protocol`` on ``device`` into ``session_path``, then analyse the session.

    The calibration (when the fit succeeds) is also written into the session's ``calibration``
    group. A fit that cannot be trusted leaves the session (the recorded data) in place and
    returns the error in ``Outcome.error`` (a CalibrationError, exit code 2).
    """
    rig = device.rig
    check_rig_for(protocol, rig)
    steps = collect(plan(protocol, rig))
    check_limits(steps, rig)
    params = dict(protocol.params)
    if material is not None:
        params["material"] = material
    if protocol.definition.rig_kind == "isupport":
        _material_curves(params["material"], rig)  # fail before anything moves
    session = create_session(device, session_path, "calibrate",
                             {"protocol": protocol.name, **params}, force=force, wire=wire)
    runner = Runner(device, session, subscribers)
    result = runner.run(iter(steps))
    outcome = Outcome(result, Path(session_path))
    if result.exit_status != "ok":
        return outcome
    try:
        cal, report = analyse(Path(session_path), Protocol(protocol.name, params, protocol.rig,
                                                           protocol.title, protocol.path))
    except CalibrationError as exc:
        outcome.error = exc
        return outcome
    cal.source = {"device": device.url, "session": str(session_path)}
    with _open_rw(session_path) as f:
        write_group(cal, f)
    outcome.calibration = cal
    outcome.report = report
    return outcome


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
        if reader.has_stream("truth"):
            truth = reader.stream("truth", stop=n)
            m = min(n, len(truth["t"]))
            columns = {k: v[:m] for k, v in columns.items()}
            columns.update({k: v[:m] for k, v in truth.items()
                            if k not in ("t", "seq", "board_time", "host_time")})
        events = reader.events()
        url = reader.attr("device_url", "")
    return Recording(rig, columns["t"], columns, events, url)


def _reference(rig: Rig, sensors: list[str], params: Mapping[str, Any],
               recording: Recording) -> dict[str, str | None]:
    given = dict(params.get("reference") or {})
    lengths = [c.name for c in rig.truth if c.kind == "length"]
    out: dict[str, str | None] = {}
    for i, s in enumerate(sensors):
        ref = given.get(s)
        if ref is None and len(lengths) == len(sensors):
            ref = lengths[i]
        elif ref is None and len(lengths) == 1:
            ref = lengths[0]
        if ref is not None and ref not in recording.columns:
            raise CalibrationError(f"reference channel '{ref}' for sensor '{s}' is not in the "
                                   "recording")
        out[s] = ref
    return out


def analyse(path: Path, protocol: Protocol) -> tuple[Calibration, dict[str, Any]]:
    """Fit the calibration of a finished calibration session; returns (calibration, report)."""
    rec = read_recording(path)
    if len(rec.t) == 0:
        raise CalibrationError(f"'{path}' holds no samples to calibrate from")
    cal, report = protocol.definition.analyse(rec, protocol.params)
    cal.protocol = protocol.name
    cal.params = dict(protocol.params)
    cal.source = {"device": rec.url, "session": str(path)}
    report.update(protocol=protocol.name, rig=rec.rig.name, session=str(path))
    report.setdefault("sensors", sensor_rows(cal))
    return cal, report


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


def analyse_sperling(rec: Recording, p: Mapping[str, Any]) -> tuple[Calibration, dict]:
    rig = rec.rig
    sensors = _sensors(rig, p)
    refs = _reference(rig, sensors, p, rec)
    missing = [s for s, r in refs.items() if r is None]
    if missing:
        raise CalibrationError(f"sensor(s) {', '.join(missing)} have no reference length "
                               "(no EM tracker / truth channel): name them in the protocol's "
                               "'reference' table")
    reads = rec.phases("read")
    if not reads:
        raise CalibrationError("the recording has no 'read' phases: was it made by the "
                               "sperling-cycles protocol?")
    rows = []
    for start, _end, info in reads:
        mask = rec.window(start, start + p["read_s"])
        rows.append((info, mask))
    n_cycles = max(int(info.get("cycle", 0)) for info, _ in rows) + 1
    cycle = np.array([int(info.get("cycle", 0)) for info, _ in rows])
    direction = np.array([1 if info.get("direction") == "release" else -1 for info, _ in rows])
    used = cycle >= p["discard_cycles"]
    if not used.any():
        raise CalibrationError(f"all {n_cycles} cycles are discarded (discard_cycles = "
                               f"{p['discard_cycles']}): run more cycles")
    sens: list[SensorCalibration] = []
    points: dict[str, dict[str, np.ndarray]] = {}
    cycles_report = []
    warnings: list[str] = []
    all_used_windows = np.zeros(len(rec.t), dtype=bool)
    for (_info, mask), u in zip(rows, used, strict=True):
        if u:
            all_used_windows |= mask
    for s in sensors:
        r = rec.columns[s]
        ref = rec.columns[refs[s]]
        r_mean = np.array([np.nanmean(r[m]) if m.any() else np.nan for _, m in rows])
        r_std = np.array([np.nanstd(r[m]) if m.sum() > 1 else np.nan for _, m in rows])
        l_mean = np.array([np.nanmean(ref[m]) if m.any() else np.nan for _, m in rows])
        points[s] = {"resistance_ohm": r_mean, "length_m": l_mean, "cycle": cycle,
                     "direction": direction, "used": used.astype(np.int8)}
        for c in range(n_cycles):
            sel = (cycle == c) & np.isfinite(r_mean)
            if sel.any():
                cycles_report.append({"sensor": s, "cycle": c, "used": bool(c >= p[
                    "discard_cycles"]), "r_min_ohm": float(np.min(r_mean[sel])),
                    "r_max_ohm": float(np.max(r_mean[sel])),
                    "r_span_ohm": float(np.ptp(r_mean[sel]))})
        keep = used
        if p.get("slack_length_m") is not None:  # sperling-workspace: drop slack-sensor reads
            keep = used & taut_reads(l_mean, p["slack_length_m"], rig)
        x, y = r_mean[keep], l_mean[keep]
        ok = np.isfinite(x) & np.isfinite(y)
        noise = float(np.nanmedian(r_std[used])) if np.isfinite(r_std[used]).any() else 0.0
        span_l = float(np.ptp(y[ok])) if ok.any() else 0.0
        span_r = float(np.ptp(x[ok])) if ok.any() else 0.0
        if span_l < p["min_span_m"]:
            raise CalibrationError(f"sensor '{s}': its reference length spans only "
                                   f"{span_l * 1000:.2f} mm (less than min_span_m = "
                                   f"{p['min_span_m'] * 1000:g} mm): the arm did not move; "
                                   "raise c_max_counts")
        if span_r <= max(3.0 * noise / math.sqrt(max(1.0, p["read_s"] * p["rate_hz"])), 0.0):
            raise CalibrationError(f"sensor '{s}' never moved: its readings span "
                                   f"{span_r:.3g} ohm while its length spans "
                                   f"{span_l * 1000:.1f} mm: is it connected?")
        curve, q = fit_curve(x, y, p["degree"], what=f"sensor '{s}'")
        back = curve.monotonic_violation()
        if back > p["monotonic_tolerance_m"]:
            raise CalibrationError(f"sensor '{s}': the degree-{p['degree']} fit is not "
                                   f"monotonic over its range (it runs back "
                                   f"{back * 1000:.2f} mm): lower the degree or add steps")
        if back > 0:
            warnings.append(f"sensor '{s}': the fit runs back {back * 1e6:.1f} um near an end "
                            "of its range (within tolerance)")
        sample_q = quality(curve.clipped(r[all_used_windows]), ref[all_used_windows])
        lo_l, hi_l = curve.range_of_values()
        sens.append(SensorCalibration(
            sensor=s, kind="poly", reference=refs[s], curve=curve,
            range_tolerance=2.0 * noise,
            quality={**q.to_dict("_m"), "sample_rmse_m": sample_q.rmse,
                     "noise_ohm": noise, "monotonic_backrun_m": back},
            range={"resistance_ohm": list(curve.domain), "length_m": [lo_l, hi_l]}))
    first = {r["sensor"]: r["r_span_ohm"] for r in cycles_report if r["cycle"] == 0}
    for row in cycles_report:
        base = first.get(row["sensor"]) or math.nan
        row["span_ratio"] = row["r_span_ohm"] / base if base else math.nan
    cal = Calibration(rig=rig.name, sensors=sens,
                      channels={s: channel_fingerprint(rig, s) for s in sensors},
                      points=points, extras={"cycles": cycles_report})
    report = {"cycles": cycles_report, "warnings": warnings, "n_cycles": n_cycles,
              "points_used": int(used.sum())}
    return cal, report


# --- tensile -------------------------------------------------------------------------------------
@dataclass
class BranchCurves:
    """Averaged branch data on a strain grid, and the fitted curves of strain(x)."""

    grid: np.ndarray
    load_x: np.ndarray
    unload_x: np.ndarray
    load: Curve
    unload: Curve
    load_quality: dict
    unload_quality: dict
    load_span: slice
    unload_span: slice


def analyse_tensile(rec: Recording, p: Mapping[str, Any]) -> tuple[Calibration, dict]:
    rig = rec.rig
    sensors = _sensors(rig, p)
    refs = _reference(rig, sensors, p, rec)
    gauge = float(rig.geometry_value("gauge_length_m"))
    source = p["length_source"]
    if source not in rec.columns:
        raise CalibrationError(f"length_source '{source}' is not a channel of the recording")
    travel = rec.columns[source]
    if rig.channel(source).kind == "length":
        travel = travel - gauge
    strain = travel / gauge
    rest = rec.phases("rest")
    ramps = rec.phases("ramp")
    if not rest or not ramps:
        raise CalibrationError("the recording has no 'rest' and 'ramp' phases: was it made by "
                               "the electrolycra-load-unload protocol?")
    rest_mask = rec.window(rest[0][0], rest[0][1])
    grid = np.linspace(0.0, p["max_strain_ratio"], p["grid_points_count"])
    speeds = sorted({float(info["speed_m_per_s"]) for _, _, info in ramps})
    per_sensor: dict[str, dict[str, np.ndarray]] = {}
    r0: dict[str, float] = {}
    noise: dict[str, float] = {}
    warnings: list[str] = []
    points: dict[str, dict[str, np.ndarray]] = {}
    for s in sensors:
        r = rec.columns[s]
        if not np.isfinite(r[rest_mask]).any():
            raise CalibrationError(f"sensor '{s}': no reading during the rest phase (R0)")
        r0[s] = float(np.nanmean(r[rest_mask]))
        x = zero_phase_lowpass(r / r0[s], p["filter_numtaps"], p["filter_cutoff_ratio"])
        noise[s] = float(np.nanstd(x[rest_mask]))
        curves = {"load": [], "unload": []}
        for start, end, info in ramps:
            if int(info["cycle"]) < p["discard_cycles"]:
                continue
            m = rec.window(start, end)
            e, xs = strain[m], x[m]
            ok = np.isfinite(e) & np.isfinite(xs)
            e, xs = e[ok], xs[ok]
            if len(e) < 3 or np.ptp(e) < 0.5 * p["max_strain_ratio"]:
                continue
            order = np.argsort(e, kind="stable")
            e, xs = e[order], xs[order]
            e, first = np.unique(e, return_index=True)
            xs = np.add.reduceat(xs, first) / np.diff(np.r_[first, len(order)])
            inside = (grid >= e[0]) & (grid <= e[-1])
            row = np.full(len(grid), np.nan)
            row[inside] = np.interp(grid[inside], e, xs)
            curves[info["direction"]].append((float(info["speed_m_per_s"]), row))
        if not curves["load"] or not curves["unload"]:
            raise CalibrationError(f"sensor '{s}': no complete load and unload ramps after "
                                   "the discarded cycles")
        per_sensor[s] = {}
        for branch, rows in curves.items():
            by_speed = [np.nanmean(np.array([row for v, row in rows if v == speed]), axis=0)
                        for speed in speeds if any(v == speed for v, _ in rows)]
            per_sensor[s][branch] = np.nanmean(np.array(by_speed), axis=0)
        xr = x[np.isfinite(x)]
        if np.ptp(xr) < 10 * max(noise[s], 1e-6):
            raise CalibrationError(f"sensor '{s}' never moved: R/R0 spans only "
                                   f"{np.ptp(xr):.3g}: is the specimen connected?")
        points[s] = {"strain": grid, "load_x_ratio": per_sensor[s]["load"],
                     "unload_x_ratio": per_sensor[s]["unload"]}
    load_x = np.nanmean(np.array([per_sensor[s]["load"] for s in sensors]), axis=0)
    unload_x = np.nanmean(np.array([per_sensor[s]["unload"] for s in sensors]), axis=0)
    curves = fit_branches(grid, load_x, unload_x, p)
    single, single_q = _fit_single(grid, load_x, unload_x, p["load_degree"])
    for name, curve in (("load", curves.load), ("unload", curves.unload)):
        back = curve.monotonic_violation()
        if back > p["monotonic_tolerance_ratio"]:
            raise CalibrationError(f"the {name} curve is not monotonic over its range (it runs "
                                   f"back {back:.4f} in strain): lower its degree")
        if back > 0:
            warnings.append(f"the {name} curve runs back {back:.2e} in strain near an end of "
                            "its range (within tolerance)")
    if curves.unload.degree == 1 and curves.unload_quality["r2"] < 0.98:
        warnings.append(f"the linear unload curve fits poorly (R² "
                        f"{curves.unload_quality['r2']:.3f}): the unload branch is curved here; "
                        "try --set unload_degree=0 (auto) or 4")
    elif curves.unload.degree != 1:
        warnings.append(f"the unload curve needed degree {curves.unload.degree} (R² "
                        f"{curves.unload_quality['r2']:.4f}); Table I's linear form reaches "
                        f"only R² {_linear_r2(curves):.3f} on these data")
    sens = []
    dead = float(p["dead_band_ratio"])
    measured = max(noise.values()) if noise else 0.0
    if dead < 4 * measured:
        warnings.append(f"the dead band {dead:g} is under 4x the filtered noise of R/R0 "
                        f"({measured:.2g}): reversals may flicker; raise dead_band_ratio")
    for s in sensors:
        q = {"r2": curves.load_quality["r2"], "residual_rmse_m":
             _combined_rmse(curves) * gauge,
             "load_r2": curves.load_quality["r2"], "unload_r2": curves.unload_quality["r2"],
             "load_residual_rmse_ratio": curves.load_quality["residual_rmse"],
             "unload_residual_rmse_ratio": curves.unload_quality["residual_rmse"],
             "single_curve_r2": single_q.r2, "noise_ratio": noise[s]}
        lo_x = min(curves.load.domain[0], curves.unload.domain[0])
        hi_x = max(curves.load.domain[1], curves.unload.domain[1])
        lo_e, hi_e = curves.load.range_of_values()
        sens.append(SensorCalibration(
            sensor=s, kind="load-unload", reference=refs[s], load=curves.load,
            unload=curves.unload, r0_ohm=r0[s], rest_length_m=gauge, dead_band_ratio=dead,
            range_tolerance=max(dead, 3 * noise[s]), quality=q,
            range={"resistance_ohm": [lo_x * r0[s], hi_x * r0[s]],
                   "length_m": [gauge * (1 + lo_e), gauge * (1 + hi_e)]}))
    table1 = _table1(rig)
    extras = {"material": {"load": curves.load.to_dict(), "unload": curves.unload.to_dict(),
                           "single": single.to_dict(), "single_quality": single_q.to_dict(),
                           "grid_strain": grid.tolist(), "load_x_ratio": load_x.tolist(),
                           "unload_x_ratio": unload_x.tolist(),
                           "load_span": [curves.load_span.start, curves.load_span.stop],
                           "unload_span": [curves.unload_span.start, curves.unload_span.stop]},
              "r0_ohm": r0, "speeds_m_per_s": speeds}
    if table1:
        extras["table1"] = table1
    cal = Calibration(rig=rig.name, sensors=sens,
                      channels={s: channel_fingerprint(rig, s) for s in sensors},
                      points=points, extras=extras,
                      prefilter={"numtaps": p["filter_numtaps"],
                                 "cutoff": p["filter_cutoff_ratio"]})
    used = np.zeros(len(rec.t), dtype=bool)
    for start, end, info in ramps:
        if int(info["cycle"]) >= p["discard_cycles"]:
            used |= rec.window(start, end)
    applied = cal.apply(rec.columns)
    for sc in sens:
        if sc.reference is not None:
            ok = used & applied.in_range[sc.sensor]
            sc.quality["sample_rmse_m"] = quality(applied.lengths[sc.sensor][ok],
                                                  rec.columns[sc.reference][ok]).rmse
    report = {"warnings": warnings, "material": {
        "load": {"coefficients": curves.load.power_coefficients(), **curves.load_quality,
                 "range_x_ratio": list(curves.load.domain)},
        "unload": {"coefficients": curves.unload.power_coefficients(), **curves.unload_quality,
                   "range_x_ratio": list(curves.unload.domain)},
        "single": {"coefficients": single.power_coefficients(), **single_q.to_dict()},
        "table1": table1}, "r0_ohm": r0, "speeds_m_per_s": speeds}
    return cal, report


def fit_branches(grid, load_x, unload_x, p: Mapping[str, Any]) -> BranchCurves:
    """Fit strain(x) to the averaged branches, each over its monotonic stretch (Table I form).

    ``unload_degree = 0`` takes the lowest degree from 1 to 4 whose fit reaches
    ``unload_min_r2`` and is monotonic (the highest tried otherwise).
    """
    curves = {}
    for name, xs, degree in (("load", load_x, p["load_degree"]),
                             ("unload", unload_x, p["unload_degree"])):
        ok = np.isfinite(xs)
        g = grid[ok]
        v = xs[ok]
        span = monotonic_span(g, v, p["min_slope_ratio"])
        trial = [degree] if degree else [1, 2, 3, 4]
        if span.stop - span.start < trial[0] + 2:
            raise CalibrationError(f"the averaged {name} curve is monotonic over only "
                                   f"{span.stop - span.start} grid points: too noisy, or the "
                                   "specimens did not respond")
        idx = np.flatnonzero(ok)[span]
        for d in trial:
            curve, q = fit_curve(xs[idx], grid[idx], d, what=f"the {name} curve")
            if len(trial) == 1 or (q.r2 >= p.get("unload_min_r2", 0.99)
                                   and curve.monotonic_violation()
                                   <= p["monotonic_tolerance_ratio"]):
                break
        curves[name] = (curve, {**q.to_dict(), "degree": curve.degree},
                        slice(int(idx[0]), int(idx[-1]) + 1))
    return BranchCurves(grid, load_x, unload_x, curves["load"][0], curves["unload"][0],
                        curves["load"][1], curves["unload"][1], curves["load"][2],
                        curves["unload"][2])


def _linear_r2(curves: BranchCurves) -> float:
    span = curves.unload_span
    x, e = curves.unload_x[span], curves.grid[span]
    ok = np.isfinite(x)
    return fit_curve(x[ok], e[ok], 1)[1].r2


def _fit_single(grid, load_x, unload_x, degree):
    """One curve fitted to both branches (the comparison the load/unload pair must beat)."""
    x = np.concatenate([load_x, unload_x])
    e = np.concatenate([grid, grid])
    ok = np.isfinite(x)
    return fit_curve(x[ok], e[ok], degree, what="the single curve")


def _combined_rmse(curves: BranchCurves) -> float:
    a = curves.load_quality["residual_rmse"]
    b = curves.unload_quality["residual_rmse"]
    na = curves.load_quality["points"]
    nb = curves.unload_quality["points"]
    return float(math.sqrt((a * a * na + b * b * nb) / max(na + nb, 1)))


def _table1(rig: Rig) -> dict[str, Any] | None:
    g = rig.geometry
    if "load_curve_coefficients_ratio" not in g:
        return None
    return {"load": list(g["load_curve_coefficients_ratio"]),
            "unload": list(g.get("unload_curve_coefficients_ratio", ()))}


# --- I-Support ---------------------------------------------------------------------------------
#: Why there is no default strip material: Table I's curves ('rig') give 10-16 mm strip errors on
#: the simulated module (negative R^2 on the prestretched strips), a tensile calibration 1-2 mm.
MATERIAL_FIRST = ("the strips need the Electrolycra material curves: calibrate the material "
                  "first (softlab calibrate -d sim://tensile -p electrolycra-load-unload -o "
                  "material.h5) and pass --material material.h5; --material rig uses the rig's "
                  "Table I curves instead (about 10x larger strip errors)")


def _material_curves(material: str, rig: Rig) -> tuple[Curve, Curve | None, str]:
    """(load, unload, description) of strain(R/R0) from the rig's Table I or a calibration."""
    if not material:
        raise BadInput(MATERIAL_FIRST)
    if material == "rig":
        g = rig.geometry
        if "load_curve_coefficients_ratio" not in g:
            raise BadInput(f"rig '{rig.name}' has no Table I curves "
                           "(load_curve_coefficients_ratio): give a material calibration")
        max_strain = float(g.get("max_strain_ratio", 0.5))
        raw = Curve.from_power(g["load_curve_coefficients_ratio"], (0.0, 1.0))
        # Table I's load curve falls monotonically up to its minimum near x = 1.03: use it from
        # where it reaches the working range's top strain up to x = 1.
        lo = float(raw.inverse(max_strain))
        load = Curve.from_power(g["load_curve_coefficients_ratio"], (lo, 1.0))
        unload = None
        if g.get("unload_curve_coefficients_ratio"):
            line = Curve.from_power(g["unload_curve_coefficients_ratio"], (lo, 1.0))
            top = float(np.clip(line.inverse(max_strain), lo, 1.0))
            hi = float(np.clip(line.inverse(0.0), lo, 1.0)) if line(1.0) < 0 else 1.0
            unload = Curve.from_power(g["unload_curve_coefficients_ratio"], (top, hi))
        return load, unload, f"Table I of rig '{rig.name}'"
    cal = load_calibration(material)
    first = cal.sensors[0]
    if first.kind != "load-unload":
        raise BadInput(f"'{material}' is a {first.kind} calibration, not load/unload material "
                       "curves")
    return first.load, first.unload, f"{cal.protocol} calibration '{material}' ({cal.rig})"


def analyse_isupport(rec: Recording, name: str, p: Mapping[str, Any]
                     ) -> tuple[Calibration, dict]:
    rig = rec.rig
    sensors = _sensors(rig, {})
    load, unload, described = _material_curves(p["material"], rig)
    tare = rec.phases("tare")
    if not tare:
        raise CalibrationError("the recording has no 'tare' phase: was it made by an "
                               "isupport protocol?")
    start, end, _ = tare[0]
    mask = rec.window(start + 0.5 * (end - start), end)   # the settled half of the tare
    g = rig.geometry
    plain_rest = float(g.get("plain_rest_length_m", rig.geometry_value("length_m")))
    pre_rest = float(rig.geometry_value("prestretched_rest_length_m"))
    prestretch = float(rig.geometry_value("prestretch_ratio"))
    x_pre = float(load.inverse(prestretch))
    truth = {c.name for c in rig.truth}
    sens = []
    rows = []
    pattern = rec.phases("pattern")
    p_mask = rec.window(pattern[0][0], pattern[0][1]) if pattern else np.ones(len(rec.t), bool)
    for s in sensors:
        r_rest = float(np.nanmean(rec.columns[s][mask]))
        if not np.isfinite(r_rest) or r_rest <= 0:
            raise CalibrationError(f"strip '{s}': no valid reading during the tare")
        pre = s.startswith("prestretched")
        number = s[len(s.rstrip("0123456789")):]
        partner = None if pre else next((c for c in sensors if c.startswith("prestretched")
                                         and c.endswith(number)), None)
        ref = f"{s.rstrip('0123456789')}_length{number}"
        sens.append(SensorCalibration(
            sensor=s, kind="load-unload", reference=ref if ref in truth else None, load=load,
            unload=unload, r0_ohm=r_rest / x_pre if pre else r_rest,
            rest_length_m=pre_rest if pre else plain_rest,
            dead_band_ratio=p["dead_band_ratio"],
            slack_ratio=None if pre else 1.0 - p["slack_band_ratio"], partner=partner,
            range_tolerance=p["dead_band_ratio"],
            quality={"r2": None, "residual_rmse_m": None, "tare_ohm": r_rest,
                     "material": described}))
    cal = Calibration(rig=rig.name, sensors=sens,
                      channels={s: channel_fingerprint(rig, s) for s in sensors},
                      prefilter={"numtaps": p["filter_numtaps"],
                                 "cutoff": p["filter_cutoff_ratio"]} if p["filter_numtaps"] > 1
                      else None, extras={"material": described})
    applied = cal.apply(rec.columns)
    for sc in sens:
        s = sc.sensor
        est = applied.lengths[s][p_mask]
        ok = applied.in_range[s][p_mask]
        lo, hi = sc.load.domain
        sc.range = {"resistance_ohm": [lo * sc.r0_ohm, hi * sc.r0_ohm],
                    "length_m": [sc.rest_length_m * (1 + v) for v in sc.load.range_of_values()]}
        row = {"sensor": s, "in_range_fraction": float(ok.mean()) if len(ok) else math.nan}
        if sc.reference is not None:
            true = rec.columns[sc.reference][p_mask]
            good = ok & np.isfinite(est)
            err = est[good] - true[good]
            rmse = float(np.sqrt(np.mean(err**2))) if len(err) else math.nan
            sc.quality["residual_rmse_m"] = rmse
            q = quality(est[good], true[good])
            sc.quality["r2"] = q.r2
            row.update(length_rmse_m=rmse, r2=q.r2)
            if s in applied.slack:
                row["slack_fraction"] = float(applied.slack[s][p_mask].mean())
        rows.append(row)
    report = {"material": described, "strips": rows, "warnings": [],
              "next": "softlab estimate SESSION --calibration CAL --model cc"}
    return cal, report


# --- seed 002's Tables II and III (softlab pattern-errors, softlab generalize) --------------
# The repeats of an isupport-pattern1/-pattern2 session are cut from its 'pattern' phase and the
# protocol's own schedule; each is scored against the tracked tip (RMSE per axis, eq. (2)'s %),
# the estimates low-passed as the paper's step 3 (numerics.isupport.output_filter). The
# generalization protocol records a calibration pattern and test patterns and scores both ways.
def repeat_windows(events, params: dict[str, Any]) -> list[tuple[float, float]]:
    """(start_s, stop_s) of each repeat of an I-Support pattern session (one for babbling)."""
    phases = [(t, info) for t, kind, info in events if kind == "phase"]
    starts = [t for t, info in phases if info.get("name") == "pattern"]
    if not starts:
        raise BadInput("the session has no 'pattern' phase: record it with softlab calibrate "
                       "-p isupport-pattern1 (or -pattern2, -babbling)")
    start = starts[0]
    later = [t for t, _ in phases if t > start]
    end = min(later) if later else math.inf
    name = str(params.get("protocol", ""))
    if name not in ("isupport-pattern1", "isupport-pattern2"):
        return [(start, end)]
    full = {k: v.default for k, v in PROTOCOLS[name].params.items()}
    full.update({k: v for k, v in params.items() if k in full})
    steps = isupport_schedule(name, full)
    repeats = int(full["repeats"])
    per = len(steps) // repeats
    holds = np.array([hold for _, hold in steps])
    edges = start + np.r_[0.0, np.cumsum(holds)]
    return [(float(edges[k * per]), float(edges[(k + 1) * per])) for k in range(repeats)]


@dataclass
class SessionErrors:
    """One session's tip errors per repeat: arrays (K, 3), SI (m) and percent."""

    path: Path
    pattern: str
    calibration: str
    rmse_m: np.ndarray
    nrmse_percent: np.ndarray
    windows: list[tuple[float, float]]
    filter_hz: float | None

    def mean_std(self) -> dict[str, Any]:
        """Mean and (population, as over 3 repeats) std over the repeats."""
        return {"rmse_m": {"mean": self.rmse_m.mean(axis=0).tolist(),
                           "std": self.rmse_m.std(axis=0).tolist()},
                "nrmse_percent": {"mean": self.nrmse_percent.mean(axis=0).tolist(),
                                  "std": self.nrmse_percent.std(axis=0).tolist()}}

    def to_json(self) -> dict[str, Any]:
        return {"session": str(self.path), "pattern": self.pattern,
                "calibration": self.calibration, "repeats": len(self.windows),
                "windows_s": [list(w) for w in self.windows], "output_filter_hz": self.filter_hz,
                "per_repeat": {"rmse_m": self.rmse_m.tolist(),
                               "nrmse_percent": self.nrmse_percent.tolist()},
                **self.mean_std()}


def session_errors(path: str | os.PathLike, calibration: str | os.PathLike | None = None,
                   filter_hz: float | None = OUTPUT_FILTER_HZ, model: str = "cc"
                   ) -> SessionErrors:
    """Tip RMSE per axis and eq. (2)'s % per repeat of one I-Support session."""
    from softlab.estimators import get
    from softlab.formats.calibration import load_calibration
    from softlab.store import SessionReader

    path = Path(path)
    with SessionReader(path) as reader:
        rig = reader.rig()
        params = reader.json_attr("protocol_params", {}) or {}
        events = reader.events()
        if not {"tip_x", "tip_y", "tip_z"} <= set(reader.channel_names("truth")):
            raise BadInput(f"'{path}' has no tracked tip (truth tip_x, tip_y, tip_z)")
        n = min(reader.stream_length("samples"), reader.stream_length("truth"))
        samples = reader.stream("samples", stop=n)
        truth = reader.stream("truth", ["tip_x", "tip_y", "tip_z"], stop=n)
    source = calibration if calibration is not None else path
    cal = load_calibration(source)
    cal.check_rig(rig)
    est = get(model)(rig, samples, cal)
    if filter_hz:
        est = filter_estimate(est, sample_rate(samples["t"]), filter_hz)
    true = np.column_stack([truth[f"tip_{a}"] for a in "xyz"])
    windows = repeat_windows(events, params)
    t = samples["t"]
    rmse, pct = [], []
    for lo, hi in windows:
        sel = (t >= lo) & (t < hi)
        if not sel.any():
            raise BadInput(f"'{path}': no samples in the repeat {lo:g}-{hi:g} s")
        rmse.append(metrics.rmse_per_axis(est.tip[sel], true[sel]))
        pct.append(metrics.normalized_rmse_percent(est.tip[sel], true[sel]))
    return SessionErrors(path, str(params.get("protocol", "")), str(source), np.array(rmse),
                         np.array(pct), windows, filter_hz or None)


# --- the generalization protocol ----------------------------------------------------------
def _isupport(name: str, title: str) -> ProtocolDef:
    return _declared(name, ISUPPORT_PARAMS, "isupport", title,
                     lambda p, rig: isupport_plan(name, p, rig),
                     lambda rec, p: analyse_isupport(rec, name, p))


#: The calibration protocols, declared (``softlab calibrate -p NAME``).
PROTOCOLS: dict[str, ProtocolDef] = {d.name: d for d in (
    _declared("sperling-cycles", SPERLING_PARAMS, "tendon",
              "stretch-sensor cycles, 3rd-order fit (seed 003, Alg. 2)", sperling_plan,
              analyse_sperling),
    _declared("sperling-workspace", WORKSPACE_PARAMS, "tendon",
              "each tendon alone and in pairs: the working space",
              lambda p, rig: workspace_plan(p, rig, len(_tendons(rig))), analyse_sperling),
    _declared("electrolycra-load-unload", TENSILE_PARAMS, "tensile",
              "cyclic tensile load/unload curves (seed 002, Table I)", tensile_plan,
              analyse_tensile),
    _isupport("isupport-pattern1", "I-Support pattern 1 (seed 002 §II.C)"),
    _isupport("isupport-pattern2", "I-Support pattern 2 (seed 002 §II.C)"),
    _isupport("isupport-babbling", "I-Support babbling (seed 002 §II.C)"),
)}


GENERALIZATION = "isupport-generalization"


PATTERNS = ("isupport-pattern1", "isupport-pattern2", "isupport-babbling")

#: The generalization test, declared: which pattern calibrates, which are tested, the output
#: filter, and [overrides.PATTERN] tables of that pattern's parameters.
GENERALIZATION_SPEC = protocol_files.ProtocolSpec(GENERALIZATION, {
    "calibrate_on": Param(str, doc="the pattern that calibrates (isupport-pattern1, ...)"),
    "test_on": Param("strings", doc="the patterns recorded and scored", min_items=1,
                     max_items=100),
    "output_filter_hz": Param(float, OUTPUT_FILTER_HZ, unit="Hz", doc="low-pass of the "
                              "estimates (step 3 of the paper's pipeline; 0: none)", min=0,
                              max=1000),
}, "calibrate on one I-Support pattern, test on others (seed 002, Table III)",
    free={"overrides": Param("mapping", doc="PATTERN = {parameter = value}: that pattern's "
                             "parameters in this test")})


@dataclass
class GeneralizationSpec:
    calibrate_on: str
    test_on: list[str]
    output_filter_hz: float | None = OUTPUT_FILTER_HZ
    overrides: dict[str, dict[str, Any]] | None = None
    source: str = ""


def load_generalization(path: str | os.PathLike) -> GeneralizationSpec:
    """Read ``protocols/isupport-generalization.toml``; one-line errors name the key."""
    loaded = protocol_files.load(GENERALIZATION_SPEC, path)
    where, v = loaded.where, loaded.values
    for name in [v["calibrate_on"], *v["test_on"]]:
        if name not in PATTERNS:
            raise BadInput(f"{where}: '{name}' is not an I-Support pattern (isupport-pattern1, "
                           "isupport-pattern2, isupport-babbling)")
    overrides = loaded.free["overrides"]
    for name, table in overrides.items():
        if name not in PROTOCOLS:
            raise BadInput(f"{where}: overrides.{name}: not a protocol's parameter table")
        protocol_files.check_values(PROTOCOLS[name], table, f"{where}: overrides.{name}")
    hz = v["output_filter_hz"]
    return GeneralizationSpec(v["calibrate_on"], list(v["test_on"]), hz or None, overrides,
                              where)


@dataclass
class GeneralizationReport:
    calibrate_session: Path
    own: list[SessionErrors]        # each test session with its own calibration
    cross: list[SessionErrors]      # with the calibrate_on session's calibration

    def to_json(self) -> dict[str, Any]:
        return {"calibrate_session": str(self.calibrate_session),
                "own_calibration": [r.to_json() for r in self.own],
                "calibrated_on_first": [r.to_json() for r in self.cross]}


def generalize(spec: GeneralizationSpec, device: str, test_device: str | None,
               folder: str | os.PathLike, material: str, force: bool = False,
               overrides: dict[str, dict[str, Any]] | None = None,
               on_session=None) -> GeneralizationReport:
    """Record the calibration pattern and the test patterns, then score both ways."""
    from softlab.device import open_device
    from softlab.store import check_output

    folder = Path(folder)
    if not folder.exists():
        if not folder.parent.exists():
            raise BadInput(f"the folder '{folder.parent}' does not exist")
        folder.mkdir()
    merged = {k: dict(v) for k, v in (spec.overrides or {}).items()}
    for name, table_ in (overrides or {}).items():
        merged.setdefault(name, {}).update(table_)
    runs = [("calibrate", spec.calibrate_on, device)] + [
        (f"test{k + 1}", name, test_device or device) for k, name in enumerate(spec.test_on)]
    paths = [folder / f"{tag}-{name.removeprefix('isupport-')}.h5" for tag, name, _ in runs]
    for path in paths:
        check_output(path, force)
    protocols = [load_protocol(name, merged.get(name)) for _, name, _ in runs]
    for (tag, name, url), path, proto in zip(runs, paths, protocols, strict=True):
        with open_device(url) as dev:
            outcome = run(dev, proto, path, force=force, material=material)
        if outcome.result.exit_status != "ok":
            raise BadInput(f"{name} on {url} did not complete ({outcome.result.reason}); "
                           f"its data are in {path}")
        if outcome.error is not None:
            raise outcome.error
        if on_session is not None:
            on_session(tag, name, path)
    first = paths[0]
    own = [session_errors(p, None, spec.output_filter_hz) for p in paths[1:]]
    cross = [session_errors(p, first, spec.output_filter_hz) for p in paths[1:]]
    return GeneralizationReport(first, own, cross)


__all__ = ["DEFAULT_GROUPS", "PROTOCOLS", "SLACK_MARGIN_M", "Outcome", "Protocol", "analyse",
           "load_protocol", "parse_groups", "parse_value", "plan", "run",
           "sensor_rows", "taut_reads", "workspace_levels", "workspace_plan", "GENERALIZATION",
           "GeneralizationReport", "GeneralizationSpec", "SessionErrors", "generalize",
           "load_generalization", "repeat_windows", "session_errors"]
