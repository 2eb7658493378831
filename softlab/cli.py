"""The ``softlab`` command line (typer + rich). Thin: parse, call one protocol, print.

Every user-facing failure is a :class:`~softlab.errors.SoftlabError`: one line on stderr
(``softlab: error: ...``) and exit code 2 (bad input) or 3 (device or run failure); ``--debug``
shows the traceback instead. Option errors are reported the same way, in one line.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from softlab import __version__, signals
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
rigs_app = typer.Typer(help="List the rig descriptions, or show one.", invoke_without_command=True,
                       no_args_is_help=False)
sim_app = typer.Typer(help="Simulated boards.", no_args_is_help=True)
app.add_typer(rigs_app, name="rigs")
app.add_typer(sim_app, name="sim")

out = Console()
err = Console(stderr=True)
_DEBUG = {"on": False}

EXIT_INTERRUPTED = 130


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


# --- rigs -----------------------------------------------------------------------------------
@rigs_app.callback()
def rigs_list(ctx: typer.Context) -> None:
    """List the built-in rigs (``softlab rigs show NAME`` prints one)."""
    if ctx.invoked_subcommand is not None:
        return
    from softlab.rigs import builtin_rig_names, load_rig

    table = Table(title="Built-in rigs", show_lines=False)
    for col in ("name", "title", "channels", "truth", "actuators", "simulated"):
        table.add_column(col)
    from softlab.device.sim import has_simulator

    for name in builtin_rig_names():
        rig = load_rig(name)
        table.add_row(rig.name, rig.title, str(len(rig.channels)), str(len(rig.truth)),
                      str(len(rig.actuators)), "yes" if has_simulator(rig) else "no")
    out.print(table)
    out.print("Any rig option also takes the path of your own rig file (docs/rigs.md).")


@rigs_app.command("show")
def rigs_show(
    name: Annotated[str, typer.Argument(help="Built-in rig name or path of a .toml rig file.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print as JSON.")] = False,
) -> None:
    """Print one rig description: geometry, channels, actuators and limits."""
    from dataclasses import asdict

    from softlab.rigs import load_rig

    rig = load_rig(name)
    if as_json:
        data = asdict(rig)
        data.pop("text")
        data["path"] = str(rig.path)
        print(json.dumps(data, indent=2, default=str))
        return
    out.print(f"[bold]{rig.name}[/bold] — {rig.title}")
    out.print(f"source: {rig.source}")
    if rig.description:
        out.print(rig.description)
    geo = Table(title="geometry (SI)")
    geo.add_column("key")
    geo.add_column("value")
    for k, v in rig.geometry.items():
        geo.add_row(k, ", ".join(f"{x:g}" for x in v) if isinstance(v, tuple) else f"{v:g}")
    out.print(geo)
    for title, chans in (("channels", rig.channels), ("ground truth", rig.truth)):
        if not chans:
            continue
        t = Table(title=title)
        for col in ("name", "kind", "unit", "where", "conversion"):
            t.add_column(col)
        for c in chans:
            where = []
            if c.angle_rad is not None:
                where.append(f"{c.angle_rad * 180 / 3.141592653589793:.0f}°")
            if c.radius_m is not None:
                where.append(f"r={c.radius_m * 1000:g} mm")
            conv = ""
            if c.conversion:
                conv = c.conversion["type"] + " " + ", ".join(
                    f"{k}={v}" for k, v in c.conversion.items() if k != "type" and v is not None)
            t.add_row(c.name, c.kind, c.unit, " ".join(where), conv)
        out.print(t)
    if rig.actuators:
        t = Table(title="actuators")
        for col in ("name", "kind", "limits", "parameters"):
            t.add_column(col)
        for a in rig.actuators:
            limits = ", ".join(f"{k} [{lo:g}, {hi:g}]" for k, (lo, hi) in a.limits.items())
            params = ", ".join(f"{k}={v:g}" for k, v in (a.parameters or {}).items()
                               if isinstance(v, float))
            t.add_row(a.name, a.kind, limits, params)
        out.print(t)
    s = rig.serial
    out.print(f"serial: {s.baudrate} baud, board '{s.board}', reset on open: "
              f"{'yes' if s.reset_on_open else 'no'}, watchdog {s.watchdog_s:g} s")


# --- inspect --------------------------------------------------------------------------------
@app.command()
def inspect(
    file: Annotated[Path, typer.Argument(help="A session file (.h5).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the stable JSON summary.")] = False,
) -> None:
    """Summarize a session file: rig, device, samples, losses, completeness.

    The --json keys are stable: format, rig, device, protocol, samples, duration_s, channels,
    lost, corrupt, complete, exit_status.
    """
    from softlab.store import SessionReader

    with SessionReader(file) as reader:
        summary = reader.summary()
        events = reader.events()
        units = reader.units("samples")
    if as_json:
        print(json.dumps(summary, indent=2))
        return
    t = Table(title=str(file), show_header=False)
    t.add_column("field", style="bold")
    t.add_column("value")
    status = summary["exit_status"] or "[yellow]incomplete (no stop record: crashed run?)[/yellow]"
    rows = [
        ("format", summary["format"]), ("rig", summary["rig"]), ("device", summary["device"]),
        ("board", f"{summary['board']} (firmware {summary['firmware']})"),
        ("protocol", summary["protocol"]), ("samples", f"{summary['samples']:,}"),
        ("duration", f"{summary['duration_s']:.3f} s"),
        ("channels", ", ".join(f"{c} ({units.get(c, '')})" for c in summary["channels"])),
        ("ground truth", ", ".join(summary["truth"]) or "none"),
        ("lost", str(summary["lost"])), ("corrupt", str(summary["corrupt"])),
        ("exit status", status), ("stop reason", summary["stop_reason"] or ""),
        ("created", summary["created_utc"]), ("events", str(len(events))),
    ]
    for k, v in rows:
        t.add_row(k, str(v))
    out.print(t)


# --- record ---------------------------------------------------------------------------------
DeviceOpt = Annotated[str, typer.Option(
    "--device", "-d", help="Device URL: sim://RIG[?seed=N&clock=virtual], replay://FILE.h5, "
    "/dev/ttyACM0 or a pyserial URL.")]
RigOpt = Annotated[str | None, typer.Option(
    "--rig", help="Rig name or rig file; by default the board's identification picks it.")]


class LiveDisplay:
    """A rich live panel that subscribes to the sample stream (never inside the loop).

    ``duration_s`` is the whole run's planned length (every step of a plan together); the bar
    shows the time elapsed against it, the current phase, samples, rate, lost and corrupt.
    """

    def __init__(self, console: Console, duration_s: float, title: str):
        from rich.progress import (
            BarColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        self.total = float(duration_s)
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
        self.progress.update(self.task, completed=min(state.elapsed_s, self.total),
                             phase=state.phase, samples=state.samples, rate=rate,
                             lost=state.lost, corrupt=state.corrupt)


def print_result(result, output: Path) -> None:
    style = {"ok": "green", "interrupted": "yellow", "failed": "red"}[result.exit_status]
    err.print(f"[{style}]{result.exit_status}[/{style}]: {result.samples:,} samples, "
              f"{result.lost} lost, {result.corrupt} corrupt → {output} ({result.reason})",
              soft_wrap=True)


def finish_run(result) -> None:
    if result.exit_status == "interrupted":
        raise typer.Exit(signals.exit_code(EXIT_INTERRUPTED))  # 130, 143 (TERM), 129 (HUP)
    if result.exit_status == "failed":
        if isinstance(result.error, SoftlabError):
            raise result.error
        raise result.error  # an unexpected bug: main() prints it in one line (or --debug)


@app.command()
def record(
    output: Annotated[Path, typer.Option("--output", "-o", help="Session file to write (.h5).")],
    device: DeviceOpt = "sim://sperling-arm",
    rig: RigOpt = None,
    duration: Annotated[float, typer.Option("--duration", help="Recording length, s.")] = 10.0,
    rate: Annotated[float, typer.Option("--rate", help="Sample rate, Hz (1-2000).")] = 100.0,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing output.")] = False,
    no_wire: Annotated[bool, typer.Option("--no-wire",
                                          help="Do not keep the raw wire traffic.")] = False,
    as_json: Annotated[bool, typer.Option("--json",
                                          help="Print the file's summary as JSON.")] = False,
    calibration: Annotated[Path | None, typer.Option(
        "--calibration", help="A calibration (softlab calibrate): also store calibrated "
        "lengths.")] = None,
) -> None:
    """Stream a rig's channels into a session file, with a live display.

    Ctrl-C stops cleanly and keeps every sample (twice aborts at once, still closing the file).

    Example: softlab record --device sim://sperling-arm --duration 60 --rate 200 -o run1.h5
    """
    from softlab.device import open_device
    from softlab.protocols import record as rec
    from softlab.store import SessionReader, check_output

    rec.check_parameters(duration, rate)
    check_output(output, force)
    cal = None
    if calibration is not None:
        from softlab.calibration import load_calibration

        cal = load_calibration(calibration)
    with open_device(device, rig, wire_log=not no_wire) as dev:
        display = LiveDisplay(err, duration, f"recording {dev.rig.name}")
        with display:
            result = rec.record(dev, output, duration, rate, force=force, wire=not no_wire,
                                subscribers=[display], calibration=cal)
    print_result(result, output)
    if as_json:
        with SessionReader(output) as reader:
            print(json.dumps(reader.summary(), indent=2))
    finish_run(result)


# --- demo -----------------------------------------------------------------------------------
@app.command()
def demo(
    output_dir: Annotated[Path, typer.Option("--output-dir", help="Where the demo's files go.")]
    = Path("demo-output"),
    duration: Annotated[float, typer.Option("--duration", help="Recording length, s.")] = 10.0,
    clock: Annotated[str, typer.Option("--clock", help="real or virtual time.")] = "real",
    force: Annotated[bool, typer.Option("--force", help="Overwrite the files of an earlier "
                                        "demo in --output-dir.")] = False,
) -> None:
    """The main job on the simulated rigs, end to end: record, calibrate, estimate, move, control.

    Records the simulated tendon arm, then runs each area's demo step in turn.
    """
    from softlab.commands import DemoContext, available_modules
    from softlab.device import open_device
    from softlab.protocols import record as rec

    if clock not in ("real", "virtual"):
        raise typer.BadParameter("must be 'real' or 'virtual'", param_hint="--clock")
    from softlab.store import check_output_dir

    check_output_dir(output_dir, force).mkdir(parents=True, exist_ok=True)
    path = output_dir / "record.h5"
    url = f"sim://sperling-arm?seed=1&clock={clock}"
    err.print(f"[bold]softlab demo[/bold]: {duration:g} s from {url} at 100 Hz, pulling and "
              f"releasing each tendon in turn → {path}")
    with open_device(url) as dev:
        with LiveDisplay(err, duration, "recording sperling-arm") as display:
            result = rec.record_exercise(dev, path, duration, 100.0, force=True,
                                         subscribers=[display])
    print_result(result, path)
    finish_run(result)
    inspect(path, as_json=False)
    ctx = DemoContext(output_dir=output_dir, clock=clock, console=err, files={"record": path})
    for module in available_modules():
        step = getattr(module, "demo_step", None)
        if step is not None:
            step(ctx)


# --- sim ------------------------------------------------------------------------------------
@sim_app.command("serve")
def sim_serve(
    rig: Annotated[str, typer.Argument(help="Simulated rig, e.g. sperling-arm.")],
    seed: Annotated[int, typer.Option("--seed", help="Noise seed.")] = 0,
    link: Annotated[Path | None, typer.Option(
        "--link", help="Also make a symlink to the pty at this path.")] = None,
    duration: Annotated[float | None, typer.Option(
        "--duration", help="Stop after this many seconds (default: until Ctrl-C).")] = None,
) -> None:
    """Serve a simulated board on a pseudo-terminal for any serial client.

    Prints the pty's path; connect with: softlab record --device /dev/pts/N -o run.h5
    """
    from softlab.device.sim.pty import serve

    serve(rig, seed=seed, link=link, duration_s=duration, announce=lambda p: print(p, flush=True))


for _module in __import__("softlab.commands", fromlist=["available_modules"]).available_modules():
    _module.register(app)


# --- entry point ----------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    """Run the CLI; map errors to one line and an exit code."""
    args = sys.argv[1:] if argv is None else argv
    debug = "--debug" in args
    command = typer.main.get_command(app)
    from softlab.store import begin_command

    begin_command(args)  # this command's replay:// files are inputs: never its outputs
    try:
        with signals.installed():  # SIGTERM and SIGHUP stop like Ctrl-C
            code = command.main(args=args, prog_name="softlab", standalone_mode=False)
        # Without standalone mode, an Exit(code) raised in a command comes back as its code.
        return code if isinstance(code, int) else 0
    except KeyboardInterrupt:
        print(f"softlab: interrupted ({signals.name(signals.last_signal())})", file=sys.stderr)
        return signals.exit_code(EXIT_INTERRUPTED)
    except SoftlabError as exc:
        if debug:
            raise
        print(f"softlab: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except Exception as exc:  # noqa: BLE001
        # typer's command-line errors (its click: Exit, Abort, UsageError and friends) are
        # recognized by shape, so this works whether typer uses click or its own copy of it.
        name = type(exc).__name__
        code = getattr(exc, "exit_code", None)
        if name == "Exit" and isinstance(code, int):
            return code
        if name == "Abort":
            print("softlab: interrupted", file=sys.stderr)
            return signals.exit_code(EXIT_INTERRUPTED)
        if hasattr(exc, "format_message") and isinstance(code, int):
            ctx = getattr(exc, "ctx", None)
            path = getattr(ctx, "command_path", "softlab") if ctx is not None else "softlab"
            message = " ".join(exc.format_message().split())
            print(f"softlab: error: {message} (see: {path} --help)", file=sys.stderr)
            return code
        if debug:
            raise
        print(f"softlab: internal error: {name}: {exc} "
              "(run with --debug for the traceback, and please report it)", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
