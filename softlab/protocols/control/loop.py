"""The ``control`` step: the fixed-rate PI loop (a handler registered per runner,
:class:`ControlLoop`), its bookkeeping off the loop's thread, and the step-response analysis.
"""

from __future__ import annotations

import gc
import json
import math
import queue
import sys
import threading
import time
from typing import Any

import numpy as np

from softlab.errors import DeviceError, LimitError
from softlab.formats.json_values import json_safe
from softlab.numerics import control as ctl
from softlab.protocols.control.measurement import TruthMeasurement
from softlab.protocols.control.spec import ControlSpec
from softlab.protocols.runner import (
    Runner,
)

#: Real-time loops spin-wait the last this much of each period (time.sleep overshoots).
SPIN_S = 0.0005


#: A loop that receives no sample for this long fails: the stream has stopped.
STALE_S = 0.5


#: The interpreter's thread switch interval during a real-time loop (default 5 ms).
SWITCH_INTERVAL_S = 0.0002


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
                     "from_m": float(y0), **{k: json_safe(v) for k, v in m.as_dict().items()}}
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
                    entry[f"truth_{key}"] = json_safe(value)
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
        "period_jitter_p99_s": json_safe(jitter["p99_s"]),
        "period_jitter_p50_s": json_safe(jitter["p50_s"]),
        "period_jitter_max_s": json_safe(jitter["max_s"]),
        "mean_period_s": json_safe(jitter["mean_period_s"]),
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

