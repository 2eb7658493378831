"""The one Device interface every backend presents to the protocols.

A protocol sees a :class:`Device`: identify, stream or poll samples in batches, command the
actuators, stop. :class:`WireDevice` implements it over a :class:`~softlab.device.link.Link`
(serial ports, simulated boards, recorded byte streams);
:class:`~softlab.device.replay.ReplayDevice` implements it over the decoded samples of a
session file.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from softlab.device.codec import Identification
from softlab.device.link import Clock, Link, WireLog
from softlab.errors import DeviceError, DeviceLost, EndOfReplay, LimitError, ProtocolError
from softlab.rigs import Rig

SEQ_WRAP = 2**32
US_WRAP = 2**32


@dataclass
class SampleBatch:
    """Samples in arrival order. ``values`` has shape (n, C), columns as ``Device.channels``."""

    seq: np.ndarray          # (n,) int64, unwrapped sequence numbers
    board_time: np.ndarray   # (n,) float64 s, the board's clock, unwrapped
    host_time: np.ndarray    # (n,) float64 s, the host clock when the sample arrived
    values: np.ndarray       # (n, C) float64, SI units of each channel

    def __len__(self) -> int:
        return len(self.seq)

    @classmethod
    def empty(cls, n_channels: int) -> SampleBatch:
        return cls(np.empty(0, np.int64), np.empty(0), np.empty(0), np.empty((0, n_channels)))


@dataclass
class LinkStats:
    """Counters a recording reports: samples kept, lost (sequence gaps), corrupt (rejected)."""

    samples: int = 0
    lost: int = 0
    corrupt: int = 0
    alerts: list[tuple[float, str]] = field(default_factory=list)


class Device:
    """Base class: what every backend provides. Subclasses fill in the methods."""

    kind = "device"
    url: str
    rig: Rig
    info: Identification
    clock: Clock
    stats: LinkStats
    wire: WireLog
    exhausted = False  # a replay that has no more samples

    @property
    def channels(self) -> list[tuple[str, str]]:
        return list(self.info.channels)

    @property
    def simulated(self) -> bool:
        """True for a simulated board (its plant can be driven by a plan: a pusher, say)."""
        return self.kind == "sim"

    @property
    def channel_names(self) -> list[str]:
        return [n for n, _ in self.info.channels]

    def __enter__(self) -> Device:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start_stream(self, rate_hz: float) -> None:
        raise NotImplementedError

    def stop_stream(self) -> None:
        raise NotImplementedError

    def read_batch(self, wait_s: float) -> SampleBatch:
        """Samples that arrived within ``wait_s`` seconds (of the device's clock)."""
        raise NotImplementedError

    def take_pending(self) -> SampleBatch:
        """Samples already received but not yet handed over (read after a stop or an error)."""
        return SampleBatch.empty(len(self.channels))

    def read_now(self) -> dict[str, float]:
        """One reading of every channel (the ``r`` command)."""
        raise NotImplementedError

    def set_speeds(self, speeds) -> None:
        raise NotImplementedError

    def set_targets(self, counts) -> None:
        raise NotImplementedError

    def set_counters(self, count: int) -> None:
        raise NotImplementedError

    def calibrate_counters(self, count: int) -> None:
        raise NotImplementedError

    def keepalive(self) -> None:
        raise NotImplementedError

    def stop_all(self) -> None:
        """Stop every actuator and streaming. Must not raise if the device is already gone."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class WireDevice(Device):
    """A board speaking the wire protocol over a transport (serial, simulated, recorded)."""

    kind = "wire"

    def __init__(self, url: str, transport, rig: Rig | None, wire_log: bool = True,
                 kind: str = "serial"):
        self.url = url
        self.kind = kind
        self.wire = WireLog(enabled=wire_log)
        self.link = Link(transport, self.wire)
        self.clock = transport.clock
        self.stats = LinkStats()
        self._rejected = 0  # samples and readings this side refused; the link counts its own
        self._rig = rig
        self._last_seq: int | None = None
        self._last_us: int | None = None
        self._us_base = 0
        self._poll_hz = 0.0
        self._poll_next = 0.0
        self._poll_seq = 0
        self._moved = False
        self._closed = False

    # --- opening ----------------------------------------------------------------------------
    def open(self) -> WireDevice:
        """Identify the board and set it up; on any failure the port is closed again."""
        try:
            return self._open()
        except BaseException:
            self._closed = True
            try:
                self.link.close()
            except Exception:  # noqa: BLE001 - the original error matters
                pass
            raise

    def _open(self) -> WireDevice:
        serial = self._rig.serial if self._rig is not None else None
        banner_timeout = serial.banner_timeout_s if serial else 3.0
        reply_timeout = serial.reply_timeout_s if serial else 0.5
        self.reply_timeout = reply_timeout
        info = None
        payload = self.link.wait_reply((b"I",), banner_timeout) if (
            serial is None or serial.reset_on_open) else None
        if payload is None:
            try:
                payload = self.link.request("i", reply=b"I", timeout=reply_timeout, retries=2)
            except (DeviceLost, ProtocolError):
                payload = None
        if payload is not None:
            info = Identification.decode(payload)
        else:
            info = self._identify_thesis_board(reply_timeout)
        self.info = info
        self.rig = self._check_rig(info)
        self.link.require_check = info.protocol >= 1
        self.link.n_channels = len(info.channels)
        if info.protocol >= 1:
            self.link.request("w", int(round(self.rig.serial.watchdog_s * 1000)),
                              timeout=reply_timeout)
        return self

    def _identify_thesis_board(self, timeout: float) -> Identification:
        """A protocol-0 board (the thesis's firmware) answers ``r`` but not ``i``."""
        try:
            self.link.send("r")
            reply = self.link.wait_reply((b"R",), timeout)
        except ProtocolError:
            reply = None
        if reply is None:
            raise DeviceError(f"no identification from the board at {self.url} within "
                              f"{timeout:g} s: is it a softlab board, and is the baud rate right?")
        if self._rig is None:
            raise DeviceError(f"the board at {self.url} does not identify itself (protocol 0): "
                              "name its rig with --rig")
        names = self._rig.channel_names
        if len(reply[1:].split(b",")) != len(names):
            raise DeviceError(f"the board at {self.url} reports {len(reply[1:].split(b','))} "
                              f"values; rig '{self._rig.name}' has {len(names)} channels")
        return Identification(self._rig.serial.board, "unknown (protocol 0)", 0,
                              tuple((c.name, c.unit) for c in self._rig.channels))

    def _check_rig(self, info: Identification) -> Rig:
        from softlab.rigs import builtin_rig_names, load_rig

        rig = self._rig
        if rig is None:
            if info.board not in builtin_rig_names():
                raise DeviceError(f"the board at {self.url} is a '{info.board}', which is not a "
                                  "built-in rig: name its rig file with --rig")
            rig = load_rig(info.board)
        if info.board != rig.serial.board:
            raise DeviceError(f"the board at {self.url} identifies as '{info.board}' but rig "
                              f"'{rig.name}' expects board '{rig.serial.board}'")
        for name, unit in info.channels:
            try:
                expected = rig.channel(name).unit
            except Exception:
                raise DeviceError(f"the board reports channel '{name}', which rig '{rig.name}' "
                                  "does not describe") from None
            if expected != unit:
                raise DeviceError(f"channel '{name}': the board says unit '{unit}', rig "
                                  f"'{rig.name}' says '{expected}'")
        return rig

    # --- samples ----------------------------------------------------------------------------
    def start_stream(self, rate_hz: float) -> None:
        self._last_seq = None
        self._last_us = None
        self._us_base = 0
        if self.info.protocol >= 1:
            self.link.request("g", int(round(rate_hz)), timeout=self.reply_timeout)
        else:
            self._poll_hz = float(rate_hz)
            self._poll_next = self.clock.now()

    def stop_stream(self) -> None:
        if self.info.protocol >= 1:
            self.link.request("g", 0, timeout=self.reply_timeout)
        self._poll_hz = 0.0

    def read_batch(self, wait_s: float) -> SampleBatch:
        if self._poll_hz:
            return self._poll_batch(wait_s)
        link = self.link
        deadline = self.clock.now() + wait_s
        try:
            while True:
                link.pump(max(0.0, min(wait_s, deadline - self.clock.now())))
                if self.clock.now() >= deadline:
                    break
        except EndOfReplay:
            self.exhausted = True
        return self.take_pending()

    def take_pending(self) -> SampleBatch:
        """The samples the link has decoded but not yet handed over (also after a stop or an
        error), checked and counted like any batch."""
        decoded = self.link.take_samples()
        self.stats.alerts = self.link.alerts
        return self._accept(decoded.seq, decoded.board_us, decoded.values)

    def _count_corrupt(self, rejected: int = 0) -> None:
        """corrupt = frames the link rejected + samples and readings refused here (duplicates,
        malformed replies), so neither count overwrites the other."""
        self._rejected += rejected
        self.stats.corrupt = self.link.corrupt + self._rejected

    def _accept(self, seq_raw, us_raw, values) -> SampleBatch:
        n = len(seq_raw)
        now = self.clock.now()
        self._count_corrupt()
        if n == 0:
            return SampleBatch.empty(self.link.n_channels)
        seq = _unwrap(seq_raw, self._last_seq, SEQ_WRAP)
        keep = np.ones(n, bool)
        prev = self._last_seq
        # Drop duplicates / reordered samples (never expected; counted as corrupt).
        ordered = np.maximum.accumulate(seq)
        dup = np.r_[False, seq[1:] <= ordered[:-1]]
        if prev is not None:
            dup |= seq <= prev
        if dup.any():
            keep &= ~dup
            self._count_corrupt(int(dup.sum()))
        seq, us_raw, values = seq[keep], us_raw[keep], values[keep]
        if len(seq) == 0:
            return SampleBatch.empty(self.link.n_channels)
        first_expected = int(seq[0]) if prev is None else prev + 1
        self.stats.lost += int(seq[-1]) - first_expected + 1 - len(seq)
        self._last_seq = int(seq[-1])
        us = _unwrap(us_raw.astype(np.int64), self._last_us, US_WRAP)
        self._last_us = int(us[-1])
        self.stats.samples += len(seq)
        return SampleBatch(seq, us * 1e-6, np.full(len(seq), now), values)

    def _poll_batch(self, wait_s: float) -> SampleBatch:
        end = self.clock.now() + wait_s
        rows, times = [], []
        while True:
            now = self.clock.now()
            if self._poll_next >= end - 1e-9:
                self.clock.sleep(max(0.0, end - now))
                break
            self.clock.sleep(max(0.0, self._poll_next - now))
            self._poll_next += 1.0 / self._poll_hz
            values = self._read_values()
            if values is not None:
                rows.append(values)
                times.append(self.clock.now())
        n = len(rows)
        seq = np.arange(self._poll_seq, self._poll_seq + n, dtype=np.int64)
        self._poll_seq += n
        self.stats.samples += n
        t = np.array(times)
        return SampleBatch(seq, t, t.copy(),
                           np.array(rows).reshape(n, self.link.n_channels))

    def _read_values(self) -> np.ndarray | None:
        try:
            reply = self.link.request("r", reply=b"R", timeout=self.reply_timeout)
        except DeviceLost:
            raise
        try:
            values = np.array([float(x) for x in reply[1:].split(b",")])
        except ValueError:
            self._count_corrupt(1)
            return None
        if len(values) != self.link.n_channels:
            self._count_corrupt(1)
            return None
        return values

    def read_now(self) -> dict[str, float]:
        values = self._read_values()
        if values is None:
            raise ProtocolError("malformed reading from the board")
        return dict(zip(self.channel_names, values.tolist(), strict=True))

    # --- actuators --------------------------------------------------------------------------
    def _command(self, letter: str, *args: float) -> None:
        """Send a command and wait for its acknowledgement (protocol 0 boards send none)."""
        if self.info.protocol >= 1:
            self.link.request(letter, *args, timeout=self.reply_timeout)
        else:
            self.link.send(letter, *args)

    def set_speeds(self, speeds) -> None:
        speeds = [float(s) for s in speeds]
        for act, s in zip(self.rig.actuators, speeds, strict=False):
            lo, hi = act.limits.get("speed_fraction", (-1.0, 1.0))
            if not lo <= s <= hi:
                raise LimitError(f"speed {s:g} for '{act.name}' outside its limits "
                                 f"[{lo:g}, {hi:g}]")
        self._moved = True
        self._command("s", *speeds)

    def set_targets(self, counts) -> None:
        counts = [int(round(c)) for c in counts]
        for act, c in zip(self.rig.actuators, counts, strict=False):
            lo, hi = act.limits.get("counter_counts", (-(2**31), 2**31 - 1))
            if not lo <= c <= hi:
                raise LimitError(f"target {c} counts for '{act.name}' outside its limits "
                                 f"[{lo:g}, {hi:g}]")
        self._moved = True
        self._command("t", *counts)

    def set_counters(self, count: int) -> None:
        self._command("a", int(count))

    def calibrate_counters(self, count: int) -> None:
        self._moved = True
        self._command("c", int(count))

    def keepalive(self) -> None:
        if self.info.protocol >= 1:
            self.link.request("k", timeout=self.reply_timeout)

    def stop_all(self) -> None:
        """Send stop-all; best effort, never raises (the link may already be gone)."""
        try:
            if self.info.protocol >= 1:
                self.link.send("x")
                self.link.wait_reply((b"Kx",), self.reply_timeout)
            else:  # the thesis's firmware has no stop-all: zero every speed
                self.link.send("s", *([0.0] * max(1, len(self.rig.actuators))))
        except Exception:  # noqa: BLE001 - a stop must never mask the original error
            pass

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._moved:
            self.stop_all()
        try:
            self.link.close()
        except Exception:  # noqa: BLE001
            pass


def _unwrap(raw: np.ndarray, last: int | None, wrap: int) -> np.ndarray:
    """Unwrap a counter that wraps at ``wrap``, continuing from ``last`` (unwrapped)."""
    raw = np.asarray(raw, dtype=np.int64)
    if len(raw) == 0:
        return raw
    base = 0 if last is None else last - (last % wrap)
    start = raw[0] + base
    if last is not None and start < last - wrap // 2:
        start += wrap
    steps = np.diff(raw)
    steps = np.where(steps < -wrap // 2, steps + wrap, steps)
    return start + np.concatenate([[0], np.cumsum(steps)])
