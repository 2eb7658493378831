"""``softlab control``: closed-loop PI control of tendon lengths (thesis sec. 6.3, Fig. 6.6).

**What is controlled.** The *tendon length* ``l_i`` (m) of each controlled tendon: the length of
the tendon along the arm, ``L0 - travel`` (``L0`` the slack, straight arm's length, rig geometry
``length_m``), the thesis's "cable length" r(t) / y(t). Not the stretch sensor's length: the
sensors sit elsewhere (12 mm from the centre line, 30 degrees from the tendons on the sperling
arm), so a sensor-based measurement goes sensors -> constant-curvature arc -> tendon lengths.

**The measurement** (each a :class:`Measurement`; the session records which one was used):

* ``stretch``: the calibrated stretch-sensor lengths (``softlab calibrate``'s calibration file:
  ``load_calibration(path).apply({channel: resistances}).lengths``), three sensor lengths ->
  :func:`cc.config_from_lengths` -> :func:`cc.lengths_from_config` at the tendons. The thesis's
  measurement; needs ``--calibration``.
* ``counters``: the motor counter, ``l = L0 - count * 2 pi r_spool / counts_per_rev``
  (resolution 0.105 mm on the sperling arm). Honest on any board, blind to tendon stretch and
  slack. The default without a calibration.
* ``truth``: simulator only, and labelled so: the simulator's exact sensor lengths
  (``sensor_length1..3``, ground truth) through the same arc -> tendon conversion.

**The loop.** A fixed-rate loop (``rate_hz``, 100 Hz by default) on the device's clock: each tick
takes the samples that arrived, pushes them through a moving-average filter, runs the PI
(:class:`softlab.numerics.control.PILaw`, sign -1: pulling, u > 0, shortens the tendon) and
sends the speeds (``s``), which also feeds the board's watchdog. It sleeps to each tick's
absolute due time (the last ~0.5 ms spin-waited in real time), so lateness never accumulates;
each tick's
start, period and lateness are recorded in the session's ``control`` stream group beside the
targets, measurements, filtered values and speeds, and the p99 period jitter goes into the
``control`` group's attributes. A counter outside the rig's limits stops the run (failed).

**Targets** are piecewise constant (a step, a sequence, a file) per controlled tendon, all
checked against the tendon-travel and counter limits before anything moves.

The package: ``measurement.py`` (the measurements), ``spec.py`` (the declaration and the
checked specification), ``loop.py`` (the ``control`` step and the analysis); this module is the
protocol's plan and run.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from softlab.device.base import Device
from softlab.protocols.control.loop import (
    SPIN_S,
    STALE_S,
    SWITCH_INTERVAL_S,
    ControlLoop,
    analyse,
    control_loop,
)
from softlab.protocols.control.measurement import (
    MEASUREMENTS,
    CounterMeasurement,
    Measurement,
    StretchMeasurement,
    TruthMeasurement,
    load_calibration_file,
    make_measurement,
)
from softlab.protocols.control.spec import (
    CONTROL,
    GAINS,
    TARGET,
    ControlProtocol,
    ControlSpec,
    Gains,
    Schedule,
    check_protocol_rig,
    check_targets,
    control_step,
    control_stream_specs,
    load_protocol,
    make_spec,
    parse_tendons,
    read_targets_file,
    schedule_from_rows,
    sequence_schedule,
    step_schedule,
)
from softlab.protocols.runner import (
    MOVING_CHUNK_S,
    Msg,
    Runner,
    RunResult,
    Subscriber,
    acquire,
    command,
    phase,
    stop_stream,
    stream,
)
from softlab.protocols.session import create_session


# --- the protocol ---------------------------------------------------------------------------
def plan(spec: ControlSpec, settle_s: float = 0.2, after_s: float = 0.3) -> Iterator[Msg]:
    """Stream, a short baseline, the PI loop, stop the motors, a short tail, stop streaming."""
    n_act = len(spec.arm.names)
    yield phase("control", **{k: v for k, v in spec.describe().items()
                              if k not in ("target_times_s", "target_lengths_m")})
    yield stream(spec.gains.stream_rate_hz)
    yield acquire(settle_s)
    yield control_step(spec)
    yield command("speeds", *([0.0] * n_act))
    yield acquire(after_s)
    yield stop_stream()


@dataclass
class ControlResult:
    run: RunResult
    spec: ControlSpec
    log: dict[str, np.ndarray]
    results: dict[str, Any] = field(default_factory=dict)

    @property
    def summary(self) -> dict[str, Any]:
        out = dict(self.results)
        out["exit_status"] = self.run.exit_status
        out["tendons"] = self.spec.names
        return out


def initial_lengths(device: Device, measurement: Measurement, tendons: list[int]) -> np.ndarray:
    """The measured tendon lengths now (one ``r`` reading; nothing moves)."""
    reading = device.read_now()
    row = np.array([[reading[c] for c in measurement.channels]])
    return measurement(row)[0, tendons]


def run_control(device: Device, output: str | os.PathLike, spec: ControlSpec, *,
                force: bool = False, wire: bool = True, subscribers: Iterable[Subscriber] = (),
                calibration: str = "", extra_params: dict[str, Any] | None = None
                ) -> ControlResult:
    """Run a checked ControlSpec on ``device`` into the session ``output``."""
    params = {**spec.describe(), **(extra_params or {})}
    session = create_session(device, output, "control", params, force=force, wire=wire,
                             calibration=calibration)
    runner = Runner(device, session, subscribers, moving_chunk_s=MOVING_CHUNK_S)
    try:
        session.add_stream("control", control_stream_specs(spec.names))
        session.set_attrs("control", description="one row per control-loop tick",
                          measurement=spec.measurement.kind,
                          measurement_label=spec.measurement.label)
    except Exception:
        session.close("failed", "could not create the control group")
        raise
    loop = ControlLoop().install(runner)
    result = runner.run(plan(spec))
    log, results = loop.log, loop.results
    if not results and len(log.get("t", ())):  # stopped inside the loop: its log so far
        results = analyse(spec, log, virtual=not device.realtime)
    return ControlResult(result, spec, log, results)


__all__ = ["CONTROL", "ControlLoop", "ControlProtocol", "ControlResult", "ControlSpec",
           "CounterMeasurement", "GAINS", "Gains", "MEASUREMENTS", "Measurement", "SPIN_S",
           "STALE_S", "SWITCH_INTERVAL_S", "Schedule", "StretchMeasurement", "TARGET",
           "TruthMeasurement", "analyse", "check_protocol_rig", "check_targets", "control_loop",
           "control_step",
           "control_stream_specs", "initial_lengths", "load_calibration_file", "load_protocol",
           "make_measurement", "make_spec", "parse_tendons", "plan", "read_targets_file",
           "run_control", "schedule_from_rows", "sequence_schedule", "step_schedule"]
