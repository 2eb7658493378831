"""What every command shares: the consoles, the one live progress display, the run summary and
the exit code of a run, the device and rig options, and the declarations of the files a command
reads and writes (:func:`input_argument`, :func:`input_option`, :func:`output_option`). The only
module the commands share."""

from __future__ import annotations

import errno
import os
import stat
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape

from softlab.errors import BadInput, SoftlabError


class _Console(Console):
    def on_broken_pipe(self) -> None:
        # rich would exit 1; the reader went away (``| head -1``): main() ends quietly with 0.
        raise BrokenPipeError


out = _Console()
err = _Console(stderr=True)


# --- the output streams ---------------------------------------------------------------------
class OutputStreamError(SoftlabError):
    """Standard output cannot take the results (closed, disk full, an I/O error). Exit 3."""

    exit_code = 3


class _Closed:
    """Standard output as a process without one sees it: every write fails."""

    encoding = "utf-8"
    errors = "replace"

    def write(self, text: str) -> int:
        raise OSError(errno.EBADF, "standard output is closed")

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return False

    def fileno(self) -> int:
        raise OSError(errno.EBADF, "standard output is closed")


class _Guarded:
    """Standard output whose write errors become one line and exit 3 (a broken pipe stays a
    BrokenPipeError: the reader went away, ``softlab rigs | head -1``)."""

    def __init__(self, stream):
        self._stream = stream

    def _failed(self, exc: OSError) -> OutputStreamError:
        return OutputStreamError(f"cannot write the results to standard output "
                                 f"({exc.strerror or exc}): they are lost")

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            raise
        except OSError as exc:
            raise self._failed(exc) from None

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            raise
        except OSError as exc:
            raise self._failed(exc) from None

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def guard_streams() -> None:
    """For the command line: a closed standard output or error is held by /dev/null (so no
    file the command opens gets its number), writing results to a closed or failing standard
    output is one line and exit 3, and text the terminal's encoding cannot show is replaced
    (``PYTHONIOENCODING=ascii``), never an internal error."""
    for fd, name in ((1, "stdout"), (2, "stderr")):
        try:
            os.fstat(fd)
            closed = False
        except OSError:
            closed = True
            null = os.open(os.devnull, os.O_WRONLY)
            if null != fd:
                os.dup2(null, fd)
                os.close(null)
        stream = getattr(sys, name)
        if closed or stream is None:
            stream = _Closed() if name == "stdout" else open(os.devnull, "w")  # noqa: SIM115
        elif hasattr(stream, "reconfigure"):
            try:
                stream.reconfigure(errors="replace")
            except (OSError, ValueError):
                pass
        setattr(sys, name, _Guarded(stream) if name == "stdout" else stream)


def flush_stdout() -> None:
    """The results' last bytes: a failure is an OutputStreamError (exit 3)."""
    sys.stdout.flush()


def _braces(value: str) -> str:
    """Text inside a rich progress column's format string (which str.format() reads)."""
    return value.replace("{", "{{").replace("}", "}}")


def text(value) -> str:
    """A file name, a board's message or any text from outside, safe inside rich markup."""
    return escape(str(value))

EXIT_INTERRUPTED = 130


# --- the files a command reads and writes ---------------------------------------------------
# Every file a command reads is declared where its option is: input_argument / input_option
# declare it to the store (softlab.store.declare_inputs) as the command line is parsed, so every
# output check of the command (check_output, atomic_output, the session writer, the figures)
# refuses it as an output, even with --force, by inode (hard and symbolic links included). A
# FIFO, a device or a socket given as a file is refused at once, never opened.
def _regular(path: Path, what: str, follow: bool) -> None:
    try:
        mode = (os.stat if follow else os.lstat)(path).st_mode
    except OSError:
        return  # a missing file: the command says so in its own words
    if stat.S_ISREG(mode) or stat.S_ISDIR(mode) or (not follow and stat.S_ISLNK(mode)):
        return
    kind = ("a FIFO" if stat.S_ISFIFO(mode) else "a device" if stat.S_ISCHR(mode)
            or stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode) else "not a file")
    raise BadInput(f"the {what} '{path}' is {kind}, not a regular file: softlab "
                   f"{'reads' if follow else 'writes'} only regular files")


def _declare_inputs(value: Any) -> Any:
    if value is None:
        return value
    paths = [Path(v) for v in (value if isinstance(value, list | tuple) else [value])]
    for path in paths:
        _regular(path, "input", follow=True)
    if paths:
        from softlab.store import declare_inputs

        declare_inputs(*paths)
    return value


def _declare_rig(value: Any) -> Any:
    """An option naming a built-in rig (material, ...) or a file: a file is an input."""
    if value is not None and os.path.exists(value):
        _declare_inputs(Path(value))
    return value


def _check_output(value: Any) -> Any:
    if value is not None:
        _regular(Path(value), "output", follow=False)
    return value


def input_argument(**kwargs: Any) -> Any:
    """A ``typer.Argument`` for file(s) the command reads: declared as inputs when parsed."""
    return typer.Argument(callback=_declare_inputs, **kwargs)


def input_option(*names: str, **kwargs: Any) -> Any:
    """A ``typer.Option`` for a file the command reads: declared as an input when parsed."""
    return typer.Option(*names, callback=_declare_inputs, **kwargs)


def rig_option(*names: str, **kwargs: Any) -> Any:
    """A ``typer.Option`` naming a rig or a rig file, or anything built in or a file (the
    I-Support ``--material``): a file is declared as an input."""
    return typer.Option(*names, callback=_declare_rig, **kwargs)


def output_option(*names: str, **kwargs: Any) -> Any:
    """A ``typer.Option`` for a file or folder the command writes: a FIFO, a device or a socket
    is refused when parsed (the output rule itself is :func:`softlab.store.check_output`)."""
    return typer.Option(*names, callback=_check_output, **kwargs)


# --- record ---------------------------------------------------------------------------------
DeviceOpt = Annotated[str, typer.Option(
    "--device", "-d", help="Device URL: sim://RIG[?seed=N&clock=virtual], replay://FILE.h5, "
    "/dev/ttyACM0 or a pyserial URL.")]
RigOpt = Annotated[str | None, rig_option(
    "--rig", help="Rig name or rig file; by default the board's identification picks it.")]
#: The one --tracker option of every command that records (docs/trackers.md): the device and
#: its tracker are opened together by softlab.device.open_device(..., tracker=URL).
TrackerOpt = Annotated[str | None, typer.Option(
    "--tracker", help="Tracker URL beside the board: natnet://HOST[:PORT] (OptiTrack Motive), "
    "ndi://PORT (NDI Aurora/Polaris), sim://RIG[?rate=HZ&latency=S&noise=M] (a sim:// "
    "board's own twin tracker). Its frames go to the session's truth at its own times.")]

# --- protocol options: the ones every protocol command has ---------------------------------
#: ``--set KEY=VALUE`` (repeatable): any parameter of the protocol, by its declared name, in
#: TOML syntax; checked by the parameter's declaration like the file's own values.
SetOption = Annotated[list[str] | None, typer.Option(
    "--set", metavar="KEY=VALUE", help="Set any parameter of the protocol by its name (TOML "
    "value syntax, SI units); repeatable; it wins over the file, a named option over it.")]


def protocol_sets(sets: list[str] | None) -> dict[str, str]:
    """The ``--set`` options as {name: value text} (BadInput for one without ``=``)."""
    from softlab.protocols.files import parse_sets

    return parse_sets(sets or [])


class LiveDisplay:
    """A rich live panel that subscribes to the sample stream (never inside the loop).

    ``duration_s`` is the whole run's planned length (every step of a plan together); the bar
    shows the time elapsed against it, the current phase (from the runner's phase events;
    ``detail(state) -> str`` words it instead when given), samples, rate, lost and corrupt.
    """

    def __init__(self, console: Console, duration_s: float, title: str, detail=None):
        from rich.progress import (
            BarColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        self.total = float(duration_s)
        self.detail = detail
        self.progress = Progress(
            TextColumn(f"[bold]{_braces(text(title))}[/bold]"), BarColumn(),
            TextColumn("{task.completed:.1f}/{task.total:.1f} s"),
            TextColumn("{task.fields[phase]}"),
            TextColumn("{task.fields[samples]:>9,} samples"),
            TextColumn("{task.fields[rate]:>8.1f} Hz"),
            TextColumn("lost {task.fields[lost]}"), TextColumn("corrupt {task.fields[corrupt]}"),
            TimeRemainingColumn(), console=console, transient=False, refresh_per_second=4)
        self.task = self.progress.add_task("run", total=self.total, phase="", samples=0,
                                           rate=0.0, lost=0, corrupt=0)

    started = False

    def __enter__(self):
        return self  # starts with the first batch, so set-up errors print alone

    def __exit__(self, *exc):
        if self.started:
            self.progress.stop()

    def __call__(self, batch, state) -> None:
        if not self.started:
            self.started = True
            self.progress.start()
        rate = state.samples / state.elapsed_s if state.elapsed_s > 0 else 0.0
        phase = self.detail(state) if self.detail is not None else state.phase
        self.progress.update(self.task, completed=min(state.elapsed_s, self.total),
                             phase=phase, samples=state.samples, rate=rate,
                             lost=state.lost, corrupt=state.corrupt)

    def prompt(self, text: str) -> None:
        """An instruction for the operator (a real rig), printed above the progress bar."""
        self.progress.console.print(f"[bold yellow]→ {escape(text)}[/bold yellow]")


def print_result(result, output: Path) -> None:
    style = {"ok": "green", "interrupted": "yellow", "failed": "red"}[result.exit_status]
    err.print(f"[{style}]{result.exit_status}[/{style}]: {result.samples:,} samples, "
              f"{result.lost} lost, {result.corrupt} corrupt → {text(output)} "
              f"({text(result.reason)})", soft_wrap=True)
    gaps = _gap_alerts(output)
    if gaps:
        err.print(f"[yellow]warning[/yellow]: the host stopped reading the link {len(gaps)} "
                  f"time(s), the longest {max(gaps):.2f} s (SIGSTOP, suspend, overload): "
                  "samples around it may be late or lost; the session's events say when",
                  soft_wrap=True)


def _gap_alerts(output: Path) -> list[float]:
    """The host gaps (s) a run recorded as ``alert`` events (``gap: ...``), if any."""
    try:
        from softlab.store import SessionReader

        with SessionReader(output) as reader:
            messages = [d.get("message", "") for _, kind, d in reader.events()
                        if kind == "alert"]
    except Exception:  # noqa: BLE001 - a summary line never fails a run
        return []
    gaps = []
    for m in messages:
        if isinstance(m, str) and m.startswith("gap:"):
            try:
                gaps.append(float(m.split(" for ", 1)[1].split(" s", 1)[0]))
            except (IndexError, ValueError):
                gaps.append(float("nan"))
    return gaps


def finish_run(result) -> None:
    if result.exit_status == "interrupted":
        from softlab import signals

        raise typer.Exit(signals.exit_code(EXIT_INTERRUPTED))  # 130, 143 (TERM), 129 (HUP)
    if result.exit_status == "failed":
        if isinstance(result.error, SoftlabError):
            raise result.error
        raise result.error  # an unexpected bug: main() prints it in one line (or --debug)


__all__ = ["DeviceOpt", "EXIT_INTERRUPTED", "LiveDisplay", "OutputStreamError", "RigOpt",
           "TrackerOpt", "err", "finish_run", "flush_stdout", "guard_streams", "input_argument",
           "input_option", "out", "output_option", "print_result", "rig_option", "text"]
