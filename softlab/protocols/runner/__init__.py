"""Plans and the runner that executes them.

A protocol is a *plan*: a generator of small :class:`Msg` steps ("phase", "stream", "acquire",
"command", "settle", "mark", ...). The :class:`Runner` executes them against a Device and a
SessionWriter, each step by the handler in its own table (the built-in steps of
:data:`BUILTIN_HANDLERS`; a protocol that needs a step of its own registers it on its runner,
:meth:`Runner.register`, as ``control`` and ``move`` do, instead of subclassing the runner), and
sends each step's reply back into the plan, so a plan that reacts to readings does it through
the runner::

    reading = yield acquire(0.5)          # a Reading: the newest value of every channel
    if reading["tip_z"] < 0.1: ...
    info = yield settle(targets, 2, 0.1, 5.0)   # the settle record: reached, after_s, counts

* every sample batch is written to the session (samples, ground truth, raw wire traffic) and then
  handed to the subscribers (live displays), which never sit inside the acquisition loop;
* Ctrl-C once finishes the current step, then brings the rig to its safe state and closes the
  file as ``interrupted``; twice aborts at once, and still stops the rig and closes the file;
* any exception sends stop-all and closes the file as ``failed``; the finalization itself is
  guarded against a further interrupt.

Because a plan is only data until a runner iterates it, the same plan can be limit-checked as a
whole before anything moves (:func:`collect`, :func:`check_limits`), dry-run, or run on a
simulator or a replay: the steps and those checks are :mod:`softlab.protocols.runner.plan`,
re-exported here.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from softlab.device.base import Device, SampleBatch
from softlab.errors import DeviceError, SoftlabError
from softlab.protocols.runner.plan import (
    MAX_PLAN_STEPS,
    Msg,
    acquire,
    actuator_motion,
    check_limits,
    checkpoint,
    collect,
    command,
    label,
    phase,
    planned_duration,
    settle,
    stop_stream,
    stream,
)
from softlab.rigs import counter_channels
from softlab.signals import StopOnSignals  # SIGINT, SIGTERM, SIGHUP

if TYPE_CHECKING:  # the store (h5py) loads when a session is created, not with the runner
    from softlab.store import SessionWriter

BATCH_S = 0.1  # samples are read and written in batches of about this long
#: Chunk of acquisition while actuators may move, for the protocols that ask for it
#: (``moving_chunk_s``): bounds the Ctrl-C -> stop-all latency.
MOVING_CHUNK_S = 0.05


Subscriber = Callable[[SampleBatch, "RunState"], None]
#: A step handler: ``handler(runner, **msg.args) -> reply`` (the reply goes back into the plan).
#: It may use the runner's public interface (:meth:`Runner.hold`, :meth:`Runner.store`,
#: :meth:`Runner.commanded`, ``latest``, ``counts``, ``session``, ``device``, ``state``).
Handler = Callable[..., Any]


@dataclass
class Reading:
    """The reply of an acquiring step: the newest value of every channel (NaN before any).

    ``reading["tip_z"]`` is one channel's newest value; ``batch`` holds every sample the step
    stored when the step asked for them (``acquire(..., samples=True)``), else None.
    """

    names: list[str]
    values: np.ndarray
    board_time: float
    batch: SampleBatch | None = None

    def __getitem__(self, name: str) -> float:
        return float(self.values[self.names.index(name)])


@dataclass
class RunState:
    """What subscribers see after each batch."""

    elapsed_s: float = 0.0
    samples: int = 0
    lost: int = 0
    corrupt: int = 0
    phase: str = ""
    phase_info: dict[str, Any] = field(default_factory=dict)  # the current phase's fields
    duration_s: float | None = None
    rate_hz: float = 0.0
    stop_requested: bool = False
    labels: dict[str, Any] = field(default_factory=dict)


@dataclass
class RunResult:
    exit_status: str
    reason: str
    samples: int
    lost: int
    corrupt: int
    error: BaseException | None = None


def install_interrupts(state: RunState) -> StopOnSignals:
    """The run's stop-signal handling (SIGINT, SIGTERM, SIGHUP: once a stop request, twice an
    abort; :mod:`softlab.signals`), entered by :meth:`Runner.run` around the plan. The one
    place a run's signal handling is set up."""
    return StopOnSignals(state)


class Runner:
    """Executes a plan on a device, writing to a session.

    Every step is executed by the handler of its kind in this runner's table (the built-in
    steps, plus what :meth:`register` adds); its reply is sent back into the plan. The timed
    loop (:meth:`hold`: read, store, keepalive, honour a stop request, end of replay) serves
    every acquiring step. Once anything may move it reads in
    chunks of at most ``moving_chunk_s`` (when given) and the board's watchdog period, and a
    watchdog alert (``E5``) fails the run. It keeps the newest value of every channel
    (``latest``) and of every counter (``counts``), for ``settle`` and the plans; it holds no
    protocol's state (a protocol's handler object keeps its own). ``expected_s`` is the whole
    plan's planned length (the display's bar), else each acquiring step's own.
    """

    def __init__(self, device: Device, session: SessionWriter,
                 subscribers: Iterable[Subscriber] = (), batch_s: float = BATCH_S, *,
                 moving_chunk_s: float | None = None,
                 expected_s: float | None = None):
        self.device = device
        self.session = session
        self.subscribers = list(subscribers)
        self.batch_s = batch_s
        self.moving_chunk_s = moving_chunk_s
        self.handlers: dict[str, Handler] = dict(BUILTIN_HANDLERS)
        self.state = RunState()
        self.truth_names = set(device.rig.truth_names)
        names = device.channel_names
        self._sample_cols = [i for i, n in enumerate(names) if n not in self.truth_names]
        self._truth_cols = [i for i, n in enumerate(names) if n in self.truth_names]
        self._names = names
        self.t0 = device.clock.now()
        self.align: float | None = None
        self.moved = False
        self._streaming = False
        self.keepalive_s = max(0.05, device.rig.serial.watchdog_s / 4)
        self.expected_s = expected_s
        self.state.duration_s = expected_s
        pairs = counter_channels(device.rig)
        self.actuators = [a for a, _ in pairs]
        self.count_cols = [names.index(c) for _, c in pairs]
        self.latest = np.full(len(names), np.nan)
        self.latest_t = math.nan
        self.last_command = 0.0
        self._last_change = 0.0
        self._last_counts: np.ndarray | None = None
        #: A tracker beside the board (``--tracker``): its frames go to ``truth`` at its own
        #: times, the board's own truth columns (a twin's exact values) to ``simulator``.
        self.tracker = getattr(device, "tracker", None)
        self.truth_offset: float | None = None
        #: Called with each block of the tracker's frames (values (n, C), columns as
        #: ``tracker.channels``) as it is stored: a protocol's dwell (move's marks).
        self.frame_subscribers: list[Callable[[np.ndarray], None]] = []
        self._step: list[SampleBatch] | None = None  # samples of a step that asked for them
        #: A virtual clock that runs on by itself while the host reads (``avr://``'s chip
        #: clock, ``runs_on=True``; a simulator's waits for the host): steps end on the board's
        #: clock (:meth:`_until`), and a stopped stream's tail past the end is not kept.
        self.free_running = not device.realtime and bool(getattr(device.clock, "runs_on", False))
        #: For such a clock: where the last acquiring step
        #: ended on the device's clock (session s), the least lag of a sample's arrival behind
        #: its board time (the two clocks' offset), and the samples read past a step's end,
        #: held back for the next one (:meth:`_until`).
        self._held_until: float | None = None
        self._lag: float | None = None
        self._ahead: SampleBatch | None = None

    def register(self, kind: str, handler: Handler) -> None:
        """Register the handler of step ``kind`` for this runner (as Bluesky's
        ``RunEngine.register_command``); it replaces a built-in one of that kind."""
        self.handlers[kind] = handler

    # --- time -------------------------------------------------------------------------------
    def now(self) -> float:
        """Seconds since the session started, on the device's clock."""
        return self.device.clock.now() - self.t0

    @property
    def counts(self) -> np.ndarray:
        """The newest counter values, one per actuator with a counter (NaN before any)."""
        return self.latest[self.count_cols]

    def reading(self, batch: SampleBatch | None = None) -> Reading:
        return Reading(self._names, self.latest.copy(), self.latest_t, batch)

    def commanded(self, moves: bool = True) -> None:
        """Note that a command went out now (``moves``: actuators may move from now on)."""
        if moves:
            self.moved = True
        self.last_command = self.now()

    # --- storage and safety -----------------------------------------------------------------
    def store(self, batch: SampleBatch, rx=None, tx=None) -> None:
        """Write a batch (and the wire chunks, drained here unless given), then notify.

        A watchdog alert from the board while actuators may move fails the run: the board has
        stopped them, so the protocol can no longer do what it planned.
        """
        s = self.session
        if rx is None:
            rx, tx = self.device.wire.drain()
        if len(batch):
            host = batch.host_time - self.t0
            if self.align is None:
                # The last sample of the first batch waited least for the host: align to it.
                self.align = float(host[-1] - batch.board_time[-1])
            t = batch.board_time + self.align
            index = {"t": t, "seq": batch.seq, "board_time": batch.board_time, "host_time": host}
            s.append("samples", {**index, **{self._names[i]: batch.values[:, i]
                                             for i in self._sample_cols}})
            if self._truth_cols:
                s.append("simulator" if self.tracker is not None else "truth",
                         {**index, **{self._names[i]: batch.values[:, i]
                                      for i in self._truth_cols}})
        if self.tracker is not None:
            self._store_frames()
            s.maybe_flush()  # the samples' write no longer waits on truth rows of its own
        s.append_wire(rx, tx, t_offset=self.t0)
        stats = self.device.stats
        s.update_counters(stats.lost, stats.corrupt)
        alerts = list(stats.alerts)
        new_alerts = alerts[self._alerts_seen:]
        for t_alert, text in new_alerts:
            s.event(t_alert - self.t0, "alert", message=text)
        self._alerts_seen = len(alerts)
        if len(batch):
            self._track(batch)
        st = self.state
        st.elapsed_s = self.now()
        st.samples = stats.samples
        st.lost, st.corrupt = stats.lost, stats.corrupt
        for sub in self.subscribers:
            sub(batch, st)
        if self.moved and any(text.startswith("E5") for _, text in new_alerts):
            raise DeviceError("the board's watchdog stopped the actuators: the host was silent "
                              "for longer than the rig's watchdog_s")

    _alerts_seen = 0

    def _store_frames(self) -> None:
        """The tracker's frames since the last batch, into ``truth`` at the tracker's times.

        ``t`` = the tracker's own time + the clock offset of the first frames (their
        least-delayed one, less the latency the tracker reports): the moment each frame was
        taken, on the session's clock, as the board's first batch aligns the samples. The
        offset measured over every frame (``clock_offset_s``) and the arrival delays are
        stored at the end; the analyses use it (``SessionReader.truth_on_samples``).
        """
        frames = self.tracker.read()
        if not len(frames):
            return
        host = frames.host_time - self.t0
        if self.truth_offset is None:
            latency = self.tracker.latency_s or 0.0
            self.truth_offset = float(np.min(host - frames.tracker_time)) - latency
        columns = {"t": frames.tracker_time + self.truth_offset, "seq": frames.frame,
                   "board_time": frames.tracker_time, "host_time": host}
        columns.update({name: frames.values[:, i]
                        for i, name in enumerate(self.tracker.channels)})
        self.session.append("truth", columns)
        for subscriber in self.frame_subscribers:
            subscriber(frames.values)

    def _track(self, batch: SampleBatch) -> None:
        """The newest readings, the samples a step asked for, the last counter change."""
        self.latest = batch.values[-1].copy()
        self.latest_t = float(batch.board_time[-1])
        if self._step is not None:
            self._step.append(batch)
        if not self.count_cols:
            return
        counts = batch.values[:, self.count_cols]
        if self._last_counts is None:
            self._last_counts = counts[0]
        changed = np.flatnonzero(np.any(counts != np.vstack([self._last_counts,
                                                             counts[:-1]]), axis=1))
        if len(changed):
            # Board time of the last change, on the session's clock.
            self._last_change = float(batch.board_time[changed[-1]]) + (self.align or 0.0)
        self._last_counts = counts[-1]

    # --- the timed loop ---------------------------------------------------------------------
    def hold(self, duration_s: float, until: Callable[[], bool] | None = None) -> bool:
        """Acquire for ``duration_s`` (in short chunks while moving); True if ``until()``."""
        end = self.now() + duration_s
        st = self.state
        if self.expected_s is None:
            st.duration_s = duration_s
        self._held_until = None
        while not st.stop_requested:
            left = end - self.now()
            if left <= 1e-9:
                self._held_until = end
                return False
            # In virtual time nothing waits: read longer stretches, fewer calls.
            step = self.batch_s * (1 if self.device.realtime else 10)
            if self.moved:
                step = min(step, self.keepalive_s)
                if self.moving_chunk_s is not None:
                    step = min(step, self.moving_chunk_s)
            batch = self.device.read_batch(min(step, left))
            if self.free_running:
                batch = self._until(batch, end)
            self.store(batch)
            self._keepalive()
            if until is not None and until():
                return True
            if self.device.exhausted:
                self.session.event(self.now(), "end_of_replay")
                st.stop_requested = True
                self._end_reason = "the replay ended"
        return False

    _end_reason = ""

    def _until(self, batch: SampleBatch, end: float) -> SampleBatch:
        """A free-running virtual clock: the samples the board took by ``end`` (session s, on
        the device's clock), with those held back before; the later ones wait for the next
        step. Such a board (``avr://``) streams on while the host reads: what a step holds
        must not depend on how late the host read it."""
        if self._ahead is not None:
            batch, self._ahead = _joined(self._ahead, batch), None
        if not len(batch):
            return batch
        lag = float(np.min(batch.host_time - self.t0 - batch.board_time))
        self._lag = lag if self._lag is None else min(self._lag, lag)
        late = batch.board_time + self._lag > end + 1e-9
        if late.any():
            k = int(np.argmax(late))
            batch, self._ahead = _rows(batch, slice(None, k)), _rows(batch, slice(k, None))
        return batch

    def _store_stopped_stream(self) -> int:
        """After the stream's stop, on a free-running virtual clock: store what the board took
        up to the end of the last acquiring step, on its clock; the rows it streamed on while
        the stop command travelled are not the recording's (their number is returned, for the
        stop's event)."""
        batch = self.device.take_pending()
        if self._ahead is not None:
            batch, self._ahead = _joined(self._ahead, batch), None
        past = 0
        if len(batch) and self._held_until is not None and self._lag is not None:
            keep = batch.board_time + self._lag <= self._held_until + 1e-9
            past = int(np.count_nonzero(~keep))
            batch = _rows(batch, keep)
        self.store(batch)
        return past

    def _keepalive(self) -> None:
        """While actuators may move, keep the board's watchdog from stopping them."""
        if self.moved and self.now() - self.last_command >= self.keepalive_s:
            self.device.keepalive()
            self.last_command = self.now()

    def _execute(self, msg: Msg) -> Any:
        handler = self.handlers.get(msg.kind)
        if handler is None:
            raise ValueError(f"unknown plan step '{msg.kind}'")
        return handler(self, **msg.args)

    # --- running ----------------------------------------------------------------------------
    def _drive(self, plan: Iterator[Msg] | Iterable[Msg]) -> None:
        """Execute every step; a generator plan gets each step's reply back."""
        st = self.state
        if not hasattr(plan, "send"):
            for msg in plan:
                if st.stop_requested:
                    break
                self._execute(msg)
            return
        reply = None
        try:
            while True:
                try:
                    msg = plan.send(reply)
                except StopIteration:
                    return
                if st.stop_requested:
                    return
                reply = self._execute(msg)
        finally:
            plan.close()

    def run(self, plan: Iterator[Msg] | Iterable[Msg]) -> RunResult:
        status, reason, error = "ok", "", None
        interrupts = install_interrupts(self.state)
        with interrupts:
            try:
                if self.tracker is not None:
                    self.tracker.start()
                self._drive(plan)
                if self.state.stop_requested and interrupts.count:
                    status, reason = "interrupted", interrupts.reason()
                else:
                    reason = self._end_reason or "completed"
            except KeyboardInterrupt:
                status, reason = "interrupted", interrupts.reason(twice=True)
            except SoftlabError as exc:
                status, reason, error = "failed", str(exc), exc
            except Exception as exc:  # noqa: BLE001 - recorded, then re-raised by the caller
                status, reason, error = "failed", f"{type(exc).__name__}: {exc}", exc
            finally:
                interrupts.shield()
                self._finish(status, reason)
        if status == "ok":      # a stop signal while a complete run was finalized: the file
            interrupts.resume()  # is whole and in place; the command stops now
        stats = self.device.stats
        return RunResult(status, reason, self.session.samples, stats.lost, stats.corrupt, error)

    def _finish(self, status: str, reason: str) -> None:
        """Safe state, last batch, stop record. Never raises."""
        d = self.device
        if self.moved or status != "ok":
            d.stop_all()
        if status == "ok" and self._streaming:
            try:
                d.stop_stream()
            except DeviceError:
                pass
        try:
            self._store_tail()
            if self.tracker is not None:
                info = self.tracker.describe()  # its offset is against the device's clock
                info["clock_offset_s"] -= self.t0 + (self.tracker.latency_s or 0.0)
                info["t_offset_s"] = (float("nan") if self.truth_offset is None
                                      else self.truth_offset)
                self.session.set_attrs("truth", **info)
            self.session.event(self.now(), "stop", status=status, reason=reason)
        except Exception:  # noqa: BLE001 - the stop record matters more
            pass
        self.session.close(status, reason)

    def _store_tail(self) -> None:
        """Samples already received but not yet stored (after a stop or an error)."""
        try:
            batch = self.device.take_pending()
        except Exception:  # noqa: BLE001
            batch = SampleBatch.empty(len(self._names))
        if self._ahead is not None:  # held back past a step's end: the run ended otherwise
            batch, self._ahead = _joined(self._ahead, batch), None
        self.store(batch)


def _rows(batch: SampleBatch, index) -> SampleBatch:
    return SampleBatch(batch.seq[index], batch.board_time[index], batch.host_time[index],
                       batch.values[index])


def _joined(a: SampleBatch, b: SampleBatch) -> SampleBatch:
    return SampleBatch(*(np.concatenate([getattr(a, f), getattr(b, f)])
                         for f in ("seq", "board_time", "host_time", "values")))


# --- the built-in steps ---------------------------------------------------------------------
def _phase(runner: Runner, name: str, **info: Any) -> None:
    runner.state.phase = name
    runner.state.phase_info = dict(info)
    runner.session.event(runner.now(), "phase", name=name, **info)
    # A phase boundary is a checkpoint: flush, and fsync unless one ran < 1 s ago
    # (protocols with hundreds of short phases would otherwise spend their time there).
    runner.session.flush(fsync=runner.session.since_fsync() >= 1.0)


def _stream(runner: Runner, rate_hz: float) -> None:
    from softlab.device import codec

    codec.expect(0)  # SOFTLAB_WIRE_KERNEL=numba: compiled now, before the stream runs
    runner._lag = None  # a new stream: its board times are unwrapped afresh
    runner.device.start_stream(rate_hz)
    runner._streaming = True
    runner.state.rate_hz = rate_hz
    runner.session.event(runner.now(), "stream", rate_hz=rate_hz)


def _stop_stream(runner: Runner) -> None:
    runner.device.stop_stream()
    runner._streaming = False
    past = runner._store_stopped_stream() if runner.free_running else 0
    runner.session.event(runner.now(), "stop_stream",
                         **({"past_the_end_samples": past} if past else {}))


def _acquire(runner: Runner, duration_s: float, samples: bool = False) -> Reading:
    if runner._streaming and not runner.device.realtime:
        # A long stream on the virtual clock: the wire's compiled pass pays for its compile
        # (codec.KERNEL_MIN_LINES). Never on a real clock, where the host keeps up anyway and
        # a compile's seconds would stall the reads of a running stream.
        from softlab.device import codec

        codec.expect(duration_s * (runner.state.rate_hz or 0.0))
    if not samples:
        runner.hold(duration_s)
        return runner.reading()
    runner._step = []
    try:
        runner.hold(duration_s)
        kept = runner._step
    finally:
        runner._step = None
    if not kept:
        return runner.reading(SampleBatch.empty(len(runner._names)))
    return runner.reading(SampleBatch(*(np.concatenate([getattr(b, f) for b in kept])
                                        for f in ("seq", "board_time", "host_time", "values"))))


#: Command steps: name -> (the device method's call, whether actuators may move after it).
_COMMANDS: dict[str, tuple[Callable[[Device, list], None], bool]] = {
    "speeds": (lambda d, v: d.set_speeds(v), True),
    "targets": (lambda d, v: d.set_targets(v), True),
    "set_counters": (lambda d, v: d.set_counters(int(v[0])), False),
    "calibrate_counters": (lambda d, v: d.calibrate_counters(int(v[0])), True),
    "stop_all": (lambda d, v: d.stop_all(), False),
}


def _command(runner: Runner, name: str, values: list) -> None:
    runner.last_command = runner.now()
    runner.session.event(runner.now(), "command", name=name, values=values)
    if name not in _COMMANDS:
        raise ValueError(f"unknown command step '{name}'")
    call, moves = _COMMANDS[name]
    if not runner.device.can_actuate and name != "stop_all":
        from softlab.device.csvboard import REFUSE_ACTUATORS
        from softlab.errors import BadInput

        raise BadInput(REFUSE_ACTUATORS)
    if moves:
        runner.moved = True
    call(runner.device, values)


def _checkpoint(runner: Runner) -> None:
    runner.session.flush()


def _label(runner: Runner, **info: Any) -> None:
    if info:
        runner.state.labels.update(info)
    else:
        runner.state.labels.clear()


def _settle(runner: Runner, targets, tolerance_counts, hold_s, timeout_s, label) -> dict:
    targets = np.asarray(targets, dtype=float)
    start = runner.now()

    def arrived() -> bool:
        counts = runner.counts
        return bool(np.all(np.abs(counts - targets) <= tolerance_counts)
                    and runner.now() - runner._last_change >= hold_s)

    reached = runner.hold(timeout_s, until=arrived) or arrived()
    info = {"label": label, "reached": reached, "after_s": runner.now() - start,
            "counts": runner.counts.tolist(), "targets": targets.tolist()}
    runner.session.event(runner.now(), "settled", **info)
    return info


#: The steps every runner executes; a protocol adds its own per runner (:meth:`Runner.register`).
BUILTIN_HANDLERS: dict[str, Handler] = {
    "phase": _phase, "stream": _stream, "stop_stream": _stop_stream, "acquire": _acquire,
    "command": _command, "checkpoint": _checkpoint, "label": _label, "settle": _settle,
}


__all__ = ["BUILTIN_HANDLERS", "MAX_PLAN_STEPS", "MOVING_CHUNK_S", "Msg", "Reading", "Runner",
           "RunResult", "RunState", "acquire", "actuator_motion", "check_limits", "checkpoint",
           "collect", "command", "install_interrupts", "label", "phase", "planned_duration",
           "settle", "stop_stream", "stream"]
