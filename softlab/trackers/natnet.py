"""``natnet://HOST[:PORT]``: OptiTrack Motive's NatNet stream, and a NatNet 3.1 server of a twin.

The client is the ``natnet`` package (PyPI, MIT; Motive's NatNet SDK protocol in pure Python),
in unicast mode: it connects to the command port (1510 by default), asks for the model
definitions (rigid body and marker set names) and receives every frame of data. Each frame
gives a pose per rigid body (position in metres, quaternion x, y, z, w) and the labelled
markers of each marker set; the rig's ``[[truth]]`` tables pick the body or marker and the
coordinate of each truth channel. A frame's own time is its NatNet timestamp (s since Motive
started); its host time is when it arrived. A rigid body Motive marks untracked is NaN.

:class:`NatNetServer` (``softlab sim tracker RIG``) speaks the same wire format, written here
with :mod:`struct` from the NatNet 3.x packet layout (server info, model definitions, frames of
data), on a loopback UDP socket only: the twin's tracked bodies as Motive would send them, so
the ``natnet://`` path is tested against a client no one here wrote. Given a board's ``clock``
it paces and stamps its frames on that clock instead of real time (an emulated chip's, for the
conformance suite: a real-time stream cannot share a virtual clock) and says so in its server
info; the client takes such a stream only with ``natnet://HOST:PORT?clock=board``.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time
from collections.abc import Callable

import numpy as np

from softlab.errors import BadInput, DeviceError, DeviceLost
from softlab.params import Param
from softlab.rigs import Rig
from softlab.trackers.base import FrameBatch, Tracker, pick_columns, yaw_of

NATNET_OPTIONS = {
    "timeout": Param(float, 3.0, unit="s", doc="how long to wait for the server's answer",
                     min=0, min_open=True, max=60),
    "clock_hz": Param(float, None, unit="Hz", doc="ticks per second of the server's hi-res "
                      "stamps (Motive: its PC's performance counter); known for softlab's own "
                      "server; without it the reported latency is unknown", min=1, max=1e12),
    "clock": Param(("real", "board"), "real", doc="real: the server streams in real time "
                   "(Motive); board: its frames are paced and stamped on the board's own clock "
                   "(softlab's server beside an emulated board on a virtual clock)"),
}
#: The application name :class:`NatNetServer` announces (its stamps count CLOCK_HZ ticks).
SERVER_NAME = "softlab sim tracker"
#: ... and the one it announces when its frames are paced and stamped on the clock of the board
#: it serves beside (an emulated chip's, :meth:`NatNetServer.serve` with ``clock``): the one
#: server a board on a virtual clock may take frames from.
BOARD_CLOCK_NAME = "softlab sim tracker on the board's clock"

# message ids of the NatNet protocol
NAT_CONNECT, NAT_SERVERINFO, NAT_REQUEST_MODELDEF, NAT_MODELDEF = 0, 1, 4, 5
NAT_FRAMEOFDATA, NAT_KEEPALIVE, NAT_DISCONNECT = 7, 10, 9
NATNET_VERSION = (3, 1, 0, 0)
#: The server's high-resolution clock: ticks per second of the frames' hi-res stamps.
CLOCK_HZ = 1_000_000


# --- the client ----------------------------------------------------------------------------
class NatNetTracker(Tracker):
    """Frames from a NatNet server (Motive, or ``softlab sim tracker``), in unicast mode."""

    kind = "natnet"

    def __init__(self, url: str, rig: Rig, host: str, port: int, clock=None,
                 timeout_s: float = 3.0, clock_hz: float | None = None,
                 board_clock: bool = False):
        super().__init__(url, rig)
        if clock is not None and getattr(clock, "virtual", False) and not board_clock:
            raise BadInput(f"tracker '{url}' runs in real time: the board's clock is virtual "
                           "(drop clock=virtual from the device URL)")
        self.board_clock = board_clock
        self.host, self.port, self.timeout_s = host, int(port), float(timeout_s)
        self.clock = clock
        self.clock_hz = clock_hz
        self._t0 = time.monotonic()
        self._lock = threading.Lock()
        self._frames: list[tuple[int, float, float, dict[str, tuple]]] = []
        self._names: dict[int, str] = {}
        self._marker_names: dict[str, tuple[str, ...]] = {}
        self._described = threading.Event()
        self._keeping = False
        self._client = None

    def _now(self) -> float:
        return self.clock.now() if self.clock is not None else time.monotonic() - self._t0

    def open(self) -> NatNetTracker:
        try:
            from natnet import NatNetClient
        except ImportError:  # pragma: no cover - a dependency of softlab
            raise DeviceError("the natnet:// tracker needs the 'natnet' package: "
                              "pip install natnet") from None
        try:
            local = socket.gethostbyname(self.host)
        except OSError as exc:
            raise BadInput(f"tracker '{self.url}': unknown host '{self.host}' "
                           f"({exc.strerror})") from None
        local = "127.0.0.1" if local.startswith("127.") else "0.0.0.0"
        client = NatNetClient(server_ip_address=self.host, local_ip_address=local,
                              command_port=self.port, use_multicast=False)
        client.on_data_description_received_event.handlers.append(self._on_descriptions)
        client.on_data_frame_received_event.handlers.append(self._on_frame)
        try:
            client.connect(timeout=self.timeout_s)
        except TimeoutError:
            raise DeviceError(f"no NatNet server answered at {self.host}:{self.port} within "
                              f"{self.timeout_s:g} s (is Motive streaming, in unicast mode, "
                              "on this command port?)") from None
        except OSError as exc:
            raise DeviceError(f"cannot reach the NatNet server at {self.host}:{self.port}: "
                              f"{exc}") from None
        self._client = client
        info = client.server_info
        app = info.application_name if info is not None else None
        if self.board_clock and app != BOARD_CLOCK_NAME:
            self.close()
            raise BadInput(f"tracker '{self.url}': clock=board, but the NatNet server "
                           f"({app or 'unnamed'}) streams on its own clock, not the board's")
        if self.clock_hz is None and app in (SERVER_NAME, BOARD_CLOCK_NAME):
            self.clock_hz = CLOCK_HZ
        client.run_async()
        client.request_modeldef()
        if not self._described.wait(self.timeout_s):
            self.close()
            raise DeviceError(f"the NatNet server at {self.host}:{self.port} sent no model "
                              f"definitions within {self.timeout_s:g} s")
        self._check_bodies()
        return self

    def _check_bodies(self) -> None:
        known = set(self.bodies) | set(self.markers)
        for name, body, _ in self.feeds:
            if body not in known:
                self.close()
                raise BadInput(f"the NatNet server at {self.host}:{self.port} streams no rigid "
                               f"body or marker '{body}' (truth channel '{name}'; it streams: "
                               f"{', '.join(sorted(known)) or 'nothing'})")

    def _on_descriptions(self, desc) -> None:
        self._names = {rb.id_num: rb.name for rb in desc.rigid_bodies}
        self._marker_names = {ms.name: tuple(ms.marker_names) for ms in desc.marker_sets}
        self.bodies = list(self._names.values())
        self.markers = [m for names in self._marker_names.values() for m in names]
        self._described.set()

    def _on_frame(self, frame) -> None:
        host = self._now()
        if not self._keeping:
            return
        poses: dict[str, tuple] = {}
        for rb in frame.rigid_bodies:
            name = self._names.get(rb.id_num)
            if name is None:
                continue
            valid = rb.tracking_valid is not False
            poses[name] = (*rb.pos, *rb.rot) if valid else (math.nan,) * 7
        for ms in frame.marker_sets:
            for marker, pos in zip(self._marker_names.get(ms.model_name, ()),
                                   ms.marker_pos_list, strict=False):
                poses.setdefault(marker, (*pos, math.nan, math.nan, math.nan, math.nan))
        with self._lock:
            self._frames.append((frame.prefix.frame_number, frame.suffix.timestamp, host,
                                 poses))
        stamps = (frame.suffix.stamp_camera_mid_exposure, frame.suffix.stamp_transmit)
        if (self.latency_s is None and self.clock_hz and None not in stamps
                and stamps[1] >= stamps[0]):
            # exposure to transmission, as the server measured it
            self.latency_s = (stamps[1] - stamps[0]) / self.clock_hz

    def start(self) -> None:
        self._keeping = True

    def read(self) -> FrameBatch:
        with self._lock:
            frames, self._frames = self._frames, []
        n = len(frames)
        if n == 0:
            return FrameBatch.empty(len(self.feeds))
        number = np.array([f[0] for f in frames], dtype=np.int64)
        own = np.array([f[1] for f in frames], dtype=float)
        host = np.array([f[2] for f in frames], dtype=float)
        if n > 1:
            self.rate_hz = self._rate(number, own)
        poses = {}
        for body in {b for _, b, _ in self.feeds}:
            rows = np.array([f[3].get(body, (math.nan,) * 7) for f in frames], dtype=float)
            poses[body] = np.column_stack([rows, yaw_of(rows[:, 3:7])])
        batch = FrameBatch(number, own, host, pick_columns(self.feeds, poses, self.url))
        self.clock_fit.add(batch)
        return batch

    def _rate(self, number: np.ndarray, own: np.ndarray) -> float | None:
        span = own[-1] - own[0]
        return float((number[-1] - number[0]) / span) if span > 0 else self.rate_hz

    def close(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            try:
                client.shutdown()
            except Exception:  # noqa: BLE001 - closing must not mask the original error
                pass


# --- the wire format (server side) ---------------------------------------------------------
def _packet(message: int, payload: bytes) -> bytes:
    return struct.pack("<HH", message, len(payload)) + payload


def _cstr(text: str) -> bytes:
    return text.encode() + b"\0"


def server_info_packet(app: str = SERVER_NAME, data_port: int = 0) -> bytes:
    """NAT_SERVERINFO: application name (256 bytes), server and NatNet versions, then (3.0+)
    the hi-res clock frequency, the data port and the multicast settings."""
    name = app.encode()[:255].ljust(256, b"\0")
    body = name + bytes((0, 1, 0, 0)) + bytes(NATNET_VERSION)
    body += struct.pack("<QHB4s", CLOCK_HZ, data_port, 0, bytes(4))
    return _packet(NAT_SERVERINFO, body)


def modeldef_packet(bodies: list[str], marker_sets: dict[str, list[str]]) -> bytes:
    """NAT_MODELDEF: one marker set description per set, one rigid body description (3.x:
    name, id, parent, offset, no markers) per body; ids count from 1 in this order."""
    items = []
    for name, markers in marker_sets.items():
        items.append(struct.pack("<I", 0) + _cstr(name) + struct.pack("<I", len(markers))
                     + b"".join(_cstr(m) for m in markers))
    for i, name in enumerate(bodies, start=1):
        items.append(struct.pack("<I", 1) + _cstr(name)
                     + struct.pack("<iifffI", i, -1, 0.0, 0.0, 0.0, 0))
    return _packet(NAT_MODELDEF, struct.pack("<I", len(items)) + b"".join(items))


def frame_packet(number: int, timestamp: float, poses: list[tuple], marker_sets:
                 dict[str, np.ndarray], stamps: tuple[int, int, int]) -> bytes:
    """NAT_FRAMEOFDATA, NatNet 3.1: frame number, marker sets, no unlabelled markers, rigid
    bodies (id, position m, quaternion x y z w, mean error, tracking-valid flag), no
    skeletons, labelled markers, force plates or devices; then timecode, timestamp (s), the
    three hi-res stamps (exposure, received, transmitted) and the frame flags."""
    parts = [struct.pack("<II", number, len(marker_sets))]
    for name, xyz in marker_sets.items():
        xyz = np.asarray(xyz, "<f4").reshape(-1, 3)
        parts.append(_cstr(name) + struct.pack("<I", len(xyz)) + xyz.tobytes())
    parts.append(struct.pack("<I", 0))  # unlabelled markers
    parts.append(struct.pack("<I", len(poses)))
    for body_id, pos, quat, valid in poses:
        parts.append(struct.pack("<I3f4ffH", body_id, *pos, *quat, 0.0, 1 if valid else 0))
    parts.append(struct.pack("<IIII", 0, 0, 0, 0))  # skeletons, labelled, plates, devices
    parts.append(struct.pack("<IIdQQQH", 0, 0, timestamp, *stamps, 0))
    return _packet(NAT_FRAMEOFDATA, b"".join(parts))


class NatNetServer:
    """A NatNet 3.1 server in unicast mode on a loopback UDP port (``port`` 0: any free one).

    ``source(t)`` gives the frame at time ``t`` (s since the server started):
    ``{body: (position (3,) m, quaternion (4,) x y z w)}`` for each rigid body (NaN position:
    not tracked) and ``{set: positions (k, 3) m}`` for the marker sets. Clients are those that
    sent a connect or keep-alive request; each gets every frame at ``rate_hz``.
    """

    def __init__(self, bodies: list[str], marker_sets: dict[str, list[str]],
                 source: Callable[[float], tuple[dict, dict]], rate_hz: float = 100.0,
                 port: int = 0, latency_s: float = 0.002, clock=None):
        self.bodies, self.marker_sets = list(bodies), dict(marker_sets)
        self.source, self.rate_hz, self.latency_s = source, float(rate_hz), float(latency_s)
        #: None: real time; else the board's clock (``now()``, s) that paces and stamps frames
        self.clock = clock
        self.app = SERVER_NAME if clock is None else BOARD_CLOCK_NAME
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(("127.0.0.1", int(port)))
        except OSError as exc:
            self.sock.close()
            raise DeviceError(f"cannot serve NatNet on 127.0.0.1:{port}: {exc.strerror}") \
                from None
        self.sock.settimeout(0.0)
        self.port = self.sock.getsockname()[1]
        self.clients: set[tuple[str, int]] = set()
        self.frames = 0

    @property
    def url(self) -> str:
        return f"natnet://127.0.0.1:{self.port}"

    def _answer(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if len(data) < 4:
                continue
            message = struct.unpack_from("<H", data)[0]
            if message == NAT_CONNECT:
                self.clients.add(addr)
                self.sock.sendto(server_info_packet(self.app, data_port=self.port), addr)
            elif message == NAT_REQUEST_MODELDEF:
                self.sock.sendto(modeldef_packet(self.bodies, self.marker_sets), addr)
            elif message == NAT_KEEPALIVE:
                self.clients.add(addr)
            elif message == NAT_DISCONNECT:
                self.clients.discard(addr)

    def serve(self, duration_s: float | None = None, stop: Callable[[], bool] | None = None
              ) -> None:
        """Answer requests and send frames until ``duration_s`` or ``stop()``: in real time,
        or, with the server's ``clock``, every frame period of that clock (an emulated chip's
        seconds, however fast the host runs it), stamped on it. Frame ``k`` is taken at
        ``source(t0 + k / rate_hz)`` (``t0``: 0 in real time, else the clock's reading at the
        start) and its own timestamp is ``k / rate_hz``."""
        clock = self.clock
        t0 = time.monotonic() if clock is None else 0.0
        start = 0.0 if clock is None else None
        period = 1.0 / self.rate_hz
        k = 0
        try:
            while True:
                now = time.monotonic() - t0 if clock is None else clock.now()
                if start is None:
                    start = now
                if (duration_s is not None and now - start >= duration_s) or (stop and stop()):
                    return
                self._answer()
                t_frame = k * period
                if now - start >= t_frame:
                    try:
                        self._send(k, t_frame, start + t_frame)
                    except DeviceLost:  # the board whose clock it serves on is gone
                        return
                    k += 1
                    continue
                time.sleep(min(0.002, t_frame - (now - start)) if clock is None else 0.001)
        finally:
            self.sock.close()

    def _send(self, k: int, t: float, at: float | None = None) -> None:
        rigid, markers = self.source(t if at is None else at)
        poses = []
        for i, name in enumerate(self.bodies, start=1):
            pos, quat = rigid.get(name, ((math.nan,) * 3, (0.0, 0.0, 0.0, 1.0)))
            valid = bool(np.all(np.isfinite(pos)))
            poses.append((i, tuple(float(v) for v in pos), tuple(float(v) for v in quat),
                          valid))
        exposure = int(round(t * CLOCK_HZ))
        transmit = exposure + int(round(self.latency_s * CLOCK_HZ))
        packet = frame_packet(k, t, poses, markers, (exposure, transmit, transmit))
        for addr in list(self.clients):
            try:
                self.sock.sendto(packet, addr)
            except OSError:
                self.clients.discard(addr)
        self.frames += 1
