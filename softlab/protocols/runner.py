"""Plans and the runner that executes them.

A protocol is a *plan*: a generator of small :class:`Msg` steps ("phase", "stream", "acquire",
"command", "wait"). The :class:`Runner` executes them against a Device and a SessionWriter:

* every sample batch is written to the session (samples, ground truth, raw wire traffic) and then
  handed to the subscribers (live displays), which never sit inside the acquisition loop;
* Ctrl-C once finishes the current step, then brings the rig to its safe state and closes the
  file as ``interrupted``; twice aborts at once, and still stops the rig and closes the file;
* any exception sends stop-all and closes the file as ``failed``; the finalization itself is
  guarded against a further interrupt.

Because a plan is only data until a runner iterates it, the same plan can be limit-checked as a
whole before anything moves (:func:`collect`), dry-run, or run on a simulator or a replay.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from softlab.device.base import Device, SampleBatch
from softlab.errors import DeviceError, SoftlabError
from softlab.signals import StopOnSignals as _Interrupts  # SIGINT, SIGTERM, SIGHUP
from softlab.store import SessionWriter

BATCH_S = 0.1  # samples are read and written in batches of about this long


@dataclass(frozen=True)
class Msg:
    kind: str
    args: dict[str, Any] = field(default_factory=dict)


def phase(name: str, **info: Any) -> Msg:
    return Msg("phase", {"name": name, **info})


def stream(rate_hz: float) -> Msg:
    return Msg("stream", {"rate_hz": rate_hz})


def stop_stream() -> Msg:
    return Msg("stop_stream")


def acquire(duration_s: float) -> Msg:
    """Read and store samples for ``duration_s`` seconds of the device's clock."""
    return Msg("acquire", {"duration_s": duration_s})


def command(name: str, *values: float) -> Msg:
    """An actuator command: speeds, targets, set_counters, calibrate_counters, stop_all."""
    return Msg("command", {"name": name, "values": list(values)})


def checkpoint() -> Msg:
    return Msg("checkpoint")


def collect(plan: Iterable[Msg]) -> list[Msg]:
    """Every step of a plan, without running it (for limit checks and dry runs)."""
    return list(plan)


Subscriber = Callable[[SampleBatch, "RunState"], None]


@dataclass
class RunState:
    """What subscribers see after each batch."""

    elapsed_s: float = 0.0
    samples: int = 0
    lost: int = 0
    corrupt: int = 0
    phase: str = ""
    duration_s: float | None = None
    rate_hz: float = 0.0
    stop_requested: bool = False


@dataclass
class RunResult:
    exit_status: str
    reason: str
    samples: int
    lost: int
    corrupt: int
    error: BaseException | None = None


class Runner:
    """Executes a plan on a device, writing to a session."""

    def __init__(self, device: Device, session: SessionWriter,
                 subscribers: Iterable[Subscriber] = (), batch_s: float = BATCH_S):
        self.device = device
        self.session = session
        self.subscribers = list(subscribers)
        self.batch_s = batch_s
        self.state = RunState()
        self.truth_names = set(device.rig.truth_names)
        names = device.channel_names
        self._sample_cols = [i for i, n in enumerate(names) if n not in self.truth_names]
        self._truth_cols = [i for i, n in enumerate(names) if n in self.truth_names]
        self._names = names
        self._t0 = device.clock.now()
        self._align: float | None = None
        self._moved = False
        self._streaming = False
        self.keepalive_s = max(0.05, device.rig.serial.watchdog_s / 4)

    # --- time -------------------------------------------------------------------------------
    def now(self) -> float:
        """Seconds since the session started, on the device's clock."""
        return self.device.clock.now() - self._t0

    # --- steps ------------------------------------------------------------------------------
    def _store(self, batch: SampleBatch, rx=None, tx=None) -> None:
        """Write a batch (and the wire chunks, drained here unless given), then notify.

        A watchdog alert from the board while actuators may move fails the run: the board has
        stopped them, so the protocol can no longer do what it planned.
        """
        s = self.session
        if rx is None:
            rx, tx = self.device.wire.drain()
        if len(batch):
            host = batch.host_time - self._t0
            if self._align is None:
                # The last sample of the first batch waited least for the host: align to it.
                self._align = float(host[-1] - batch.board_time[-1])
            t = batch.board_time + self._align
            index = {"t": t, "seq": batch.seq, "board_time": batch.board_time, "host_time": host}
            s.append("samples", {**index, **{self._names[i]: batch.values[:, i]
                                             for i in self._sample_cols}})
            if self._truth_cols:
                s.append("truth", {**index, **{self._names[i]: batch.values[:, i]
                                               for i in self._truth_cols}})
        s.append_wire(rx, tx, t_offset=self._t0)
        stats = self.device.stats
        s.update_counters(stats.lost, stats.corrupt)
        alerts = list(stats.alerts)
        new_alerts = alerts[self._alerts_seen:]
        for t_alert, text in new_alerts:
            s.event(t_alert - self._t0, "alert", message=text)
        self._alerts_seen = len(alerts)
        st = self.state
        st.elapsed_s = self.now()
        st.samples = stats.samples
        st.lost, st.corrupt = stats.lost, stats.corrupt
        for sub in self.subscribers:
            sub(batch, st)
        if self._moved and any(text.startswith("E5") for _, text in new_alerts):
            raise DeviceError("the board's watchdog stopped the actuators: the host was silent "
                              "for longer than the rig's watchdog_s")

    _alerts_seen = 0

    def _acquire(self, duration_s: float) -> None:
        end = self.now() + duration_s
        st = self.state
        st.duration_s = duration_s
        while not st.stop_requested:
            left = end - self.now()
            if left <= 1e-9:
                break
            # In virtual time nothing waits: read longer stretches, fewer calls.
            step = self.batch_s * (10 if self.device.clock.virtual else 1)
            if self._moved:
                step = min(step, self.keepalive_s)
            batch = self.device.read_batch(min(step, left))
            self._store(batch)
            self._keepalive()
            if self.device.exhausted:
                self.session.event(self.now(), "end_of_replay")
                st.stop_requested = True
                self._end_reason = "the replay ended"
                break

    _end_reason = ""
    _last_command = 0.0

    def _keepalive(self) -> None:
        """While actuators may move, keep the board's watchdog from stopping them."""
        if self._moved and self.now() - self._last_command >= self.keepalive_s:
            self.device.keepalive()
            self._last_command = self.now()

    def _execute(self, msg: Msg) -> None:
        d = self.device
        k, a = msg.kind, msg.args
        if k == "phase":
            self.state.phase = a["name"]
            self.session.event(self.now(), "phase", **a)
            # A phase boundary is a checkpoint: flush, and fsync unless one ran < 1 s ago
            # (protocols with hundreds of short phases would otherwise spend their time there).
            self.session.flush(fsync=self.session.since_fsync() >= 1.0)
        elif k == "stream":
            d.start_stream(a["rate_hz"])
            self._streaming = True
            self.state.rate_hz = a["rate_hz"]
            self.session.event(self.now(), "stream", rate_hz=a["rate_hz"])
        elif k == "stop_stream":
            d.stop_stream()
            self._streaming = False
            self.session.event(self.now(), "stop_stream")
        elif k == "acquire":
            self._acquire(a["duration_s"])
        elif k == "command":
            name, values = a["name"], a["values"]
            self._last_command = self.now()
            self.session.event(self.now(), "command", name=name, values=values)
            if name == "speeds":
                self._moved = True
                d.set_speeds(values)
            elif name == "targets":
                self._moved = True
                d.set_targets(values)
            elif name == "set_counters":
                d.set_counters(int(values[0]))
            elif name == "calibrate_counters":
                self._moved = True
                d.calibrate_counters(int(values[0]))
            elif name == "stop_all":
                d.stop_all()
            else:
                raise ValueError(f"unknown command step '{name}'")
        elif k == "checkpoint":
            self.session.flush()
        else:
            raise ValueError(f"unknown plan step '{k}'")

    # --- running ----------------------------------------------------------------------------
    def run(self, plan: Iterator[Msg] | Iterable[Msg]) -> RunResult:
        status, reason, error = "ok", "", None
        interrupts = _Interrupts(self.state)
        with interrupts:
            try:
                for msg in plan:
                    if self.state.stop_requested:
                        break
                    self._execute(msg)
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
        stats = self.device.stats
        return RunResult(status, reason, self.session.samples, stats.lost, stats.corrupt, error)

    def _finish(self, status: str, reason: str) -> None:
        """Safe state, last batch, stop record. Never raises."""
        d = self.device
        if self._moved or status != "ok":
            d.stop_all()
        if status == "ok" and self._streaming:
            try:
                d.stop_stream()
            except DeviceError:
                pass
        try:
            self._store_tail()
            self.session.event(self.now(), "stop", status=status, reason=reason)
        except Exception:  # noqa: BLE001 - the stop record matters more
            pass
        self.session.close(status, reason)

    def _store_tail(self) -> None:
        """Samples already received but not yet stored (after a stop or an error)."""
        link = getattr(self.device, "link", None)
        if link is None:
            return
        try:
            decoded = link.take_samples()
            batch = self.device._accept(decoded.seq, decoded.board_us, decoded.values)
        except Exception:  # noqa: BLE001
            batch = SampleBatch.empty(len(self._names))
        self._store(batch)


__all__ = ["Msg", "Runner", "RunResult", "RunState", "acquire", "checkpoint", "collect",
           "command", "phase", "stop_stream", "stream"]
