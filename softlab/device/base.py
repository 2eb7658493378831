"""The one Device interface every backend presents to the protocols.

A protocol sees a :class:`Device`: identify, stream or poll samples in batches, command the
actuators, stop. :class:`WireDevice` implements it over a :class:`~softlab.device.link.Link`
(serial ports, simulated boards, recorded byte streams);
:class:`~softlab.device.replay.ReplayDevice` implements it over the decoded samples of a
session file.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from softlab.device.codec import Identification, plausible_values
from softlab.device.link import Clock, Link, WireLog
from softlab.errors import (
    BadInput,
    DeviceError,
    DeviceLost,
    EndOfReplay,
    LimitError,
    ProtocolError,
)
from softlab.rigs import Rig

#: The slowest stream a protocol-1 board runs: ``g<hz>`` takes whole Hz, and g0 means stop.
MIN_STREAM_HZ = 1
MAX_STREAM_HZ = 2000

#: The actuators of a simulated pusher (data/rigs/squishy.toml): a simulated board whose rig has
#: them can push (:attr:`Device.can_push`).
PUSHER_ACTUATORS = frozenset({"pusher_disc", "pusher_angle", "pusher_depth"})

SEQ_WRAP = 2**32
US_WRAP = 2**32
#: A sequence number this far behind the newest one is not a duplicate: the board restarted.
SEQ_REORDER = 16


def rig_has_pusher(rig: Rig) -> bool:
    """Whether ``rig`` declares the pusher's actuators (a simulator of it can push)."""
    return PUSHER_ACTUATORS <= {a.name for a in rig.actuators}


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

    kind = "device"  # recorded in the session's device info; protocols ask capabilities
    url: str
    rig: Rig
    info: Identification
    clock: Clock
    stats: LinkStats
    wire: WireLog
    #: The tracker opened beside the board (``--tracker``; softlab.trackers), closed with it.
    tracker = None
    #: Whether the board takes actuator commands (a csv:// board only prints readings).
    can_actuate = True

    # --- capabilities: what a protocol asks of a device instead of its kind -----------------
    #: The device moves the plant where a person would otherwise (the simulated contact
    #: pusher): a plan may command the push; on a device that cannot, the operator is prompted.
    can_push = False
    #: The session file the device plays back (a replay), else None: a protocol that must not
    #: overwrite it, or that reads its labels, asks this.
    source_file: str | None = None
    #: The device's source has run out (a replay with no more samples); a live one never does.
    exhausted = False

    @property
    def realtime(self) -> bool:
        """True when the device's clock is the wall clock (a board, a simulator or a replay at
        its own pace); False in virtual time, where nothing waits and runs are repeatable. A
        replay's clock is file time either way, paced by the wall clock unless virtual."""
        return not self.clock.virtual or bool(getattr(self.clock, "paced", False))

    @property
    def channels(self) -> list[tuple[str, str]]:
        return list(self.info.channels)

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
        """Close the board, then the tracker opened beside it (``--tracker``), each once."""
        try:
            self._close_board()
        finally:
            tracker, self.tracker = self.tracker, None
            if tracker is not None:
                tracker.close()

    def _close_board(self) -> None:
        raise NotImplementedError


class WireDevice(Device):
    """A board speaking the wire protocol over a transport (serial, simulated, recorded)."""

    kind = "wire"

    def __init__(self, url: str, transport, rig: Rig | None, wire_log: bool = True,
                 kind: str = "serial", *, can_push: bool = False,
                 source_file: str | None = None):
        self.url = url
        self.kind = kind
        self.can_push = can_push
        self.source_file = source_file
        self.wire = WireLog(enabled=wire_log)
        self.link = Link(transport, self.wire)
        self.clock = transport.clock
        self._stats = LinkStats()
        self._own_corrupt = 0  # rejected here (duplicates, implausible polled values)
        self._tail_bad = 0     # rejected sample lines after the last good sample
        self._limits: tuple | None = None
        self._rig = rig
        self._last_seq: int | None = None
        self._last_us: int | None = None
        self._us_base = 0
        self._poll_hz = 0.0
        self._poll_next = 0.0
        self._poll_seq = 0
        self._moved = False
        self._closed = False
        self._stream_hz = 0.0
        self._stream_t = 0.0
        self._last_accept_t: float | None = None  # host time of the last accepted sample
        self._reset: str | None = None            # why the board is taken to have reset
        self._held: SampleBatch | None = None     # samples before a reset, not yet handed over

    # --- opening ----------------------------------------------------------------------------
    def open(self, while_booting: Callable[[], object] | None = None) -> WireDevice:
        """Identify the board and set it up; on any failure the port is closed again.

        ``while_booting``: called once before the board's banner is awaited (a board that
        resets on opening boots meanwhile), else before it is asked who it is."""
        try:
            return self._open(while_booting)
        except BaseException:
            self._closed = True
            try:
                self.link.close()
            except Exception:  # noqa: BLE001 - the original error matters
                pass
            raise

    def _open(self, while_booting: Callable[[], object] | None = None) -> WireDevice:
        serial = self._rig.serial if self._rig is not None else None
        banner_timeout = serial.banner_timeout_s if serial else 3.0
        reply_timeout = serial.reply_timeout_s if serial else 0.5
        self.reply_timeout = reply_timeout
        info = None
        if while_booting is not None:
            while_booting()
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
        self.link.identified = True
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

    @property
    def stats(self) -> LinkStats:  # type: ignore[override]
        """The counters, current: corrupt = every line the link rejected + duplicates +
        implausible values; lost = sequence gaps + rejected sample lines that no gap shows
        (before the first good sample, after the last)."""
        s = self._stats
        return LinkStats(s.samples, s.lost + self._tail_bad,
                         self.link.corrupt + self._own_corrupt, list(self.link.alerts))

    # --- samples ----------------------------------------------------------------------------
    def start_stream(self, rate_hz: float) -> None:
        rate_hz = float(rate_hz)
        if self.info.protocol >= 1 and not (
                np.isfinite(rate_hz) and MIN_STREAM_HZ <= rate_hz <= MAX_STREAM_HZ
                and rate_hz == round(rate_hz)):
            raise BadInput(f"stream rate {rate_hz:g} Hz: the board streams at a whole number "
                           f"of Hz from {MIN_STREAM_HZ} to {MAX_STREAM_HZ}")
        if self.info.protocol < 1 and not (np.isfinite(rate_hz) and 0 < rate_hz <= 1000):
            raise BadInput(f"poll rate {rate_hz:g} Hz: must be more than 0 and at most 1000 Hz")
        self._stats.lost += self._tail_bad  # a new stream: lines lost at the end of the last
        self._tail_bad = 0
        self._last_seq = None
        self._last_us = None
        self._us_base = 0
        self._stream_hz = rate_hz
        self._stream_t = self.clock.now()
        self._last_accept_t = None
        self.link.watch_gaps(not self.clock.virtual)  # a stream runs: a silent host loses it
        if self.info.protocol >= 1:
            self.link.request("g", int(round(rate_hz)), timeout=self.reply_timeout)
        else:
            self._poll_hz = float(rate_hz)
            self._poll_next = self.clock.now()

    def stop_stream(self) -> None:
        if self.info.protocol >= 1:
            self.link.request("g", 0, timeout=self.reply_timeout)
        self._poll_hz = 0.0
        self.link.watch_gaps(False)

    def read_batch(self, wait_s: float) -> SampleBatch:
        if self._poll_hz:
            return self._poll_batch(wait_s)
        link = self.link
        self._check_reset()
        deadline = self.clock.now() + wait_s
        try:
            while True:
                link.pump(max(0.0, min(wait_s, deadline - self.clock.now())))
                if self.clock.now() >= deadline:
                    break
        except EndOfReplay:
            self.exhausted = True
        batch = self.take_pending()
        if self._reset is None and self.link.resets:
            self._reset = self.link.resets[0][1]
        if self._reset is not None:
            self._held = batch  # handed over by take_pending after the failure
            self._check_reset()
        return batch

    def _check_reset(self) -> None:
        """A reset board (banner again, sequence or clock back, an impossible jump) ends the
        run: what came before it is kept, nothing after it."""
        if self._reset is None and self.link.resets:
            self._reset = self.link.resets[0][1]
        if self._reset is None:
            return
        if not any(text.startswith("reset:") for _, text in self.link.alerts):
            self.link.alerts.append((self.clock.now(), f"reset: {self._reset}"))
        raise DeviceError(f"the board at {self.url} reset mid-run ({self._reset}); the "
                          "samples before it are kept")

    def take_pending(self) -> SampleBatch:
        """The samples the link has decoded but not yet handed over (also after a stop or an
        error), checked and counted like any batch."""
        if self._held is not None:
            batch, self._held = self._held, None
            return batch
        decoded = self.link.take_samples()  # after a banner the link keeps no more lines
        if self._reset is not None:
            return SampleBatch.empty(self.link.n_channels)  # after a reset: nothing
        return self._accept(decoded.seq, decoded.board_us, decoded.values)

    def _reset_at(self, seq: np.ndarray, us: np.ndarray) -> int | None:
        """The first sample (index) that shows the board restarted, or None: its sequence far
        behind the newest one, its clock going back, or a sequence jump larger than the stream
        could have sent since the last accepted sample."""
        prev = self._last_seq if self._last_seq is not None else int(seq[0]) - 1
        newest = np.maximum.accumulate(np.r_[prev, seq])[:-1]
        hz = self._stream_hz or 0.0
        since = self._last_accept_t if self._last_accept_t is not None else self._stream_t
        elapsed = self.clock.now() - since
        most = hz * (elapsed + 1.0) + SEQ_REORDER
        bad = (newest - seq > SEQ_REORDER) | (seq - newest - 1 > most)
        last_us = np.maximum.accumulate(np.r_[self._last_us if self._last_us is not None
                                              else us[0], us])[:-1]
        bad |= (us < last_us - 1000) & (seq > newest)  # clock back, not a duplicate
        at = np.flatnonzero(bad)
        if not len(at):
            return None
        i = int(at[0])
        if newest[i] - seq[i] > SEQ_REORDER:
            self._reset = f"sequence number {int(seq[i])} after {int(newest[i])}"
        elif seq[i] > newest[i] + 1 + most:
            self._reset = (f"sequence number jumped from {int(newest[i])} to {int(seq[i])}, "
                           f"more than the link can lose in {elapsed + 1.0:.1f} s")
        else:
            self._reset = "the board's clock went back"
        return i

    def _accept(self, seq_raw, us_raw, values) -> SampleBatch:
        """Count and keep the samples of the link's latest decode (``Link.take_samples``)."""
        lead_bad, tail_bad = self.link.last_edges
        self.link.last_edges = (0, 0)
        n = len(seq_raw)
        now = self.clock.now()
        if n == 0:
            self._tail_bad += tail_bad  # every rejected line of this batch
            return SampleBatch.empty(self.link.n_channels)
        seq = _unwrap(seq_raw, self._last_seq, SEQ_WRAP)
        cut = self._reset_at(seq, _unwrap(us_raw.astype(np.int64), self._last_us, US_WRAP))
        if cut is not None:  # keep what came before the reset; tail_bad is moot after it
            seq, us_raw, values, n, tail_bad = seq[:cut], us_raw[:cut], values[:cut], cut, 0
            if n == 0:
                return SampleBatch.empty(self.link.n_channels)
        keep = np.ones(n, bool)
        prev = self._last_seq
        # Drop duplicates / reordered samples (never expected; counted as corrupt).
        ordered = np.maximum.accumulate(seq)
        dup = np.r_[False, seq[1:] <= ordered[:-1]]
        if prev is not None:
            dup |= seq <= prev
        if dup.any():
            keep &= ~dup
            self._own_corrupt += int(dup.sum())
        seq, us_raw, values = seq[keep], us_raw[keep], values[keep]
        if len(seq) == 0:
            self._tail_bad += lead_bad + tail_bad
            return SampleBatch.empty(self.link.n_channels)
        if prev is None:
            # Rejected lines before the stream's first good sample: no gap can show them.
            first_expected = int(seq[0])
            lost_before = self._tail_bad + lead_bad
        else:
            first_expected = prev + 1  # rejected lines since the last sample lie in the gap
            lost_before = 0
        gaps = int(seq[-1]) - first_expected + 1 - len(seq)
        self._stats.lost += gaps + lost_before
        self.link.gap_lost += gaps
        self._tail_bad = tail_bad
        self._last_seq = int(seq[-1])
        us = _unwrap(us_raw.astype(np.int64), self._last_us, US_WRAP)
        self._last_us = int(us[-1])
        self._last_accept_t = now
        self._stats.samples += len(seq)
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
            else:
                self._stats.lost += 1  # a poll whose reading was rejected
        n = len(rows)
        seq = np.arange(self._poll_seq, self._poll_seq + n, dtype=np.int64)
        self._poll_seq += n
        self._stats.samples += n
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
            self._own_corrupt += 1
            return None
        if len(values) != self.link.n_channels or not self._plausible(values):
            self._own_corrupt += 1
            return None
        return values

    def _plausible(self, values: np.ndarray) -> bool:
        """Without line checks (protocol 0) a garbled reply can still parse: judge every value
        by what the rig says it can be (the ADC's range through its conversion, whole
        counts within the counters' range). Protocol-1 lines are judged by their checks."""
        if not np.all(plausible_values(values)):  # inf, 1e300: whatever the line's check
            return False
        if self.info.protocol >= 1:
            return True
        if self._limits is None:
            self._limits = _plausibility_limits(self.rig, self.channel_names)
        lo, hi, integral, nan_ok = self._limits
        finite = np.isfinite(values)
        if np.any(~finite & ~(nan_ok & np.isnan(values))):
            return False
        v = np.where(finite, values, 0.0)
        if np.any(finite & ((v < lo) | (v > hi))):
            return False
        return not np.any(finite & integral & (v != np.round(v)))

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

    def _close_board(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._moved:
            self.stop_all()
        try:
            self.link.close()
        except Exception:  # noqa: BLE001
            pass


def _plausibility_limits(rig: Rig, names: list[str]):
    """Per channel: (low, high, whole numbers only, NaN allowed) from the rig description."""
    n = len(names)
    lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
    integral, nan_ok = np.zeros(n, bool), np.zeros(n, bool)
    for i, name in enumerate(names):
        try:
            ch = rig.channel(name)
        except Exception:  # noqa: BLE001 - a channel the rig does not describe: no limits
            continue
        conv = ch.conversion or {}
        bits = conv.get("adc_bits")
        bits = min(int(bits), 32) if isinstance(bits, int | float) and bits > 0 else None
        r = conv.get("r_fixed_ohm")
        if conv.get("type") in ("divider", "photocell") and bits and bits >= 2 and \
                isinstance(r, int | float) and r > 0:
            full = 2.0 ** bits - 1   # ADC readings 1 .. full-1 convert; 0 is sent as nan
            r = float(r)
            lo[i], hi[i] = r / (full - 1) * (1 - 1e-6), r * (full - 1) * (1 + 1e-6)
            nan_ok[i] = True
        elif ch.kind == "adc" and bits:
            lo[i], hi[i], integral[i] = 0, 2.0 ** bits - 1, True
        elif ch.kind == "count":
            lo[i], hi[i], integral[i] = -(2.0 ** 31), 2.0 ** 31 - 1, True
        elif ch.kind == "resistance":
            lo[i] = 0.0
            nan_ok[i] = True
    return lo, hi, integral, nan_ok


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
