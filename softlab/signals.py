"""Stop signals: SIGINT (Ctrl-C), SIGTERM and SIGHUP all stop a run the same way.

Inside a run (:class:`StopOnSignals`, used by the protocol runner) the first signal asks the run
to stop at the end of its current step: the rig is brought to its safe state (stop-all), the
file is closed as ``interrupted`` and the command exits ``128 + signal`` (130 for SIGINT, 143 for
SIGTERM, 129 for SIGHUP). A second signal aborts at once, and still stops the rig and closes the
file. Outside a run (:func:`installed`, around the whole command) SIGTERM and SIGHUP raise
:class:`Stopped`, a KeyboardInterrupt, so every ``with`` block (devices, files) cleans up as it
does for Ctrl-C.
"""

from __future__ import annotations

import contextlib
import signal
import threading

STOP_SIGNALS = tuple(s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM",
                                                                    "SIGHUP")) if s is not None)
EXIT_INTERRUPTED = 130  # 128 + SIGINT
_last: dict[str, int | None] = {"signum": None}


class Stopped(KeyboardInterrupt):
    """SIGTERM or SIGHUP outside a run: unwinds like Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__(name(signum))
        self.signum = signum


def name(signum: int | None) -> str:
    if signum is None or signum == signal.SIGINT:
        return "Ctrl-C"
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def last_signal() -> int | None:
    """The stop signal this command received last (None: none, or a plain KeyboardInterrupt)."""
    return _last["signum"]


def exit_code(default: int = EXIT_INTERRUPTED) -> int:
    """``128 + signal`` for the last stop signal received; ``default`` (130) without one."""
    signum = _last["signum"]
    return default if signum is None else 128 + int(signum)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def installed():
    """For a whole command: SIGTERM and SIGHUP raise :class:`Stopped` (SIGINT stays Python's
    KeyboardInterrupt); the previous handlers come back at the end."""
    _last["signum"] = None
    old = {}
    if _main_thread():
        for signum in STOP_SIGNALS:
            if signum == signal.SIGINT:
                continue
            with contextlib.suppress(OSError, ValueError):
                old[signum] = signal.signal(signum, _raise_stopped)
    try:
        yield
    finally:
        for signum, handler in old.items():
            with contextlib.suppress(OSError, ValueError, TypeError):
                signal.signal(signum, handler)


def _raise_stopped(signum, frame):
    _last["signum"] = signum
    raise Stopped(signum)


class StopOnSignals:
    """Within a run: a stop signal once requests a stop; twice raises KeyboardInterrupt now.

    ``state`` is anything with a ``stop_requested`` attribute (the runner's RunState).
    """

    def __init__(self, state):
        self.state = state
        self.count = 0
        self.signum: int | None = None
        self._old: dict[int, object] = {}

    def __enter__(self) -> StopOnSignals:
        if _main_thread():
            for signum in STOP_SIGNALS:
                with contextlib.suppress(OSError, ValueError):
                    self._old[signum] = signal.signal(signum, self._handle)
        return self

    def _handle(self, signum, frame):
        self.count += 1
        self.signum = signum
        _last["signum"] = signum
        self.state.stop_requested = True
        if self.count >= 2:
            raise KeyboardInterrupt

    def reason(self, twice: bool = False) -> str:
        """The stop reason recorded in the file."""
        if self.signum in (None, signal.SIGINT):
            return "aborted by the user (Ctrl-C twice)" if twice else \
                "interrupted by the user (Ctrl-C)"
        return f"{'aborted' if twice else 'interrupted'} by {name(self.signum)}" + \
            (" twice" if twice else "")

    def shield(self) -> None:
        """Ignore further stop signals while finalizing (stop-all, stop record)."""
        for signum in self._old:
            with contextlib.suppress(OSError, ValueError):
                signal.signal(signum, signal.SIG_IGN)

    def __exit__(self, *exc) -> None:
        for signum, handler in self._old.items():
            with contextlib.suppress(OSError, ValueError, TypeError):
                signal.signal(signum, handler)
        self._old.clear()


__all__ = ["EXIT_INTERRUPTED", "STOP_SIGNALS", "StopOnSignals", "Stopped", "exit_code",
           "installed", "last_signal", "name"]
