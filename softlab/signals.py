"""Stop signals: SIGINT (Ctrl-C), SIGTERM and SIGHUP all stop a run the same way.

Inside a run (:class:`StopOnSignals`, used by the protocol runner) the first signal asks the run
to stop at the end of its current step: the rig is brought to its safe state (stop-all), the
file is closed as ``interrupted`` and the command exits ``128 + signal`` (130 for SIGINT, 143 for
SIGTERM, 129 for SIGHUP). A second signal aborts at once, and still stops the rig and closes the
file. While a run is finalized (stop-all, the stop record, the file's close and its compressed
copy) a stop signal interrupts nothing; the first is kept and delivered again once the file is
in place, so the command stops there. Outside a run (:func:`installed`, around the whole
command) every stop signal raises :class:`Stopped`, a KeyboardInterrupt, so every ``with``
block (devices, files) cleans up as it does for Ctrl-C.

A Python signal handler runs only between bytecodes: a C call that never returns (HDF5 spinning
on a damaged file holds the GIL, so no Python thread can run either) would leave the process
deaf. :func:`installed` with ``hard_stop`` therefore starts a watchdog *process* that reads the
``signal.set_wakeup_fd`` pipe (written by the C-level handler whatever the main thread does) and
an acknowledgement pipe (written by softlab's Python handlers). A stop signal whose Python
handler has not run within :data:`HANDLER_S` makes the watchdog print one line and send the
signal again; the SIGTERM and SIGHUP handlers are installed with ``SA_RESETHAND`` (Linux, glibc;
not SIGINT, whose second press is handled in Python: abort, the file still closed), so that
second delivery finds the default action and the process ends by the signal itself (the shell
sees 128 + signal) without running any Python: no partial output is renamed into place. A
handler that ran but whose command is still stopping after :data:`FINISH_S` gets the signal
again (a second signal: abort at once).
"""

from __future__ import annotations

import contextlib
import os
import platform
import signal
import subprocess
import sys
import threading

STOP_SIGNALS = tuple(s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM",
                                                                    "SIGHUP")) if s is not None)
EXIT_INTERRUPTED = 130  # 128 + SIGINT
#: A stop signal's Python handler must run within this (s), else the watchdog ends the process.
HANDLER_S = 1.5
#: After its handler ran, a command still running this long after the signal (s) gets it again.
FINISH_S = 5.0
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


# --- the hard stop: SA_RESETHAND and the watchdog process --------------------------------------
_SA_RESETHAND = 0x80000000
#: glibc's struct sigaction (x86-64, aarch64): handler (8 bytes), sa_mask (128), sa_flags (int).
_SIGACTION_SIZE, _FLAGS_AT = 152, 136
_hard: dict[str, object] = {"libc": None, "ack": None, "proc": None, "unraisable": None}


def _libc():
    if _hard["libc"] is None:
        import ctypes  # here: a help text installs no hard stop

        _hard["libc"] = ctypes.CDLL(None, use_errno=True)
    return _hard["libc"]


def _arm(signum: int) -> None:
    """Add ``SA_RESETHAND`` to the handler just installed for ``signum`` (hard stop only): its
    next delivery resets it to the default action, so a repeated signal ends the process even
    while the main thread is stuck in C."""
    if _hard["ack"] is None or signum == signal.SIGINT:
        return  # Ctrl-C twice is handled in Python (abort, the file still closed)
    import ctypes

    libc = _libc()
    buf = ctypes.create_string_buffer(_SIGACTION_SIZE)
    if libc.sigaction(signum, None, buf) != 0:
        return
    if int.from_bytes(buf.raw[:8], "little") in (0, 1):  # SIG_DFL, SIG_IGN: nothing to reset
        return
    flags = int.from_bytes(buf.raw[_FLAGS_AT:_FLAGS_AT + 4], "little") | _SA_RESETHAND
    buf.raw = buf.raw[:_FLAGS_AT] + flags.to_bytes(4, "little") + buf.raw[_FLAGS_AT + 4:]
    libc.sigaction(signum, buf, None)


def _set(signum: int, handler):
    """``signal.signal``, armed for the hard stop; returns the previous handler."""
    old = signal.signal(signum, handler)
    _arm(signum)
    return old


def _handled(signum: int) -> None:
    """A Python stop handler ran: note it, tell the watchdog, re-arm the (reset) handler."""
    _last["signum"] = signum
    fd = _hard["ack"]
    if fd is not None:
        with contextlib.suppress(OSError):
            os.write(fd, b"!")
        with contextlib.suppress(OSError, ValueError, TypeError):
            _set(signum, signal.getsignal(signum))


def hard_stop_supported() -> bool:
    import ctypes

    return sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc" and \
        ctypes.sizeof(ctypes.c_void_p) == 8


_WATCHDOG = r"""
import os, select, signal, sys, time
for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
    signal.signal(s, signal.SIG_IGN)
pid, wake, ack = (int(a) for a in sys.argv[1:4])
handler_s, finish_s = float(sys.argv[4]), float(sys.argv[5])
names = dict(p.split(":") for p in sys.argv[6].split(","))
received = acked = 0
pending = None  # (signal number, when it arrived)
while True:
    timeout = None
    if pending is not None:
        timeout = max(0.0, pending[1] + (handler_s if acked < received else finish_s)
                      - time.monotonic())
    ready = select.select([wake, ack], [], [], timeout)[0]
    if wake in ready:
        data = os.read(wake, 256)
        if not data:
            break
        for b in data:
            if str(b) in names:
                received += 1
                pending = (b, time.monotonic())
    if ack in ready:
        data = os.read(ack, 256)
        if not data:
            break
        acked += len(data)
    if pending is None or time.monotonic() < pending[1] + (
            handler_s if acked < received else finish_s):
        continue
    signum, name = pending[0], names[str(pending[0])]
    if acked < received:
        os.write(2, ("softlab: stopped by %s: the command did not answer it within %g s "
                     "(stuck in a C call, such as HDF5 reading a damaged file); an unfinished "
                     "output stays NAME.part\n" % (name, handler_s)).encode())
    else:
        os.write(2, ("softlab: still stopping %g s after %s: stopping at once\n"
                     % (finish_s, name)).encode())
    pending = None
    try:
        os.kill(pid, signum)
    except OSError:
        break
"""


def _start_watchdog() -> tuple[list[int], subprocess.Popen] | None:
    """The watchdog process and the fds this process keeps (wakeup and ack write ends)."""
    wake_r, wake_w = os.pipe()
    ack_r, ack_w = os.pipe()
    os.set_blocking(wake_w, False)
    os.set_blocking(ack_w, False)
    names = ",".join(f"{int(s)}:{name(s)}" for s in STOP_SIGNALS)
    try:
        proc = subprocess.Popen(
            [sys.executable, "-I", "-S", "-c", _WATCHDOG, str(os.getpid()), str(wake_r),
             str(ack_r), repr(HANDLER_S), repr(FINISH_S), names],
            pass_fds=(wake_r, ack_r), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            start_new_session=True)
    except OSError:
        for fd in (wake_r, wake_w, ack_r, ack_w):
            os.close(fd)
        return None
    os.close(wake_r)
    os.close(ack_r)
    return [wake_w, ack_w], proc


@contextlib.contextmanager
def installed(hard_stop: bool = False):
    """For a whole command: SIGINT, SIGTERM and SIGHUP raise :class:`Stopped`; the previous
    handlers come back at the end. ``hard_stop`` (the command-line entry point): a watchdog
    process ends the command if a stop signal's Python handler cannot run (module docstring)."""
    _last["signum"] = None
    old = {}
    watchdog = None
    old_wakeup = None
    if _main_thread():
        if hard_stop and hard_stop_supported():
            watchdog = _start_watchdog()
        if watchdog is not None:
            old_wakeup = signal.set_wakeup_fd(watchdog[0][0], warn_on_full_buffer=False)
            _hard["ack"] = watchdog[0][1]
        for signum in STOP_SIGNALS:
            with contextlib.suppress(OSError, ValueError):
                old[signum] = _set(signum, _raise_stopped)
    _hard["unraisable"] = own_hook = sys.unraisablehook
    sys.unraisablehook = _unraisable
    try:
        yield
    finally:
        sys.unraisablehook = own_hook
        for signum, handler in old.items():
            with contextlib.suppress(OSError, ValueError, TypeError):
                signal.signal(signum, handler)
        if watchdog is not None:
            signal.set_wakeup_fd(old_wakeup if old_wakeup is not None else -1)
            _hard["ack"] = None
            for fd in watchdog[0]:
                with contextlib.suppress(OSError):
                    os.close(fd)  # the watchdog reads the end of its pipes and exits
            _hard["proc"] = watchdog[1]  # not waited for (that would cost its start-up): it
            # ends by itself at the end of its pipes, and whoever outlives it reaps it


def _raise_stopped(signum, frame):
    _handled(signum)
    raise Stopped(signum)


def _unraisable(unraisable) -> None:
    """A stop that Python could not raise where its handler ran (inside a weakref callback or
    a ``__del__``, whose exceptions Python ignores): delivered again, so it stops the command
    at the next point that can raise, not 5 s later by the watchdog. Delivered from another
    thread a moment later (:data:`AGAIN_S`): the handler then runs in the main thread once
    this hook and the finalizer are done (raised at once, it would land in this hook and be
    ignored again; should it land in a finalizer again, this repeats). Anything else goes to
    the hook that was there before (Python's own, or a test runner's)."""
    exc = unraisable.exc_value
    if isinstance(exc, KeyboardInterrupt):
        signum = exc.signum if isinstance(exc, Stopped) else signal.SIGINT
        threading.Thread(target=_again, args=(signum,), daemon=True,
                         name="softlab-stop-again").start()
        return
    (_hard.get("unraisable") or sys.__unraisablehook__)(unraisable)


#: How long after a stop was lost in a finalizer it is delivered again (s).
AGAIN_S = 0.02


def _again(signum: int) -> None:
    import time

    time.sleep(AGAIN_S)
    signal.raise_signal(signum)


class StopOnSignals:
    """Within a run: a stop signal once requests a stop; twice raises KeyboardInterrupt now.

    ``state`` is anything with a ``stop_requested`` attribute (the runner's RunState).
    """

    def __init__(self, state):
        self.state = state
        self.count = 0
        self.signum: int | None = None
        self.deferred: int | None = None   # the first stop signal while finalizing
        self._old: dict[int, object] = {}

    def __enter__(self) -> StopOnSignals:
        if _main_thread():
            for signum in STOP_SIGNALS:
                with contextlib.suppress(OSError, ValueError):
                    self._old[signum] = _set(signum, self._handle)
        return self

    def _handle(self, signum, frame):
        self.count += 1
        self.signum = signum
        _handled(signum)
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
        """While finalizing (stop-all, the stop record, the file's close and compressed
        copy), a stop signal interrupts nothing: the first is kept (:attr:`deferred`) and
        :meth:`resume` delivers it again once the run is finalized, so the command stops
        there instead of going on as if it had not come (it used to be ignored)."""
        for signum in self._old:
            with contextlib.suppress(OSError, ValueError):
                _set(signum, self._defer)

    def _defer(self, signum, frame):
        _handled(signum)
        if self.deferred is None:
            self.deferred = signum

    def resume(self) -> None:
        """After :meth:`__exit__` (the handlers before the run back): a stop signal kept
        while finalizing is delivered again, to them (the command's: it stops there)."""
        if self.deferred is not None:
            signum, self.deferred = self.deferred, None
            signal.raise_signal(signum)

    def __exit__(self, *exc) -> None:
        for signum, handler in self._old.items():
            with contextlib.suppress(OSError, ValueError, TypeError):
                _set(signum, handler)
        self._old.clear()


__all__ = ["EXIT_INTERRUPTED", "FINISH_S", "HANDLER_S", "STOP_SIGNALS", "StopOnSignals",
           "Stopped", "exit_code", "hard_stop_supported", "installed", "last_signal", "name"]
