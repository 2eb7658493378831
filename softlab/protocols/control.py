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
"""

from __future__ import annotations

import csv
import gc
import json
import math
import os
import queue
import sys
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from softlab.device.base import Device
from softlab.errors import BadInput, DeviceError, LimitError
from softlab.models import cc, ik
from softlab.numerics import control as ctl
from softlab.params import STREAM_RATE, Param
from softlab.protocols import files as protocol_files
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
from softlab.rigs import Rig, counter_channels
from softlab.store import ColumnSpec

#: Real-time loops spin-wait the last this much of each period (time.sleep overshoots).
SPIN_S = 0.0005
#: A loop that receives no sample for this long fails: the stream has stopped.
STALE_S = 0.5
#: The interpreter's thread switch interval during a real-time loop (default 5 ms).
SWITCH_INTERVAL_S = 0.0002

MEASUREMENTS = ("stretch", "counters", "truth")


# --- measurements ---------------------------------------------------------------------------
class Measurement:
    """Tendon lengths (n, N) in m from the channels a batch carries.

    kind : "stretch" | "counters" | "truth";  label : what a person is told;  channels : the
    channel names it reads (in that order in ``__call__``'s ``columns``).
    """

    kind = ""
    label = ""
    channels: list[str]

    def __call__(self, columns: np.ndarray) -> np.ndarray:
        raise NotImplementedError


def _sensor_geometry(rig: Rig):
    stretch = [c for c in rig.channels if c.kind == "resistance"]
    if len(stretch) < 3 or any(c.radius_m is None or c.angle_rad is None for c in stretch):
        raise BadInput(f"rig '{rig.name}' has no three stretch sensors with angle_rad and "
                       "radius_m: use --measure counters")
    return ([c.name for c in stretch], np.array([c.radius_m for c in stretch]),
            np.array([c.angle_rad for c in stretch]))


class CounterMeasurement(Measurement):
    kind = "counters"
    label = "tendon length from the motor counters (L0 - count x travel per count)"

    def __init__(self, rig: Rig, arm: ik.TendonArm):
        self.arm = arm
        pairs = dict(counter_channels(rig))
        self.channels = [pairs[name] for name in arm.names]

    def __call__(self, columns):
        return self.arm.lengths_from_counts(columns)


class _SensorLengths(Measurement):
    """Sensor lengths (n, 3) -> CC arc -> tendon lengths (n, N)."""

    def __init__(self, rig: Rig, arm: ik.TendonArm):
        self.arm = arm
        _, self.sensor_radius, self.sensor_angles = _sensor_geometry(rig)

    def tendons_from_sensors(self, sensor_lengths) -> np.ndarray:
        kappa, phi, ell = cc.config_from_lengths(sensor_lengths, self.sensor_radius,
                                                 self.sensor_angles)
        return cc.lengths_from_config(kappa, phi, ell, self.arm.radius, self.arm.angles)


class TruthMeasurement(_SensorLengths):
    kind = "truth"
    label = ("SIMULATOR GROUND TRUTH: the simulator's exact sensor lengths -> CC -> tendon "
             "lengths (not available on a real arm)")

    def __init__(self, rig: Rig, arm: ik.TendonArm):
        super().__init__(rig, arm)
        names = [c.name for c in rig.truth if c.kind == "length"]
        if len(names) != len(self.sensor_angles):
            raise BadInput(f"rig '{rig.name}' has no ground-truth sensor lengths: --measure "
                           "truth works on a simulator (sim://sperling-arm) only")
        self.channels = names

    @staticmethod
    def available(rig: Rig, channel_names: Sequence[str]) -> bool:
        """Whether the device streams a true length for each of the rig's stretch sensors."""
        stretch = [c for c in rig.channels if c.kind == "resistance"]
        names = [c.name for c in rig.truth if c.kind == "length"]
        return (len(stretch) >= 3 and len(names) == len(stretch)
                and all(c.radius_m is not None and c.angle_rad is not None for c in stretch)
                and set(names) <= set(channel_names))

    def __call__(self, columns):
        return self.tendons_from_sensors(columns)


class StretchMeasurement(_SensorLengths):
    kind = "stretch"

    def __init__(self, rig: Rig, arm: ik.TendonArm, calibration, source: str = ""):
        super().__init__(rig, arm)
        self.channels, _, _ = _sensor_geometry(rig)
        self.calibration = calibration
        self.source = source
        self.label = ("tendon length from the calibrated stretch sensors"
                      + (f" ({source})" if source else "") + " -> CC -> tendons")

    def __call__(self, columns):
        columns = np.asarray(columns, dtype=float)
        result = self.calibration.apply({name: columns[:, i]
                                         for i, name in enumerate(self.channels)})
        sensors = np.column_stack([np.asarray(result.lengths[name], dtype=float)
                                   for name in self.channels])
        return self.tendons_from_sensors(sensors)


def make_measurement(kind: str | None, rig: Rig, arm: ik.TendonArm, calibration=None,
                     calibration_source: str = "") -> Measurement:
    """The measurement ``kind`` (default: stretch with a calibration, else counters)."""
    if kind is None:
        kind = "stretch" if calibration is not None else "counters"
    if kind not in MEASUREMENTS:
        raise BadInput(f"--measure must be one of {', '.join(MEASUREMENTS)}, got '{kind}'")
    if kind == "stretch":
        if calibration is None:
            raise BadInput("--measure stretch needs --calibration CAL.h5 (from softlab "
                           "calibrate)")
        return StretchMeasurement(rig, arm, calibration, calibration_source)
    if kind == "truth":
        return TruthMeasurement(rig, arm)
    return CounterMeasurement(rig, arm)


def load_calibration_file(path: str | os.PathLike, rig: Rig):
    """A calibration from ``softlab calibrate`` (softlab.numerics.calibration), checked against
    ``rig``."""
    try:
        from softlab.formats.calibration import load_calibration
    except ImportError:
        raise BadInput("this softlab has no calibration support (softlab.numerics.calibration) "
                       "yet: "
                       "run without --calibration (the counters are used)") from None
    cal = load_calibration(path)
    cal.check_rig(rig)
    return cal


# --- the protocol, declared -----------------------------------------------------------------
#: The controller's parameters with their defaults, units and ranges: a protocol file's
#: [controller], the CLI options, and Gains before a run (:func:`check_targets`).
GAINS: dict[str, Param] = {
    "kp_per_m": Param(float, 200.0, unit="1/m", doc="speed fraction per metre of error", min=0,
                      max=1e6, section="controller"),
    "ki_per_m_s": Param(float, 20.0, unit="1/(m s)", doc="speed fraction per metre-second",
                        min=0, max=1e6, section="controller"),
    "filter_samples": Param(int, 4, unit="1", doc="moving-average window, samples of the "
                            "stream", min=1, max=10_000, section="controller"),
    "rate_hz": Param(float, 100.0, unit="Hz", doc="control loop rate", min=0, min_open=True,
                     max=1000, section="controller"),
    "stream_rate_hz": replace(STREAM_RATE, default=200.0, section="controller"),
    "max_speed_fraction": Param(float, 1.0, unit="1", doc="|u| limit (inside the rig's "
                                "speed_fraction limits)", min=0, min_open=True, max=1,
                                section="controller"),
    "integral_band_m": Param(float, 0.002, unit="m", doc="integrate only while |error| <= "
                             "this (integral separation)", min=0, max=1,
                             section="controller"),
}
#: The targets of a protocol file's [target] (the command's target options override them).
TARGET: dict[str, Param] = {
    "tendons": Param("ints", [1], unit="1", doc="tendons controlled, numbered from 1", min=1,
                     max=64, min_items=1, max_items=64, section="target"),
    "step_m": Param(float, None, unit="m", doc="step of the tendon length", min=-1, max=1,
                    section="target"),
    "length_m": Param(float, None, unit="m", doc="target tendon length", min=0, min_open=True,
                      max=10, section="target"),
    "step_at_s": Param(float, 0.5, unit="s", doc="when the step comes", min=0, max=86400,
                       section="target"),
    "duration_s": Param(float, None, unit="s", doc="length of the control phase", min=0,
                        min_open=True, max=86400, section="target"),
    "sequence": Param("rows", None, doc="[[t_s, length_m, ...], ...]: targets from each time",
                      min_items=1, max_items=100_000, section="target"),
    "measure": Param(str, None, doc="stretch, counters or truth", section="target"),
}
CONTROL = protocol_files.ProtocolSpec("control", {**GAINS, **TARGET},
                                      "PI control of tendon lengths (seed 003, sec. 6.3)")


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


# --- the runner step ------------------------------------------------------------------------
class _Bookkeeper:
    """Session writes and subscribers off the real-time loop's thread.

    The loop thread reads the device, drains the wire log and sends the commands; this thread
    stores what it hands over (samples, wire chunks, control rows) and calls the subscribers,
    so an HDF5 write (a few ms every 0.1 s) or a slow terminal never delays a tick. With the
    interpreter's switch interval shortened, the loop thread waits at most one HDF5 call for
    the GIL. An error here (a full disk, the board's watchdog alert) is re-raised in the loop.
    """

    def __init__(self, runner: Runner):
        self.runner = runner
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="softlab-bookkeeper",
                                       daemon=True)
        self.thread.start()

    def store(self, batch, rx, tx) -> None:
        self.queue.put(("store", batch, rx, tx))

    def append(self, group: str, row) -> None:
        self.queue.put(("append", group, row))

    def check(self) -> None:
        if self.error is not None:
            raise self.error

    def _run(self) -> None:
        while True:
            item = self.queue.get()
            if item is None:
                return
            if self.error is not None:
                continue
            try:
                if item[0] == "store":
                    self.runner.store(*item[1:])
                else:
                    self.runner.session.append(item[1], item[2])
            except BaseException as exc:  # noqa: BLE001 - handed to the loop thread
                self.error = exc

    def close(self) -> None:
        """Store everything queued, then stop (the loop thread waits).

        A further Ctrl-C cannot cut this short: the Runner closes the session next, and it must
        not close it under a thread still writing (the interrupt is already recorded as a stop
        request, so the run still ends ``interrupted``).
        """
        self.queue.put(None)
        while self.thread.is_alive():
            try:
                self.thread.join()
            except KeyboardInterrupt:
                self.runner.state.stop_requested = True


class _Inline:
    """The same interface, synchronous (virtual time: deterministic)."""

    def __init__(self, runner: Runner):
        self.runner = runner

    def store(self, batch, rx, tx) -> None:
        self.runner.store(batch, rx, tx)

    def append(self, group: str, row) -> None:
        self.runner.session.append(group, row)

    def check(self) -> None:
        pass

    def close(self) -> None:
        pass


def _wait_until(clock, due: float, realtime: bool) -> None:
    left = due - clock.now()
    if left <= 0:
        return
    if not realtime:
        clock.sleep(left)
        return
    if left > SPIN_S:
        time.sleep(left - SPIN_S)
    while clock.now() < due:
        pass


class ControlLoop:
    """The ``control`` step's handler on one runner (:meth:`install`): keeps the loop's ``log``
    (also after an error) and its ``results`` (the step response's figures) for the protocol
    that ran it; the step replies with both."""

    def __init__(self) -> None:
        self.log: dict[str, np.ndarray] = {}
        self.results: dict[str, Any] = {}

    def install(self, runner: Runner) -> ControlLoop:
        runner.register("control", self)
        return self

    def __call__(self, runner: Runner, spec: ControlSpec) -> dict[str, Any]:
        return control_loop(runner, spec, self)


def control_loop(runner: Runner, spec: ControlSpec,
                 keep: ControlLoop | None = None) -> dict[str, Any]:
    """The ``control`` step: the fixed-rate loop (measure, :class:`softlab.numerics.control.PILaw`,
    send the speeds) for ``spec.duration_s``; replies ``{"log": the loop's log, "results": its
    figures}`` (``keep`` gets the log also after an error)."""
    d = runner.device
    names = d.channel_names
    g = spec.gains
    period = 1.0 / g.rate_hz
    n_act = len(spec.arm.names)
    meas_cols = [names.index(c) for c in spec.measurement.channels]
    count_cols = runner.count_cols
    truth_meas = None
    if spec.measurement.kind != "truth" and TruthMeasurement.available(d.rig, names):
        # The rig streams the sensors' true lengths (a simulator): the report compares.
        truth_meas = TruthMeasurement(d.rig, spec.arm)
        truth_cols = [names.index(c) for c in truth_meas.channels]
    law = ctl.PILaw(g.kp_per_m, g.ki_per_m_s, period, spec.u_limits[:, 0], spec.u_limits[:, 1],
                    window=g.filter_samples, tendons=spec.tendons, actuators=n_act, sign=-1.0,
                    integral_band=g.integral_band_m)
    runner.session.event(runner.now(), "control", **spec.describe())
    c_lo, c_hi = spec.arm.count_limits[:, 0], spec.arm.count_limits[:, 1]
    clock = d.clock
    realtime = d.realtime
    switch = sys.getswitchinterval()
    gc_was_enabled = gc.isenabled()
    if realtime:
        # Wake on time even while another thread (a live display) holds the GIL, and no
        # cyclic-GC pause inside a period (gen-0 collections run in the slack instead).
        gc.collect()
        gc.disable()
        sys.setswitchinterval(min(switch, SWITCH_INTERVAL_S))
    keeper = _Bookkeeper(runner) if realtime else _Inline(runner)
    start = clock.now()
    last_sample = start
    if np.all(np.isfinite(runner.latest[meas_cols])):
        # Start from the newest sample the baseline acquisition stored.
        law.start(spec.measurement(runner.latest[meas_cols][None, :])[0, spec.tendons])
    board_time = runner.latest_t
    log = _LoopLog(spec, start, runner.t0)
    truth_t: list[np.ndarray] = []
    truth_v: list[np.ndarray] = []
    previous = math.nan
    k = 0
    try:
        while not runner.state.stop_requested:
            due = start + k * period
            if due - start >= spec.duration_s - 1e-9:
                break
            _wait_until(clock, due, realtime)
            tick = clock.now()
            batch = d.read_batch(0.0)
            if len(batch):
                counts = batch.values[-1, count_cols]
                bad = (counts < c_lo[:len(counts)]) | (counts > c_hi[:len(counts)])
                if np.any(bad):
                    keeper.store(batch, *d.wire.drain())
                    i = int(np.flatnonzero(bad)[0])
                    raise LimitError(f"{spec.arm.names[i]} reached counter {counts[i]:g}, "
                                     f"outside its limits [{c_lo[i]:g}, {c_hi[i]:g}]: "
                                     "stopped")
                lengths = spec.measurement(batch.values[:, meas_cols])[:, spec.tendons]
                last_sample = tick
            else:
                lengths = np.empty((0, len(spec.tendons)))
                if tick - last_sample > STALE_S:
                    keeper.store(batch, *d.wire.drain())
                    raise DeviceError(f"no samples from the board for "
                                      f"{tick - last_sample:.2f} s during closed-loop "
                                      "control: stopped")
            reference = spec.schedule.at(tick - start)
            speeds = law.tick(lengths, reference)
            d.set_speeds(speeds)
            runner.commanded()
            # Book-keeping after the command, in the period's slack: the session (HDF5
            # writes every 0.1 s), the subscribers, the ground truth for the report.
            keeper.store(batch, *d.wire.drain())
            keeper.check()
            if len(batch):
                board_time = float(batch.board_time[-1])
            if len(batch) and truth_meas is not None:
                truth_t.append(batch.board_time + (runner.align or 0.0))
                truth_v.append(truth_meas(batch.values[:, truth_cols]))
            if realtime and k % 100 == 50:
                gc.collect(0)
            log.add(tick, tick - previous, tick - due, len(batch), reference, law)
            previous = tick
            row = {"t": [tick - runner.t0], "seq": [k], "board_time": [board_time],
                   "host_time": [tick - runner.t0], "period": [log.periods[-1]],
                   "lateness": [log.late[-1]], "samples_used": [float(len(batch))]}
            for i, n in enumerate(spec.names):
                row[f"target_{n}"] = [reference[i]]
                row[f"measured_{n}"] = [law.measured[i]]
                row[f"filtered_{n}"] = [law.filtered[i]]
                row[f"speed_{n}"] = [law.u[i]]
            keeper.append("control", row)
            k += 1
        if not runner.state.stop_requested:
            d.set_speeds(np.zeros(n_act))
            runner.commanded()
    finally:
        keeper.close()
        if realtime:
            sys.setswitchinterval(switch)
            if gc_was_enabled:
                gc.enable()
        arrays = log.arrays(truth_t, truth_v)
        if keep is not None:
            keep.log = arrays
    keeper.check()
    results = analyse(spec, arrays, virtual=not realtime)
    if keep is not None:
        keep.results = results
    runner.session.set_attrs("control", **{k: (json.dumps(v) if isinstance(v, dict | list)
                                               else _attr(v))
                                           for k, v in results.items()})
    runner.session.event(runner.now(), "control_result", **results)
    return {"log": arrays, "results": results}


class _LoopLog:
    """The loop's record, tick by tick, as arrays at the end (also after an error)."""

    def __init__(self, spec: ControlSpec, start: float, t0: float):
        self.spec, self.start, self.t0 = spec, start, t0
        self.ticks, self.periods, self.late, self.used = [], [], [], []
        self.targets, self.measured, self.filtered, self.speeds = [], [], [], []

    def add(self, tick, period, late, used, reference, law: ctl.PILaw) -> None:
        self.ticks.append(tick)
        self.periods.append(period)
        self.late.append(late)
        self.used.append(used)
        self.targets.append(reference)
        self.measured.append(law.measured)
        self.filtered.append(law.filtered)
        self.speeds.append(law.u)

    def arrays(self, truth_t, truth_v) -> dict[str, np.ndarray]:
        spec = self.spec
        k_tendons = len(spec.tendons)
        log = {
            "t": np.asarray(self.ticks) - self.start, "period": np.asarray(self.periods),
            "lateness": np.asarray(self.late), "samples_used": np.asarray(self.used),
            "target": np.asarray(self.targets).reshape(-1, k_tendons),
            "measured": np.asarray(self.measured).reshape(-1, k_tendons),
            "filtered": np.asarray(self.filtered).reshape(-1, k_tendons),
            "speed": np.asarray(self.speeds).reshape(-1, k_tendons),
            "start": self.start - self.t0,
        }
        if truth_t and len(self.ticks):
            tt, tv = np.concatenate(truth_t), np.concatenate(truth_v)
            order = np.argsort(tt)
            log["truth"] = np.column_stack([
                np.interp(log["t"] + log["start"], tt[order], tv[order, j])
                for j in spec.tendons])
        return log


def _attr(v):
    if v is None:
        return "null"
    return v


def _clean(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def analyse(spec: ControlSpec, log: dict[str, np.ndarray], virtual: bool = False
            ) -> dict[str, Any]:
    """Step metrics per (tendon, step) and the loop's period jitter.

    Top-level metrics are the worst over every step of every controlled tendon (the largest
    rise and settling times, overshoot and steady-state error); ``steps`` lists each one.
    Against the measurement the controller used and, where the simulator's ground truth is
    there (``log["truth"]``), against the true tendon length (``truth_*``). A segment of the
    schedule is a step for a tendon when its target differs from the previous segment's (the
    first segment: from the measured length by more than 0.1 mm, about one counter step).
    """
    t = log["t"]
    g = spec.gains
    jitter = ctl.jitter(t, 1.0 / g.rate_hz)
    steps = []
    sched = spec.schedule
    edges = list(sched.times) + [spec.duration_s]
    truth_at = log.get("truth")
    for j in range(len(sched.times)):
        seg = (t >= edges[j] - 1e-9) & (t < edges[j + 1] - 1e-9)
        if seg.sum() < 3:
            continue
        for i, name in enumerate(spec.names):
            ref = sched.values[j, i]
            y = log["measured"][seg, i]
            tt = t[seg]
            finite = np.isfinite(y)
            if finite.sum() < 3:
                continue
            tt, y = tt[finite], y[finite]
            y0 = y[0]
            if (j > 0 and sched.values[j - 1, i] == ref) or (j == 0 and abs(ref - y0) < 1e-4):
                continue  # no step for this tendon here
            m = ctl.step_metrics(tt, y, ref, y0)
            entry = {"tendon": name, "start_s": float(edges[j]), "target_m": float(ref),
                     "from_m": float(y0), **{k: _clean(v) for k, v in m.as_dict().items()}}
            entry["steady_state_error_m"] = entry.pop("steady_state_error")
            entry["step_m"] = entry.pop("step")
            entry["final_m"] = entry.pop("final")
            if truth_at is not None:
                yt = truth_at[seg, i][finite]
                mt = ctl.step_metrics(tt, yt, ref, yt[0])
                for key, value in mt.as_dict().items():
                    if key in ("step", "final"):
                        continue
                    key = "steady_state_error_m" if key == "steady_state_error" else key
                    entry[f"truth_{key}"] = _clean(value)
            steps.append(entry)

    def worst(key):
        vals = [s[key] for s in steps if s.get(key) is not None]
        nan_seen = any(s.get(key) is None for s in steps)
        if not vals or nan_seen:
            return None
        return float(max(vals))

    out = {
        "rise_time_s": worst("rise_time_s"),
        "overshoot": worst("overshoot"),
        "settling_time_s": worst("settling_time_s"),
        "steady_state_error_m": worst("steady_state_error_m"),
        "period_jitter_p99_s": _clean(jitter["p99_s"]),
        "period_jitter_p50_s": _clean(jitter["p50_s"]),
        "period_jitter_max_s": _clean(jitter["max_s"]),
        "mean_period_s": _clean(jitter["mean_period_s"]),
        "ticks": int(len(t)),
        "clock": "virtual" if virtual else "real",
        "measurement": spec.measurement.kind,
        "measurement_label": spec.measurement.label,
    }
    if truth_at is not None:
        for key in ("rise_time_s", "overshoot", "settling_time_s", "steady_state_error_m"):
            out[f"truth_{key}"] = worst(f"truth_{key}")
    out["steps"] = steps
    return out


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


def make_spec(device_rig: Rig, tendons: list[int], schedule_or_initial, *, duration_s: float,
              gains: Gains, measurement: Measurement, arm: ik.TendonArm) -> ControlSpec:
    lo = np.maximum(arm.speed_limits[tendons, 0], -gains.max_speed_fraction)
    hi = np.minimum(arm.speed_limits[tendons, 1], gains.max_speed_fraction)
    spec = ControlSpec(tendons, [arm.names[i] for i in tendons], schedule_or_initial,
                       duration_s, gains, measurement, arm, np.column_stack([lo, hi]))
    check_targets(spec)
    return spec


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
