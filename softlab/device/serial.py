"""Serial transport: a real port or any pyserial URL (``loop://``, ``socket://``, ``rfc2217://``).

Serial reality handled here: the port is opened ``exclusive`` so two programs cannot share a rig;
DTR/RTS ioctls that pseudo-terminals reject are tolerated; reads take whatever is waiting
(``read(in_waiting)``) and leave line splitting to the link, because ``readline()`` returns
partial lines on timeout. An Arduino Uno resets when the port opens; the device then waits for
its banner and the link drops the first, stale line.
"""

from __future__ import annotations

import os

import serial

from softlab.device.link import RealClock
from softlab.errors import BadInput, DeviceError, DeviceLost


class SerialTransport:
    def __init__(self, url: str, baudrate: int):
        self.clock = RealClock()
        is_url = "://" in url
        if not is_url and not os.path.exists(url):
            raise BadInput(f"serial port '{url}' does not exist")
        try:
            if is_url:
                self.port = serial.serial_for_url(url, baudrate=baudrate, timeout=0,
                                                  write_timeout=1.0)
            else:
                self.port = serial.Serial(None, baudrate=baudrate, timeout=0, write_timeout=1.0,
                                          exclusive=True)
                self.port.port = url
                self._open_tolerant()
        except ValueError as exc:
            raise BadInput(f"bad serial URL or setting '{url}': {exc}") from None
        except serial.SerialException as exc:
            raise DeviceError(f"cannot open '{url}': {exc}") from None

    def _open_tolerant(self) -> None:
        """Open; pseudo-terminals reject the DTR/RTS ioctls, which are not needed there."""
        try:
            self.port.open()
        except serial.SerialException as exc:
            if "Inappropriate ioctl" in str(exc) or "Invalid argument" in str(exc):
                self.port.dsrdtr = False
                self.port.open()
            else:
                raise

    def write(self, data: bytes) -> None:
        try:
            self.port.write(data)
            self.port.flush()
        except serial.SerialTimeoutException:
            raise DeviceLost("writing to the board timed out") from None
        except serial.SerialException as exc:
            raise DeviceLost(str(exc)) from None

    def read(self, timeout: float) -> bytes:
        port = self.port
        try:
            waiting = port.in_waiting
            if not waiting:
                port.timeout = max(timeout, 0.0)
                first = port.read(1)
                if not first:
                    return b""
                waiting = port.in_waiting
                return first + (port.read(waiting) if waiting else b"")
            return port.read(waiting)
        except (serial.SerialException, OSError) as exc:
            raise DeviceLost(str(exc)) from None

    def discard_input(self) -> None:
        try:
            self.port.reset_input_buffer()
        except (serial.SerialException, OSError):
            pass

    def close(self) -> None:
        try:
            self.port.close()
        except (serial.SerialException, OSError):
            pass
