"""``softlab inspect``, ``softlab record``, ``softlab demo`` and ``softlab sim serve``: the session
files, recording, the whole pipeline on the simulators, a simulated board on a pty."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from softlab.commands.ui import DeviceOpt, LiveDisplay, RigOpt, err, finish_run, out, print_result

sim_app = typer.Typer(help="Simulated boards.", no_args_is_help=True)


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


DEFAULT_DURATION_S = 10.0


def replay_duration(device: str) -> float | None:
    """How long a ``replay://FILE`` device plays: up to its file's last sample plus one second,
    so that the run ends at the end of the file ("the replay ended"); None for any other device
    or a file that cannot be read (opening the device then says why)."""
    from softlab.errors import SoftlabError
    from softlab.store import SessionReader, url_path

    path = url_path(device)
    if path is None:
        return None
    try:
        with SessionReader(path) as reader:
            n = reader.stream_length("samples")
            last = reader.stream("samples", ["host_time"], n - 1, n)["host_time"] if n else ()
    except SoftlabError:
        return None
    return max(0.0, float(last[-1])) + 1.0 if len(last) else None


def record(
    output: Annotated[Path, typer.Option("--output", "-o", help="Session file to write (.h5).")],
    device: DeviceOpt = "sim://sperling-arm",
    rig: RigOpt = None,
    duration: Annotated[float | None, typer.Option(
        "--duration", help="Recording length, s (default 10 s; a replay:// device: to the end "
        "of its file).")] = None,
    rate: Annotated[float, typer.Option("--rate", help="Sample rate, Hz (1-2000).")] = 100.0,
    force: Annotated[bool, typer.Option(
        "--force/--no-force", help="Overwrite an existing output.")] = False,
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

    if duration is None:
        duration = replay_duration(device) or DEFAULT_DURATION_S
    rec.check_parameters(duration, rate)
    check_output(output, force)
    cal = None
    if calibration is not None:
        from softlab.formats.calibration import load_calibration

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


def demo(
    output_dir: Annotated[Path, typer.Option("--output-dir", help="Where the demo's files go.")]
    = Path("demo-output"),
    duration: Annotated[float, typer.Option("--duration", help="Recording length, s.")] = 10.0,
    clock: Annotated[str, typer.Option("--clock", help="real or virtual time.")] = "real",
    force: Annotated[bool, typer.Option(
        "--force/--no-force", help="Overwrite the files of an earlier demo in --output-dir.")]
    = False,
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

    rec.check_parameters(duration, 100.0)  # before anything is made: a bad option writes nothing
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


def register(app: typer.Typer) -> None:
    app.add_typer(sim_app, name="sim")
    app.command()(inspect)
    app.command()(record)
    app.command()(demo)
