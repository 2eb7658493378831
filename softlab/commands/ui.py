"""What every command shares: the consoles, the one live progress display, the run summary and
the exit code of a run, the device and rig options. The only module the commands share."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape

from softlab.errors import SoftlabError

out = Console()
err = Console(stderr=True)


def _flags_show_no_value() -> None:
    """Help lists a flag (``--force``, ``--json``) without a value type: typer's rich help
    (0.2x) prints the annotation's type for every option, so a flag read ``--force <bool>``
    and invited ``--force true``, which the parser (rightly) refuses. The one shared place
    every command's help goes through: an option that is a flag has no value to show."""
    from typer.core import TyperOption

    shown = getattr(TyperOption, "display_type_rich", None)
    if shown is None or getattr(shown, "softlab_flags", False):
        return

    def display_type_rich(self, ctx):
        return None if getattr(self, "is_flag", False) else shown(self, ctx)

    display_type_rich.softlab_flags = True
    TyperOption.display_type_rich = display_type_rich


_flags_show_no_value()

EXIT_INTERRUPTED = 130
#: ``--strict``: a result that is not sound (mostly flagged samples, a target missed by the
#: tracker, a loop that never settled) exits 4 instead of 0, after the report is printed.
EXIT_UNSOUND = 4
#: A result built on more than this share of flagged samples is said to be unsound.
FLAGGED_MOST = 0.5

StrictOpt = Annotated[bool, typer.Option(
    "--strict/--no-strict", help="Exit with code 4 when the result is not sound (mostly "
    "flagged samples, missed targets, no settling); the report is printed either way.")]

# --- record ---------------------------------------------------------------------------------
DeviceOpt = Annotated[str, typer.Option(
    "--device", "-d", help="Device URL: sim://RIG[?seed=N&clock=virtual], replay://FILE.h5, "
    "/dev/ttyACM0 or a pyserial URL.")]
RigOpt = Annotated[str | None, typer.Option(
    "--rig", help="Rig name or rig file; by default the board's identification picks it.")]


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
            TextColumn(f"[bold]{title}[/bold]"), BarColumn(),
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
        self.progress.console.print(f"[bold yellow]→ {text}[/bold yellow]")


def print_result(result, output: Path) -> None:
    style = {"ok": "green", "interrupted": "yellow", "failed": "red"}[result.exit_status]
    err.print(f"[{style}]{result.exit_status}[/{style}]: {result.samples:,} samples, "
              f"{result.lost} lost, {result.corrupt} corrupt → {output} ({result.reason})",
              soft_wrap=True)


def warn(console: Console, text: str) -> None:
    """One highlighted line a person cannot miss: the result printed above is not sound."""
    console.print(f"[bold yellow]warning[/bold yellow]: {escape(text)}", soft_wrap=True,
                  highlight=False)


def finish_unsound(warnings: list[str], strict: bool) -> None:
    """After the report: with ``--strict``, any warning about the result exits 4."""
    if strict and warnings:
        raise typer.Exit(EXIT_UNSOUND)


def finish_run(result) -> None:
    if result.exit_status == "interrupted":
        from softlab import signals

        raise typer.Exit(signals.exit_code(EXIT_INTERRUPTED))  # 130, 143 (TERM), 129 (HUP)
    if result.exit_status == "failed":
        if isinstance(result.error, SoftlabError):
            raise result.error
        raise result.error  # an unexpected bug: main() prints it in one line (or --debug)


__all__ = ["DeviceOpt", "EXIT_INTERRUPTED", "EXIT_UNSOUND", "FLAGGED_MOST", "LiveDisplay", "RigOpt",
           "StrictOpt", "err", "finish_run", "finish_unsound", "out", "print_result", "warn"]
