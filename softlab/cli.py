"""The ``softlab`` command line (typer + rich): only assembles the app from ``softlab.commands``.

Every user-facing failure is a :class:`~softlab.errors.SoftlabError`: one line on stderr
(``softlab: error: ...``) and exit code 2 (bad input) or 3 (device or run failure); ``--debug``
shows the traceback instead. Option errors are reported the same way, in one line.
"""

from __future__ import annotations

import contextlib
import os
import sys
from typing import Annotated

import typer

from softlab import __version__, signals
from softlab.commands import available_modules
from softlab.commands.ui import EXIT_INTERRUPTED, flush_stdout, guard_streams, out
from softlab.errors import SoftlabError

app = typer.Typer(
    name="softlab",
    help="A lab toolkit for soft continuum robots: record, calibrate, estimate, control.\n\n"
    "Devices: sim://RIG (simulated board, the default), replay://FILE.h5, a serial port or "
    "any pyserial URL.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)
_DEBUG = {"on": False}


def _version(value: bool) -> None:
    if value:
        out.print(f"softlab {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks on errors.")] = False,
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    _DEBUG["on"] = debug


for _module in available_modules():
    _module.register(app)


def _interrupted() -> int:
    """A stop signal (or Ctrl-C) ended the command outside a run: one line, 128 + signal."""
    print(f"softlab: interrupted ({signals.name(signals.last_signal())})", file=sys.stderr)
    return signals.exit_code(EXIT_INTERRUPTED)


def _reader_gone() -> int:
    """The reader went away (``softlab rigs | head -1``): what it wanted, it has. Quietly 0;
    the rest of the output goes nowhere, so the interpreter's last flush cannot fail."""
    with contextlib.suppress(OSError, ValueError):
        os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
    return 0


# --- entry point ----------------------------------------------------------------------------
def _flag_value_hint(args: list[str]) -> str:
    """``--force true``: a flag is on by being there (``--force``), off by leaving it out (or
    by its negative, ``--no-force``, where it has one)."""
    for before, arg in zip(args, args[1:], strict=False):
        if before.startswith("--") and arg.lower() in ("true", "false", "yes", "no", "1", "0"):
            return f"; {before} is a flag and takes no value: give {before} alone, or leave it out"
    return ""


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; map errors to one line and an exit code."""
    args = sys.argv[1:] if argv is None else argv
    debug = "--debug" in args
    command = typer.main.get_command(app)
    if "softlab.store" in sys.modules or any("replay://" in a for a in args):
        from softlab.store import begin_command  # h5py only when a command needs it

        begin_command(args)  # this command's replay:// files are inputs: never its outputs
    if argv is None:
        guard_streams()  # the command line's own streams: closed, full, ascii (commands/ui.py)
    try:
        # SIGTERM and SIGHUP stop like Ctrl-C; from the command line (argv None) a watchdog
        # process also ends a command stuck in a C call (softlab.signals).
        with signals.installed(hard_stop=argv is None):
            # The command's context, invoked here rather than through typer's main(), which
            # would turn a KeyboardInterrupt into a silent Exit(130) and a broken pipe into
            # exit 1 before this function could answer them.
            with command.make_context("softlab", list(args)) as ctx:
                code = command.invoke(ctx)
            flush_stdout()
        return code if isinstance(code, int) else 0
    except KeyboardInterrupt:
        return _interrupted()
    except SoftlabError as exc:
        if debug:
            raise
        print(f"softlab: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except BrokenPipeError:
        return _reader_gone()
    except SystemExit as exc:
        if isinstance(exc.__context__, BrokenPipeError):  # rich's own console (typer's help)
            return _reader_gone()
        raise
    except Exception as exc:  # noqa: BLE001
        # typer's command-line errors (its click: Exit, Abort, UsageError and friends) are
        # recognized by shape, so this works whether typer uses click or its own copy of it.
        name = type(exc).__name__
        code = getattr(exc, "exit_code", None)
        if name in ("Exit", "Abort") and isinstance(exc.__context__, KeyboardInterrupt):
            return _interrupted()  # typer turns a KeyboardInterrupt into Exit(130)
        if name == "Exit" and isinstance(code, int):
            return code
        if name == "Abort":
            return _interrupted()
        if hasattr(exc, "format_message") and isinstance(code, int):
            ctx = getattr(exc, "ctx", None)
            path = getattr(ctx, "command_path", "softlab") if ctx is not None else "softlab"
            message = " ".join(exc.format_message().split())
            if "unexpected extra argument" in message:
                message += _flag_value_hint(args)
            print(f"softlab: error: {message} (see: {path} --help)", file=sys.stderr)
            return code
        if debug:
            raise
        print(f"softlab: internal error: {name}: {exc} "
              "(run with --debug for the traceback, and please report it)", file=sys.stderr)
        return 1
    finally:
        if "softlab.store" in sys.modules:  # the declared inputs were this command's only
            sys.modules["softlab.store"].begin_command()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
