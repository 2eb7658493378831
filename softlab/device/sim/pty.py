"""``softlab sim serve RIG``: a simulated board on a pseudo-terminal, in real time.

Any serial client (softlab itself, a terminal program, a MATLAB script) opens the printed
``/dev/pts/N`` as if it were an Arduino. Like an Uno, the board resets whenever a client opens
the port: it boots, prints its banner, and forgets streaming and motor commands.
"""

from __future__ import annotations

import contextlib
import os
import select
import time
import tty
from collections.abc import Callable
from pathlib import Path

from softlab.device.sim import make_board
from softlab.errors import BadInput
from softlab.rigs import load_rig


def open_pty() -> tuple[int, str]:
    """A raw pseudo-terminal: the master fd and the slave's path (the slave is closed)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)
    os.set_blocking(master, False)
    return master, path


def serve(rig_name: str, seed: int = 0, link: Path | None = None,
          duration_s: float | None = None,
          announce: Callable[[str], None] = print) -> None:
    from softlab.device import SIM_OPTIONS
    from softlab.params import Param, check

    check(seed, SIM_OPTIONS["seed"], "--seed")  # judged before the port opens
    if duration_s is not None:
        check(duration_s, Param(float, None, unit="s", min=0, min_open=True, max=1e7),
              "--duration")
    rig = load_rig(rig_name)
    if link is not None and (link.exists() or link.is_symlink()):
        raise BadInput(f"'{link}' already exists: choose another --link path")
    master, path = open_pty()
    if link is not None:
        link.symlink_to(path)
    announce(path)
    t_start = time.monotonic()
    board = None
    board_t0 = 0.0
    poller = select.poll()
    poller.register(master, select.POLLIN)
    try:
        while duration_s is None or time.monotonic() - t_start < duration_s:
            now = time.monotonic()
            events = poller.poll(2)
            hup = any(ev & select.POLLHUP for _, ev in events)
            if hup:  # no client has the port open
                board = None
                time.sleep(0.02)
                continue
            if board is None:  # a client opened the port: the board resets
                board = make_board(rig, seed=seed)
                board.reset()
                board_t0 = now
            board.advance_to(now - board_t0)
            if any(ev & select.POLLIN for _, ev in events):
                with contextlib.suppress(BlockingIOError, OSError):
                    board.receive(os.read(master, 4096))
            if board.outbox:
                try:
                    n = os.write(master, bytes(board.outbox))
                    del board.outbox[:n]
                except (BlockingIOError, OSError):
                    pass  # the client is not reading: its buffer is full
    except KeyboardInterrupt:
        pass
    finally:
        os.close(master)
        if link is not None:
            with contextlib.suppress(OSError):
                link.unlink()
