"""Devices: one interface, a URL picks the backend.

===================================  ==========================================================
``sim://RIG?seed=N&clock=virtual``   the embedded simulated board of a rig (the default device)
``replay://FILE.h5?clock=virtual``   a recording played back (``level=wire`` replays the bytes)
``/dev/ttyACM0``, ``COM3``           a real serial port
``loop://``, ``socket://h:p``, ...   any pyserial URL
``avr://sperling-arm``               the real firmware on an emulated ATmega328P (simavr)
``csv:///dev/ttyACM0?baud=115200``   a lab's own sketch printing delimited lines (--rig names
                                     its columns: data/rigs/arduino-csv.toml)
===================================  ==========================================================

``sim://`` options: ``seed`` (int), ``clock`` (real|virtual, default real), ``noise`` (scale of
the sensor noise, default 1), ``unit`` (which physical arm: fixes the sensors' constants),
``corrupt`` and ``drop`` (fraction of lines garbled / lost on the wire), ``disconnect_after``
(s), ``protocol`` (0 emulates the thesis's firmware: plain lines, polled with ``r``),
``reset_after`` (s) and ``reset`` (banner|sequence: how the board resets).
``replay://`` options: ``clock`` (real|virtual), ``speed`` (1e-3 to 1e6), ``level``
(samples|wire). Each option's range is declared in :data:`SIM_OPTIONS` / :data:`REPLAY_OPTIONS`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from urllib.parse import parse_qs, unquote, urlsplit

from softlab.device.base import Device, SampleBatch, WireDevice, rig_has_pusher
from softlab.errors import BadInput
from softlab.params import Param, parse_texts
from softlab.rigs import Rig, load_rig

DEFAULT_DEVICE = "sim://sperling-arm"
DEFAULT_BAUDRATE = 500000  # softlab's firmware (firmware/); the rig file's [serial] overrides
_SERIAL_SCHEMES = {"loop", "socket", "rfc2217", "spy", "hwgrep", "alt", "cp2110"}


_SEED = Param(int, 0, doc="noise seed", min=0, max=2**32 - 1)
_CLOCK = Param(("real", "virtual"), "real", doc="real time, or virtual time (as fast as read)")
#: Every query option of a device URL, with its range (softlab.params): NaN, infinities,
#: negatives and zeros are judged before anything is opened or sent.
SIM_OPTIONS = {
    "seed": _SEED,
    "clock": _CLOCK,
    "noise": Param(float, 1.0, doc="scale of the sensor noise", min=0, max=100),
    "unit": Param(int, 0, doc="which physical arm (fixes the sensors' constants)", min=0,
                  max=2**32 - 1),
    "corrupt": Param(float, 0.0, doc="fraction of lines garbled on the wire", min=0, max=1),
    "drop": Param(float, 0.0, doc="fraction of lines lost on the wire", min=0, max=1),
    "disconnect_after": Param(float, None, unit="s", doc="the cable goes after this long",
                              min=0, min_open=True, max=1e7),
    "protocol": Param((0, 1), 1, doc="0 emulates the thesis's firmware (no checks, polled)"),
    "reset_after": Param(float, None, unit="s", doc="the board resets after this long",
                         min=0, min_open=True, max=1e7),
    "reset": Param(("banner", "sequence"), "banner", doc="banner: it reboots (banner, then "
                   "silence); sequence: its sequence and clock restart while it streams"),
}
AVR_OPTIONS = {
    "seed": _SEED,
    "noise": SIM_OPTIONS["noise"],
    "unit": SIM_OPTIONS["unit"],
    "speed": Param(float, 1.0, doc="emulation speed (0: free running)", min=0, max=1e6),
    "clock": Param(("real", "virtual"), "real", doc="real time, or the chip's emulated clock "
                   "(the emulator runs free)"),
    "truth": Param((0, 1), 1, doc="1: add the plant's ground truth; 0: the board's channels only"),
}
REPLAY_OPTIONS = {
    "clock": Param(("real", "virtual"), "real", doc="real (paced by the recorded times) or "
                   "virtual"),
    "speed": Param(float, 1.0, doc="playback speed (real clock)", min=1e-3, max=1e6),
    "level": Param(("samples", "wire"), "samples", doc="replay decoded samples or raw bytes"),
}


def _options(url: str, query: str, schema: dict[str, Param]) -> dict:
    """The query options of a device URL, each judged by its declared range; or BadInput."""
    try:
        pairs = parse_qs(query, keep_blank_values=True, strict_parsing=bool(query),
                         max_num_fields=64)
    except ValueError:
        raise BadInput(f"device URL '{url}': malformed query '{query}' (use key=value&...)") \
            from None
    texts = {key: values[-1] for key, values in pairs.items()}
    opts = parse_texts(texts, schema, f"device URL '{url}'")
    if opts.get("corrupt", 0.0) + opts.get("drop", 0.0) > 1:
        raise BadInput(f"device URL '{url}': corrupt + drop must be at most 1 (fractions of "
                       "the same lines)")
    return opts


def open_device(url: str | None = None, rig: str | Rig | None = None,
                wire_log: bool = True, tracker: str | None = None,
                while_booting: Callable[[], object] | None = None) -> Device:
    """Open the device a URL names, identify it, and check it against ``rig``; with
    ``tracker`` (a tracker URL, :mod:`softlab.trackers`) also open that tracker beside it, for
    the device's rig (``device.tracker``, closed with the device).

    ``while_booting``: the caller's own preparations (importing what the run needs), called
    once while a board that resets on opening boots (after the port opens, before its banner
    is awaited: the wait then hides them), else once the device is open. If it raises, the
    device is closed and the error goes on."""
    device = _open_board(url, rig, wire_log, while_booting)
    if tracker:
        from softlab.trackers import open_tracker

        try:
            device.tracker = open_tracker(tracker, device.rig, device)
        except BaseException:
            device.close()
            raise
    return device


def split_url(url: str, what: str):
    """``urlsplit(url)``; a malformed one (``sim://[``) is one BadInput naming the ``what`` URL."""
    try:
        return urlsplit(url)
    except ValueError as exc:
        raise BadInput(f"{what} URL '{url}' is malformed: {exc}") from None


def _open_board(url: str | None, rig: str | Rig | None, wire_log: bool,
                while_booting: Callable[[], object] | None = None) -> Device:
    """The device of ``url``, opened, ``while_booting`` called once (:func:`open_device`)."""
    called = []

    def hook() -> None:
        called.append(True)
        while_booting()

    device = _open_url(url, rig, wire_log, hook if while_booting is not None else None)
    if while_booting is not None and not called:
        try:
            while_booting()     # a device that did not call it (no board booting): now
        except BaseException:
            device.close()
            raise
    return device


def _open_url(url: str | None, rig: str | Rig | None, wire_log: bool,
              while_booting: Callable[[], object] | None) -> Device:
    url = url or DEFAULT_DEVICE
    rig_obj = load_rig(rig) if isinstance(rig, str | os.PathLike) else rig
    parts = split_url(url, "device")
    scheme = parts.scheme.lower()
    if scheme == "sim":
        from softlab.device.sim import Faults, SimTransport, make_board

        opts = _options(url, parts.query, SIM_OPTIONS)
        name = (parts.netloc + parts.path).strip("/")
        if not name:
            raise BadInput(f"device URL '{url}' names no rig (e.g. sim://sperling-arm)")
        sim_rig = load_rig(name)
        if rig_obj is not None and rig_obj.name != sim_rig.name:
            raise BadInput(f"--rig '{rig_obj.name}' does not match the simulated rig '{name}'")
        board = make_board(rig_obj or sim_rig, seed=opts.get("seed", 0),
                           noise=opts.get("noise", 1.0), unit=opts.get("unit", 0),
                           protocol=opts.get("protocol", 1),
                           faults=Faults(opts.get("corrupt", 0.0), opts.get("drop", 0.0),
                                         opts.get("disconnect_after"), opts.get("reset_after"),
                                         opts.get("reset", "banner")))
        transport = SimTransport(board, clock=opts.get("clock", "real"))
        return WireDevice(url, transport, rig_obj or sim_rig, wire_log, kind="sim",
                          can_push=rig_has_pusher(rig_obj or sim_rig)).open(while_booting)
    if scheme == "csv":
        from softlab.device.csvboard import open_csv

        return open_csv(url, rig_obj, wire_log)
    if scheme == "avr":
        from softlab.device.avr import open_avr

        return open_avr(url, rig_obj, wire_log)
    if scheme == "replay":
        from softlab.device.replay import ReplayDevice, ReplayTransport

        opts = _options(url, parts.query, REPLAY_OPTIONS)
        path = unquote(parts.netloc + parts.path)
        if not path:
            raise BadInput(f"device URL '{url}' names no file (e.g. replay://run1.h5)")
        if opts.get("level", "samples") == "wire":
            transport = ReplayTransport(path, opts.get("clock", "virtual"), opts.get("speed", 1.0))
            from softlab.store import SessionReader

            with SessionReader(path) as reader:
                stored = reader.rig()
            return WireDevice(url, transport, rig_obj or stored, wire_log, kind="replay",
                              source_file=path).open(while_booting)
        device = ReplayDevice(url, path, opts.get("clock", "real"), opts.get("speed", 1.0))
        if rig_obj is not None and rig_obj.name != device.rig.name:
            raise BadInput(f"--rig '{rig_obj.name}' does not match the recording's rig "
                           f"'{device.rig.name}'")
        return device.open()
    if scheme and (scheme in _SERIAL_SCHEMES):
        from softlab.device.serial import SerialTransport

        transport = SerialTransport(url, rig_obj.serial.baudrate if rig_obj else DEFAULT_BAUDRATE)
        return WireDevice(url, transport, rig_obj, wire_log, kind="serial").open(while_booting)
    if scheme and len(scheme) > 1:
        raise BadInput(f"unknown device URL scheme '{scheme}://' in '{url}' (use sim://RIG, "
                       "replay://FILE.h5, avr://RIG, a serial port path or a pyserial URL)")
    from softlab.device.serial import SerialTransport

    transport = SerialTransport(url, rig_obj.serial.baudrate if rig_obj else DEFAULT_BAUDRATE)
    return WireDevice(url, transport, rig_obj, wire_log, kind="serial").open(while_booting)


__all__ = ["Device", "SampleBatch", "WireDevice", "open_device", "DEFAULT_DEVICE"]
