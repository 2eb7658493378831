"""``ndi://PORT?baud=9600&rate=40&tip=01``: an NDI Aurora / Polaris over its serial API.

Written here with pyserial from NDI's documented combined API (the host sends ``CMD args`` and
a carriage return; every reply ends with its CRC-16 in four hex digits and a carriage return):
a serial break (the tracker answers ``RESET``), ``INIT``, ``PHSR 02`` (the port handles to
initialize), ``PINIT``/``PENA hhD`` for each, ``TSTART``, then ``TX 0001`` polled as fast as it
answers: per handle a quaternion (q0 qx qy qz, 4 decimals), a position in mm (2 decimals), the
rms error, the port status and the frame number, or ``MISSING``; or, with ``reply=bx``, the
binary ``BX 0001`` (:func:`bx_reply`, :func:`parse_bx`: the same values as little-endian floats,
position in mm, with a header and a body CRC). Each frame's own time is its
frame number over the tracker's rate (``rate``, 40 Hz on an Aurora); its host time when the
reply arrived. The rig's tracker bodies map onto port handles by name in the URL
(``tip=0A``) or, by default, in the order the tracker reports them. ``scikit-surgerynditracker``
(over the compiled ``ndicapi``) was not used: this needs only pyserial, already a dependency.

:class:`AuroraEmulator` answers the same commands on a pseudo-terminal for the tests.
"""

from __future__ import annotations

import math
import os
import struct
import threading
import time

import numpy as np

from softlab.errors import BadInput, DeviceError
from softlab.params import Param
from softlab.rigs import Rig
from softlab.trackers.base import FrameBatch, Tracker, pick_columns, yaw_of

NDI_OPTIONS = {
    "baud": Param(int, 9600, unit="baud", doc="the serial rate (the tracker starts at 9600)",
                  min=1200, max=1_228_739),
    "rate": Param(float, 40.0, unit="Hz", doc="the tracker's frame rate (Aurora: 40 Hz)",
                  min=1, max=1000),
    "timeout": Param(float, 2.0, unit="s", doc="how long to wait for a reply", min=0,
                     min_open=True, max=60),
    "reply": Param(("tx", "bx"), "tx", doc="the tracking reply polled: tx (ASCII) or bx "
                   "(binary, smaller and full float precision)"),
}
#: A BX reply starts with these two bytes (0xA5C4, little-endian); NDI's API guide.
BX_START = b"\xc4\xa5"
BX_VALID, BX_MISSING, BX_DISABLED = 0x01, 0x02, 0x04


def crc16(data: bytes) -> int:
    """NDI's CRC-16 (polynomial 0x8005 reflected, 0xA001; initial value 0)."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def reply(body: str) -> bytes:
    data = body.encode()
    return data + f"{crc16(data):04X}\r".encode()


def parse_tx(text: str) -> tuple[dict[str, tuple], int | None]:
    """A ``TX 0001`` reply (without its CRC): {handle: (x, y, z m, qx, qy, qz, qw) or NaNs},
    and the frame number of the first tracked handle."""
    n = int(text[:2], 16)
    rest = text[2:]
    out: dict[str, tuple] = {}
    frame = None
    for _ in range(n):
        handle, rest = rest[:2], rest[2:]
        if rest.startswith("MISSING"):
            rest = rest[7 + 8:]
            frame_txt, rest = rest[:8], rest[8:]
            out[handle] = (math.nan,) * 7
        elif rest.startswith("DISABLED"):
            rest = rest[8:]
            out[handle] = (math.nan,) * 7
            frame_txt = None
        else:
            q = [int(rest[i:i + 6]) / 1e4 for i in range(0, 24, 6)]
            t = [int(rest[24 + i:24 + i + 7]) / 1e2 / 1e3 for i in range(0, 21, 7)]
            rest = rest[24 + 21 + 6 + 8:]
            frame_txt, rest = rest[:8], rest[8:]
            out[handle] = (*t, q[1], q[2], q[3], q[0])
        if frame_txt and frame is None:
            frame = int(frame_txt, 16)
        rest = rest.lstrip("\n")
    return out, frame


def bx_reply(handles: list[tuple], system_status: int = 0) -> bytes:
    """A ``BX 0001`` reply (reply option 0001, transformation data), as NDI's API guide lays
    it out, all little-endian: the start sequence ``A5C4``, the body's length (2 bytes), the
    CRC-16 of those four bytes, then the body: the number of handles (1 byte) and for each its
    handle (1 byte) and status (1 byte: 01 valid, 02 missing, 04 disabled); a valid one then has
    Q0, Qx, Qy, Qz, Tx, Ty, Tz (mm) and the rms error as 4-byte floats, a valid or missing one
    its port status and frame number (4 bytes each); then the system status (2 bytes) and the
    body's CRC-16 (2 bytes).

    ``handles``: (handle, status, quaternion q0 qx qy qz, position mm, error mm, port status,
    frame) per handle (quaternion and position ignored unless valid).
    """
    body = [struct.pack("<B", len(handles))]
    for handle, status, quat, pos, error, port_status, frame in handles:
        body.append(struct.pack("<BB", handle, status))
        if status == BX_VALID:
            body.append(struct.pack("<8f", *quat, *pos, error))
        if status in (BX_VALID, BX_MISSING):
            body.append(struct.pack("<II", port_status, frame))
    body.append(struct.pack("<H", system_status))
    data = b"".join(body)
    head = BX_START + struct.pack("<H", len(data))
    return (head + struct.pack("<H", crc16(head)) + data
            + struct.pack("<H", crc16(data)))


def parse_bx(data: bytes) -> tuple[dict[str, tuple], int | None]:
    """A whole ``BX 0001`` reply (header, body, CRCs; :func:`bx_reply`), checked: {handle
    ("0A"): (x, y, z m, qx, qy, qz, qw) or NaNs}, and the frame number of the first handle
    that has one. A bad start, length or CRC is a DeviceError."""
    if len(data) < 8 or data[:2] != BX_START:
        raise DeviceError(f"not a BX reply: {data[:8]!r}")
    (length,) = struct.unpack_from("<H", data, 2)
    if struct.unpack_from("<H", data, 4)[0] != crc16(data[:4]):
        raise DeviceError("a BX reply with a bad header CRC")
    body = data[6:6 + length]
    if len(body) != length or len(data) != 8 + length:
        raise DeviceError(f"a BX reply of {len(data)} bytes for a body of {length}")
    if struct.unpack_from("<H", data, 6 + length)[0] != crc16(body):
        raise DeviceError("a BX reply with a bad body CRC")
    try:
        out: dict[str, tuple] = {}
        frame = None
        at = 1
        for _ in range(body[0]):
            handle, status = struct.unpack_from("<BB", body, at)
            at += 2
            pose = (math.nan,) * 7
            if status & BX_VALID:
                q0, qx, qy, qz, x, y, z, _ = struct.unpack_from("<8f", body, at)
                at += 32
                pose = (x / 1e3, y / 1e3, z / 1e3, qx, qy, qz, q0)
            if status & (BX_VALID | BX_MISSING):
                _, number = struct.unpack_from("<II", body, at)
                at += 8
                frame = number if frame is None else frame
            out[f"{handle:02X}"] = pose
        struct.unpack_from("<H", body, at)  # the system status
        if at + 2 != length:
            raise struct.error("trailing bytes")
    except (struct.error, IndexError):
        raise DeviceError(f"a BX reply whose body does not parse ({length} bytes)") from None
    return out, frame


class NdiTracker(Tracker):
    """Frames from an NDI Aurora / Polaris on a serial port (see the module docstring)."""

    kind = "ndi"

    def __init__(self, url: str, rig: Rig, port: str, baud: int = 9600, rate_hz: float = 40.0,
                 timeout_s: float = 2.0, handles: dict[str, str] | None = None, clock=None,
                 binary: bool = False):
        super().__init__(url, rig)
        self.binary = binary
        if clock is not None and getattr(clock, "virtual", False):
            raise BadInput(f"tracker '{url}' runs in real time: the board's clock is virtual")
        self.port_name, self.baud, self.rate_hz = port, baud, float(rate_hz)
        self.timeout_s, self.wanted = float(timeout_s), dict(handles or {})
        self.clock = clock
        self._t0 = time.monotonic()
        self._frames: list[tuple[int, float, dict]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._keeping = False
        self.serial = None
        self.handle_of: dict[str, str] = {}

    def _now(self) -> float:
        return self.clock.now() if self.clock is not None else time.monotonic() - self._t0

    # --- the serial API ---------------------------------------------------------------------
    def _read_reply(self) -> str:
        deadline = time.monotonic() + self.timeout_s
        buf = b""
        while not buf.endswith(b"\r"):
            if time.monotonic() > deadline:
                raise DeviceError(f"the NDI tracker at {self.port_name} did not answer within "
                                  f"{self.timeout_s:g} s")
            buf += self.serial.read(self.serial.in_waiting or 1)
        text = buf[:-1].decode("ascii", "replace")
        body, crc = text[:-4], text[-4:]
        try:
            ok = int(crc, 16) == crc16(body.encode())
        except ValueError:
            ok = False
        if not ok:
            raise DeviceError(f"the NDI tracker at {self.port_name} sent a reply with a bad "
                              f"CRC: {text[:40]!r}")
        if body.startswith("ERROR"):
            raise DeviceError(f"the NDI tracker at {self.port_name} answered {body}")
        return body

    def command(self, text: str) -> str:
        self.serial.write(text.encode() + b"\r")
        return self._read_reply()

    def _read_exactly(self, n: int, deadline: float) -> bytes:
        buf = b""
        while len(buf) < n:
            if time.monotonic() > deadline:
                raise DeviceError(f"the NDI tracker at {self.port_name} did not answer within "
                                  f"{self.timeout_s:g} s")
            buf += self.serial.read(n - len(buf))
        return buf

    def binary_command(self, text: str) -> bytes:
        """Send ``BX ...``; the whole binary reply (an ASCII ERROR reply is a DeviceError)."""
        self.serial.write(text.encode() + b"\r")
        deadline = time.monotonic() + self.timeout_s
        head = self._read_exactly(2, deadline)
        if head != BX_START:  # an ASCII reply (ERRORxx): the rest of its line
            rest = head
            while not rest.endswith(b"\r") and time.monotonic() < deadline:
                rest += self.serial.read(self.serial.in_waiting or 1)
            raise DeviceError(f"the NDI tracker at {self.port_name} answered "
                              f"{rest[:-5].decode('ascii', 'replace')!r} to {text}")
        head += self._read_exactly(4, deadline)
        (length,) = struct.unpack_from("<H", head, 2)
        return head + self._read_exactly(length + 2, deadline)

    def open(self) -> NdiTracker:
        import serial

        try:
            self.serial = serial.Serial(self.port_name, self.baud, timeout=0.05)
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(f"cannot open the NDI tracker's port '{self.port_name}': "
                              f"{exc}") from None
        try:
            self._start_up()
        except BaseException:
            self.close()
            raise
        return self

    def _start_up(self) -> None:
        import serial

        try:
            self.serial.send_break(0.25)  # the tracker resets and answers RESET
        except (serial.SerialException, OSError):
            pass  # a pseudo-terminal has no break: the emulator is already reset
        self.serial.reset_input_buffer()
        self.command("INIT ")
        listed = self.command("PHSR 02")
        handles = [listed[2 + 5 * i: 4 + 5 * i] for i in range(int(listed[:2], 16))]
        for h in handles:
            self.command(f"PINIT {h}")
            self.command(f"PENA {h}D")
        enabled = self.command("PHSR 04")
        handles = [enabled[2 + 5 * i: 4 + 5 * i] for i in range(int(enabled[:2], 16))]
        bodies = list(dict.fromkeys(body for _, body, _ in self.feeds))
        for i, body in enumerate(bodies):
            h = self.wanted.get(body) or (handles[i] if i < len(handles) else None)
            if h is None or h.upper() not in [x.upper() for x in handles]:
                raise BadInput(f"tracker '{self.url}': no port handle for body '{body}' (the "
                               f"tracker has {', '.join(handles) or 'none'}; name one: "
                               f"?{body}=HH)")
            self.handle_of[body] = h.upper()
        self.bodies = list(self.handle_of)
        self.command("TSTART ")

    def start(self) -> None:
        self._keeping = True
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()

    def _poll(self) -> None:
        last = None
        while not self._stop.is_set():
            try:
                if self.binary:
                    data = self.binary_command("BX 0001")
                    host = self._now()
                    poses, frame = parse_bx(data)
                else:
                    text = self.command("TX 0001")
                    host = self._now()
                    poses, frame = parse_tx(text)
            except DeviceError:
                continue
            if frame is None or frame == last:
                time.sleep(0.2 / self.rate_hz)
                continue
            last = frame
            with self._lock:
                self._frames.append((frame, host, poses))

    def read(self) -> FrameBatch:
        with self._lock:
            frames, self._frames = self._frames, []
        if not frames:
            return FrameBatch.empty(len(self.feeds))
        number = np.array([f[0] for f in frames], dtype=np.int64)
        host = np.array([f[1] for f in frames])
        poses = {}
        for body, h in self.handle_of.items():
            rows = np.array([f[2].get(h, (math.nan,) * 7) for f in frames], dtype=float)
            poses[body] = np.column_stack([rows, yaw_of(rows[:, 3:7])])
        batch = FrameBatch(number, number / self.rate_hz, host,
                           pick_columns(self.feeds, poses, self.url))
        self.clock_fit.add(batch)
        return batch

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2)
            self._thread = None
        if self.serial is not None:
            try:
                self.serial.write(b"TSTOP \r")
                self.serial.close()
            except Exception:  # noqa: BLE001 - closing must not mask the original error
                pass
            self.serial = None


def open_ndi(url: str, rig: Rig, query: str, port: str, clock=None) -> NdiTracker:
    from urllib.parse import parse_qs

    from softlab.device import _options

    pairs = {k: v[-1] for k, v in parse_qs(query, keep_blank_values=True).items()}
    handles = {k: v for k, v in pairs.items() if k not in NDI_OPTIONS}
    opts = _options(url, "&".join(f"{k}={v}" for k, v in pairs.items() if k in NDI_OPTIONS),
                    NDI_OPTIONS)
    if not port:
        raise BadInput(f"tracker URL '{url}' names no port (e.g. ndi:///dev/ttyUSB0)")
    if not os.path.exists(port):
        raise BadInput(f"tracker '{url}': the port '{port}' does not exist")
    return NdiTracker(url, rig, port, opts.get("baud", 9600), opts.get("rate", 40.0),
                      opts.get("timeout", 2.0), handles, clock,
                      binary=opts.get("reply", "tx") == "bx").open()


class AuroraEmulator:
    """An Aurora on a pseudo-terminal: the commands above, ``handles`` {handle: pose(t)} with
    pose(t) -> (position (3,) m or None for missing, quaternion q0 qx qy qz); frames at
    ``rate_hz`` from its start."""

    def __init__(self, handles: dict, rate_hz: float = 40.0):
        import tty

        self.master, self._slave = os.openpty()  # the slave stays open: no EIO before a
        tty.setraw(self._slave)                   # client opens it
        self.path = os.ttyname(self._slave)
        self.handles, self.rate_hz = handles, rate_hz
        self.enabled: list[str] = []
        self.tracking = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.t0 = time.monotonic()

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(2)
        os.close(self.master)
        os.close(self._slave)

    def _answer(self, line: str) -> bytes:
        cmd, _, args = line.partition(" ")
        if cmd in ("INIT", "TSTART", "TSTOP", "PINIT", "COMM"):
            self.tracking = cmd == "TSTART" or (self.tracking and cmd != "TSTOP")
            return reply("OKAY")
        if cmd == "PENA":
            self.enabled.append(args[:2])
            return reply("OKAY")
        if cmd == "PHSR":
            hs = list(self.handles) if args.strip() != "04" else self.enabled
            return reply(f"{len(hs):02X}" + "".join(f"{h}001" for h in hs))
        if cmd == "BX" and self.tracking:
            t = time.monotonic() - self.t0
            frame = int(t * self.rate_hz)
            rows = []
            for h in self.enabled:
                pos, quat = self.handles[h](frame / self.rate_hz)
                if pos is None:
                    rows.append((int(h, 16), BX_MISSING, None, None, 0.0, 0, frame))
                else:
                    rows.append((int(h, 16), BX_VALID, tuple(quat),
                                 tuple(v * 1e3 for v in pos), 0.3, 0, frame))
            return bx_reply(rows)
        if cmd == "TX" and self.tracking:
            t = time.monotonic() - self.t0
            frame = int(t * self.rate_hz)
            parts = [f"{len(self.enabled):02X}"]
            for h in self.enabled:
                pos, quat = self.handles[h](frame / self.rate_hz)
                if pos is None:
                    parts.append(f"{h}MISSING{0:08X}{frame:08X}\n")
                    continue
                q = "".join(f"{int(round(v * 1e4)):+06d}" for v in quat)
                p = "".join(f"{int(round(v * 1e5)):+07d}" for v in pos)  # m -> 0.01 mm
                parts.append(f"{h}{q}{p}{int(3e2):+06d}{0:08X}{frame:08X}\n")
            parts.append("0000")
            return reply("".join(parts))
        return reply("ERROR01")

    def _run(self):
        buf = b""
        while not self._stop.is_set():
            try:
                import select

                ready, _, _ = select.select([self.master], [], [], 0.05)
                if not ready:
                    continue
                buf += os.read(self.master, 1024)
            except OSError:
                return
            while b"\r" in buf:
                line, buf = buf.split(b"\r", 1)
                try:
                    os.write(self.master, self._answer(line.decode().strip()))
                except OSError:
                    return
