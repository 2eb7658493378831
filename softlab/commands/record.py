"""``softlab inspect``, ``softlab record``, ``softlab demo`` and ``softlab sim serve``: the session
files, recording, the whole pipeline on the simulators, a simulated board on a pty."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Annotated, Any

import typer

from softlab.commands.ui import (
    DeviceOpt,
    LiveDisplay,
    RigOpt,
    SetOption,
    Table,
    TrackerOpt,
    err,
    finish_run,
    input_argument,
    input_option,
    out,
    output_option,
    param_options,
    print_result,
    protocol_sets,
)
from softlab.params.record import RECORD

sim_app = typer.Typer(help="Simulated boards.", no_args_is_help=True)


def inspect(
    file: Annotated[Path, input_argument(help="A softlab file: a session (.h5, with estimates "
                                         "or not), a calibration (.h5) or a contact model "
                                         "(.skops).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the stable JSON summary.")] = False,
) -> None:
    """Summarize a softlab file: a session (rig, device, samples, the rate achieved, each
    channel's range, losses, completeness, estimates), a calibration or a contact model.

    The --json keys of a session are stable: format, rig, device, protocol, samples,
    duration_s, channels, lost, corrupt, complete, exit_status (and rate_hz, channel_ranges,
    estimates); a calibration's or a contact model's start with kind.
    """
    import zipfile

    from softlab.store import file_format, readable_path

    path = readable_path(file)
    if file_format(path) == "softlab-calibration":
        return _inspect_calibration(file, as_json)
    if zipfile.is_zipfile(path):
        return _inspect_contact_model(file, as_json)
    _inspect_session(file, as_json)


def _ranges(reader, group: str, names: list[str]) -> dict[str, list[float | None]]:
    """Each channel's [min, max] over the finite samples (None where none is finite), in
    blocks so a long recording is never read whole."""
    import numpy as np

    n = reader.stream_length(group)
    lo = dict.fromkeys(names, np.inf)
    hi = dict.fromkeys(names, -np.inf)
    for start in range(0, n, 1 << 16):
        block = reader.stream(group, names, start, start + (1 << 16))
        for name in names:
            v = np.asarray(block[name], dtype=float)
            v = v[np.isfinite(v)]
            if v.size:
                lo[name] = min(lo[name], float(v.min()))
                hi[name] = max(hi[name], float(v.max()))
    return {k: [lo[k], hi[k]] if np.isfinite(lo[k]) else [None, None] for k in names}


def _estimates(reader) -> dict[str, dict]:
    """The estimates an ``estimate -o`` copy holds: per model, samples and flagged samples."""
    import numpy as np

    group = reader.file.get("estimates")
    if group is None:
        return {}
    out = {}
    for model in group:
        flags = group[model]["flags"][:] if "flags" in group[model] else np.zeros(0, int)
        out[model] = {"samples": int(flags.size), "flagged": int(np.count_nonzero(flags))}
    return out


#: How a person reads a stored unit: lengths in mm, angles in degrees (files stay SI).
SHOWN = {"m": ("mm", 1000.0), "rad": ("°", 57.29577951308232)}


def _shown(value: float | None, unit: str) -> str:
    if value is None:
        return "–"
    return f"{value * SHOWN.get(unit, (unit, 1.0))[1] + 0.0:.6g}"  # + 0.0: no "-0"


def _inspect_session(file: Path, as_json: bool) -> None:
    from rich.markup import escape

    from softlab.store import SessionReader

    with SessionReader(file) as reader:
        summary = reader.summary()
        events = reader.events()
        units = reader.units("samples")
        ranges = _ranges(reader, "samples", summary["channels"])
        truth_units = reader.units("truth") if summary["truth"] else {}
        ranges.update({f"truth/{k}": v for k, v in
                       _ranges(reader, "truth", summary["truth"]).items()})
        requested = (reader.json_attr("protocol_params", {}) or {}).get("rate_hz")
        estimates = _estimates(reader)
    n, span = summary["samples"], summary["duration_s"]
    rate = (n - 1) / span if n > 1 and span > 0 else None
    if as_json:
        print(json.dumps({**summary, "rate_hz": rate, "channel_ranges": ranges,
                          "estimates": estimates}, indent=2))
        return
    t = Table(title=str(file), show_header=False)
    t.add_column("field", style="bold", no_wrap=True)
    t.add_column("value", overflow="fold")
    status = summary["exit_status"] or "[yellow]incomplete (no stop record: crashed run?)[/yellow]"
    asked = f" (asked {requested:g} Hz)" if isinstance(requested, int | float) else ""
    achieved = "–" if rate is None else f"{rate:.2f} Hz{asked}"
    rows = [
        ("format", summary["format"]), ("rig", summary["rig"]), ("device", summary["device"]),
        ("board", f"{summary['board']} (firmware {summary['firmware']})"),
        ("protocol", summary["protocol"]), ("samples", f"{summary['samples']:,}"),
        ("duration", f"{summary['duration_s']:.3f} s"), ("rate achieved", achieved),
        ("channels", ", ".join(f"{c} ({units.get(c, '')})" for c in summary["channels"])),
        ("ground truth", ", ".join(summary["truth"]) or "none"),
        ("lost", str(summary["lost"])), ("corrupt", str(summary["corrupt"])),
    ]
    for k, v in rows:
        t.add_row(k, escape(str(v)))
    t.add_row("exit status", status)
    for k, v in (("stop reason", summary["stop_reason"] or ""),
                 ("created", summary["created_utc"]), ("events", str(len(events)))):
        t.add_row(k, escape(str(v)))
    for model, e in estimates.items():
        share = e["flagged"] / e["samples"] if e["samples"] else 0.0
        note = " [yellow](mostly flagged)[/yellow]" if share > 0.5 else ""
        t.add_row(f"estimates/{escape(model)}",
                  f"{e['samples']:,} samples, {e['flagged']:,} flagged{note}")
    out.print(t)
    c = Table(title="channels: range over the recording")
    for col, justify in (("channel", "left"), ("unit", "left"), ("min", "right"),
                         ("max", "right")):
        c.add_column(col, justify=justify, no_wrap=col == "channel")
    names = [(name, units.get(name, "")) for name in summary["channels"]]
    names += [(f"truth/{name}", truth_units.get(name, "")) for name in summary["truth"]]
    for name, u in names:
        lo, hi = ranges[name]
        c.add_row(escape(name), escape(SHOWN.get(u, (u, 1.0))[0]), _shown(lo, u), _shown(hi, u))
    out.print(c)


def _inspect_calibration(file: Path, as_json: bool) -> None:
    from rich.markup import escape

    from softlab.formats.calibration import load_calibration

    cal = load_calibration(file)
    sensors = [{"sensor": s.sensor, "kind": s.kind, "reference": s.reference,
                "range": s.range, "quality": s.quality} for s in cal.sensors]
    if as_json:
        from softlab.formats.json_values import json_safe

        print(json.dumps(json_safe({"kind": "calibration", "rig": cal.rig, "protocol": cal.protocol,
                                 "created_utc": cal.created_utc, "sensors": sensors}), indent=2))
        return
    out.print(f"{escape(str(file))}: a calibration file (softlab calibrate) — "
              f"{escape(cal.describe())}", soft_wrap=True, highlight=False)
    t = Table(title="sensors (use it as --calibration FILE)")
    for col in ("sensor", "kind", "R²", "fit RMSE mm", "R range Ω", "length range mm",
                "reference"):
        t.add_column(col, no_wrap=col == "sensor")
    for s in cal.sensors:
        rr = s.range.get("resistance_ohm") or [None, None]
        lr = s.range.get("length_m") or [None, None]
        r2 = s.quality.get("r2")
        rmse = s.quality.get("residual_rmse_m")
        t.add_row(escape(s.sensor), s.kind, "–" if r2 is None else f"{r2:.5f}",
                  "–" if rmse is None else f"{rmse * 1000:.3f}",
                  "–" if rr[0] is None else f"{rr[0]:.5g} – {rr[1]:.5g}",
                  "–" if lr[0] is None else f"{lr[0] * 1000:.2f} – {lr[1] * 1000:.2f}",
                  escape(s.reference or "–"))
    out.print(t)


def _inspect_contact_model(file: Path, as_json: bool) -> None:
    from rich.markup import escape

    from softlab.formats.contact_model import load_model

    model = load_model(file)
    ev = model.get("evaluation", {})
    info = {"kind": "contact-model", "classifier": model.get("classifier"),
            "rig": model.get("rig"), "features": model.get("features"),
            "labels": model.get("labels"), "created_utc": model.get("created_utc"),
            "grouped_accuracy": ev.get("grouped_accuracy"),
            "random_split_accuracy": ev.get("random_split_accuracy"),
            "trials": (model.get("provenance") or {}).get("trials"),
            "samples": (model.get("provenance") or {}).get("samples")}
    if as_json:
        from softlab.formats.json_values import json_safe

        print(json.dumps(json_safe(info), indent=2))
        return
    t = Table(title=f"{escape(str(file))}: a contact model (softlab train-contact; use it as "
                    "detect-contact --model FILE)", show_header=False)
    t.add_column("field", style="bold", no_wrap=True)
    t.add_column("value", overflow="fold")
    for key, value in info.items():
        if key == "kind":
            continue
        if isinstance(value, list):
            value = ", ".join(map(str, value))
        elif isinstance(value, float):
            value = f"{value * 100:.1f} %" if "accuracy" in key else f"{value:g}"
        t.add_row(key.replace("_", " "), escape(str(value)))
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


@param_options(RECORD)
def record(
    output: Annotated[Path, output_option("--output", "-o", help="Session file to write (.h5).")],
    device: DeviceOpt = "sim://sperling-arm",
    rig: RigOpt = None,
    tracker: TrackerOpt = None,
    sets: SetOption = None,
    force: Annotated[bool, typer.Option(
        "--force/--no-force", help="Overwrite an existing output.")] = False,
    no_wire: Annotated[bool, typer.Option("--no-wire",
                                          help="Do not keep the raw wire traffic.")] = False,
    as_json: Annotated[bool, typer.Option("--json",
                                          help="Print the file's summary as JSON.")] = False,
    calibration: Annotated[Path | None, input_option(
        "--calibration", help="A calibration (softlab calibrate): also store calibrated "
        "lengths.")] = None,
    named: dict[str, Any] | None = None,
) -> None:
    """Stream a rig's channels into a session file, with a live display.

    Ctrl-C stops cleanly and keeps every sample (twice aborts at once, still closing the file).
    Without --duration (or --set duration_s) a replay:// device plays to the end of its file.

    Example: softlab record --device sim://sperling-arm --duration 60 --rate 200 -o run1.h5
    """
    from softlab.device import open_device
    from softlab.paths import check_output
    from softlab.protocols import record as rec

    given = {**protocol_sets(sets), **(named or {})}
    values = rec.parameters(given)
    duration = values["duration_s"]
    if "duration_s" not in given:  # a replay plays to the end of its file, else 10 s
        duration = replay_duration(device) or duration
    rate = values["rate_hz"]
    rec.check_parameters(duration, rate)
    check_output(output, force)
    cal = None
    if calibration is not None:
        from softlab.formats.calibration import load_calibration

        cal = load_calibration(calibration)
    # The store (h5py) is imported while the board boots: a board that resets on opening
    # takes its boot delay anyway (the simulated one 0.5 s, an Arduino's bootloader ~1-2 s).
    with open_device(device, rig, wire_log=not no_wire, tracker=tracker,
                     while_booting=_import_store) as dev:
        display = LiveDisplay(err, duration, f"recording {dev.rig.name}",
                              channels=dev.info.channels)
        with display:
            result = rec.record(dev, output, duration, rate, force=force, wire=not no_wire,
                                subscribers=[display], calibration=cal)
    print_result(result, output)
    if as_json:
        from softlab.store import SessionReader

        with SessionReader(output) as reader:
            print(json.dumps(reader.summary(), indent=2))
    finish_run(result)


def _import_store() -> None:
    import softlab.store  # noqa: F401


#: The demo's steps that depend on nothing before them (the contact campaign, its training and
#: detections: the squishy rig): with two cores or more they run in a second process started at
#: the beginning, their output shown when their turn comes.
INDEPENDENT_STEPS = ("contact",)
#: How long a stopped step process may take to close its files before it is killed (s): less
#: than the demo's own stop may take before its watchdog repeats the signal (signals.FINISH_S),
#: so a step process slow to stop (a loaded machine) is killed, its unfinished file left
#: readable as NAME.part, and the demo still ends in one line.
STEP_STOP_S = 3.5


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _step_name(module) -> str:
    return module.__name__.rsplit(".", 1)[-1]


class _StepProcess:
    """``softlab demo --steps NAMES`` in a child process: its output kept in files until
    :meth:`finish` shows it; :meth:`stop` (any exit of the demo before that) ends it."""

    def __init__(self, names: tuple[str, ...], output_dir: Path, clock: str):
        import subprocess
        import sys
        import tempfile

        self.names = names
        self.out = tempfile.TemporaryFile()  # noqa: SIM115 (closed in stop())
        self.err = tempfile.TemporaryFile()  # noqa: SIM115
        env = {**os.environ, "PYTHONIOENCODING": "utf-8", "COLUMNS": str(err.width)}
        if err.is_terminal:
            env["FORCE_COLOR"] = "1"  # the same styles and table widths as the demo's console
        # stdin: a pipe only this process holds: the child stops when it closes (this process
        # ended in any way, SIGKILL included), so no step process outlives the demo.
        try:
            self.child = subprocess.Popen(
                [sys.executable, "-m", "softlab.cli", "demo", "--output-dir", str(output_dir),
                 "--clock", clock, "--force", "--steps", ",".join(names)],
                stdin=subprocess.PIPE, stdout=self.out, stderr=self.err, env=env)
        except OSError:
            self.out.close()
            self.err.close()
            raise

    def finish(self) -> int:
        """Wait for the child, show its output; its exit status. A child stopped by a stop
        signal (Ctrl-C reaches the whole process group) stops the demo: KeyboardInterrupt, its
        own "interrupted" line left for the demo's; one killed otherwise is a SoftlabError."""
        import sys

        from softlab import signals
        from softlab.errors import SoftlabError

        code = self.child.wait()
        stopped = code in {128 + int(s) for s in signals.STOP_SIGNALS} | {
            -int(s) for s in signals.STOP_SIGNALS}
        for stream, file in ((sys.stdout, self.out), (sys.stderr, self.err)):
            file.seek(0)
            text = file.read().decode("utf-8", errors="replace")
            if stopped and stream is sys.stderr:
                text = "".join(line for line in text.splitlines(keepends=True)
                               if not line.startswith("softlab: interrupted ("))
            if text:
                stream.write(text)
                stream.flush()
        if stopped:
            raise KeyboardInterrupt
        if code < 0:
            raise SoftlabError(f"the demo's {', '.join(self.names)} step process ended by "
                               f"{signals.name(-code)}")
        return code

    def stop(self) -> None:
        import signal
        import subprocess
        import time

        from softlab import signals

        end = time.monotonic() + STEP_STOP_S
        try:
            if signals.last_signal() == signal.SIGINT:
                # Ctrl-C at a terminal reached the child too (one process group): let it stop
                # on that, not on a second signal landing in its cleanup
                self.child.wait(STEP_STOP_S / 2)
        except subprocess.TimeoutExpired:
            pass
        if self.child.poll() is None:
            self.child.terminate()  # SIGTERM: the child's files close as interrupted
            try:
                self.child.wait(max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.child.kill()
                self.child.wait()
        with contextlib.suppress(OSError):
            self.child.stdin.close()
        self.out.close()
        self.err.close()


def _stop_with_parent() -> None:
    """In a step process: stop (as SIGTERM does) when the demo's end of stdin, a pipe, closes."""
    import signal
    import stat
    import threading

    try:
        if not stat.S_ISFIFO(os.fstat(0).st_mode):
            return  # run by hand (a terminal, /dev/null): no demo to outlive
    except OSError:
        return

    def watch() -> None:
        with contextlib.suppress(OSError):
            while os.read(0, 4096):  # the raw descriptor: sys.stdin's lock would hold up exit
                pass
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, daemon=True, name="softlab-demo-parent").start()


def _buffered_console():
    """A console like the demo's whose output waits in memory (``.file.getvalue()``)."""
    import io

    from softlab.commands.ui import _Console

    return _Console(file=io.StringIO(), width=err.width, force_terminal=err.is_terminal,
                    color_system=err.color_system, no_color=err.no_color, emoji=False)


def demo(
    output_dir: Annotated[Path, typer.Option("--output-dir", help="Where the demo's files go.")]
    = Path("demo-output"),
    duration: Annotated[float, typer.Option("--duration", help="Recording length, s.")] = 10.0,
    clock: Annotated[str, typer.Option("--clock", help="real or virtual time.")] = "real",
    force: Annotated[bool, typer.Option(
        "--force/--no-force", help="Overwrite the files of an earlier demo in --output-dir.")]
    = False,
    steps: Annotated[str | None, typer.Option(
        "--steps", hidden=True, help="Only these areas' steps, without the recording (the "
        "demo's own second process).")] = None,
) -> None:
    """The main job on the simulated rigs, end to end: record, calibrate, estimate, move, control.

    Records the simulated tendon arm, then runs each area's demo step in turn.
    """
    from softlab.commands import DemoContext, available_modules
    from softlab.protocols import record as rec

    if clock not in ("real", "virtual"):
        raise typer.BadParameter("must be 'real' or 'virtual'", param_hint="--clock")
    from softlab.store import check_output_dir

    if steps is not None:  # the second process of a demo: its independent steps alone
        _stop_with_parent()
        names = steps.split(",")
        ctx = DemoContext(output_dir=output_dir, clock=clock, console=err)
        for module in available_modules():
            if _step_name(module) in names and hasattr(module, "demo_step"):
                module.demo_step(ctx)
        return
    rec.check_parameters(duration, 100.0)  # before anything is made: a bad option writes nothing
    check_output_dir(output_dir, force).mkdir(parents=True, exist_ok=True)
    modules = [m for m in available_modules() if hasattr(m, "demo_step")]
    apart = tuple(n for n in INDEPENDENT_STEPS if n in map(_step_name, modules))
    # One core: the steps in turn, in this process (a second one would only add its start-up);
    # so too where no process can be started (out of processes or memory).
    child = None
    if apart and _cores() >= 2:
        with contextlib.suppress(OSError):
            child = _StepProcess(apart, output_dir, clock)
    try:
        _demo_steps(output_dir, duration, clock, modules, child)
    finally:
        if child is not None:
            child.stop()


def _demo_steps(output_dir, duration, clock, modules, child) -> None:
    """The recording and each area's step in turn; with ``child``, its steps' output shown at
    their turn, the steps after them run meanwhile with their output held until then."""
    from softlab.commands import DemoContext
    from softlab.device import open_device
    from softlab.protocols import record as rec

    path = output_dir / "record.h5"
    url = f"sim://sperling-arm?seed=1&clock={clock}"
    err.print(f"[bold]softlab demo[/bold]: {duration:g} s from {url} at 100 Hz, pulling and "
              f"releasing each tendon in turn → {path}")
    with open_device(url) as dev:
        with LiveDisplay(err, duration, "recording sperling-arm",
                         channels=dev.info.channels) as display:
            result = rec.record_exercise(dev, path, duration, 100.0, force=True,
                                         subscribers=[display])
    print_result(result, path)
    finish_run(result)
    inspect(path, as_json=False)
    ctx = DemoContext(output_dir=output_dir, clock=clock, console=err, files={"record": path})
    names = [_step_name(m) for m in modules]
    turn = min((names.index(n) for n in INDEPENDENT_STEPS if n in names), default=len(names))
    for module in modules[:turn] if child is not None else modules:
        if child is None or _step_name(module) not in INDEPENDENT_STEPS:
            module.demo_step(ctx)
    if child is None:
        return
    held = _buffered_console()  # the steps after the child's: run now, shown after its output
    later = DemoContext(output_dir=output_dir, clock=clock, console=held, files=ctx.files)
    failure = None
    try:
        for module in modules[turn:]:
            if _step_name(module) not in INDEPENDENT_STEPS:
                module.demo_step(later)
    except Exception as exc:  # noqa: BLE001 (raised again below, after the child's output)
        failure = exc
    code = child.finish()
    if code != 0:
        raise typer.Exit(code)  # the child said why, in one line
    err.file.write(held.file.getvalue())
    err.file.flush()
    if failure is not None:
        raise failure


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


@sim_app.command("tracker")
def sim_tracker(
    rig: Annotated[str, typer.Argument(help="Simulated rig, e.g. sperling-arm.")],
    port: Annotated[int, typer.Option("--port", help="UDP command port on 127.0.0.1 (0: any "
                                      "free port).")] = 1510,
    rate: Annotated[float, typer.Option("--rate", help="Frame rate, Hz.")] = 100.0,
    seed: Annotated[int, typer.Option("--seed", help="The twin's seed.")] = 0,
    duration: Annotated[float | None, typer.Option(
        "--duration", help="Stop after this many seconds (default: until Ctrl-C).")] = None,
) -> None:
    """Serve a simulated rig's tracker over NatNet 3.1 (Motive's unicast mode), loopback only.

    The twin moves by itself (each actuator pulls and releases in turn); its tracked bodies
    (the rig's [[truth]] bodies: the sperling arm's `tip`, positions in metres) go out as
    rigid bodies. Prints the tracker URL; record beside it with
    softlab record --device avr://sperling-arm --tracker natnet://127.0.0.1:1510 -o run.h5
    """
    from softlab.errors import BadInput
    from softlab.params import Param, check
    from softlab.rigs import load_rig
    from softlab.trackers.natnet import NatNetServer
    from softlab.trackers.sim import SIM_TRACKER_OPTIONS, twin_motion

    check(port, Param(int, 1510, min=0, max=65535), "--port")
    check(rate, SIM_TRACKER_OPTIONS["rate"], "--rate")
    check(seed, SIM_TRACKER_OPTIONS["seed"], "--seed")
    if duration is not None:
        check(duration, Param(float, None, unit="s", min=0, min_open=True, max=1e7),
              "--duration")
    the_rig = load_rig(rig)
    if the_rig.simulator is None:
        raise BadInput(f"rig '{rig}' has no simulator")
    bodies, source = twin_motion(the_rig, seed=seed)
    server = NatNetServer(bodies, {}, source, rate_hz=rate, port=port)
    print(server.url, flush=True)
    try:
        server.serve(duration)
    except KeyboardInterrupt:
        pass


def register(app: typer.Typer) -> None:
    app.add_typer(sim_app, name="sim")
    app.command()(inspect)
    app.command()(record)
    app.command()(demo)
