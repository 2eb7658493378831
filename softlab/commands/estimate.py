"""CLI of shape estimation: ``softlab estimate`` and ``softlab record-protocol``.

``softlab estimate IN.h5 --model cc|lvpcc|poly|discs|continuous|all [-o OUT.h5] [--plot DIR]
[--json] [--calibration CAL.h5]`` and ``softlab record-protocol protocols/lvpcc-56.toml -o
run.h5`` (a configurations protocol: Sorensen & Killpack's 56 held configurations). The demo
step estimates the demo's recording and prints the leaderboard.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from softlab.commands.ui import (
    JobsOpt,
    SchedulerOpt,
    SetOption,
    StrictOpt,
    Table,
    TrackerOpt,
    input_argument,
    input_option,
    output_option,
    param_options,
    protocol_sets,
)
from softlab.params.configurations import CONFIGURATIONS

MM = 1e3


def _mm(value, digits=2) -> str:
    return "–" if value is None else f"{value * MM:.{digits}f}"


def _pct(value) -> str:
    return "–" if value is None else f"{value:.1f}"


def _axes(values: dict | None, fmt, axes) -> str:
    if not values:
        return "–"
    return " ".join(fmt(values.get(k)) for k in axes)


def _flags(counts: dict) -> str:
    return ", ".join(f"{k} {v:,}" for k, v in counts.items() if k != "nominal" and v)


#: What to do about a model's most common flag, in the warning of a mostly flagged result.
FLAG_ADVICE = {
    "out_of_range": "the sensors read outside the calibrated range: calibrate over the range "
                    "this recording uses (e.g. a calibration that includes the resting arm)",
    "slack": "a tendon was slack: record with the tendons taut",
    "length_range": "the lengths left the model's range: calibrate over the range used",
    "angle_range": "the angles left the model's range",
}


def flagged_warnings(report, most: float | None = None) -> list[str]:
    """One line per model whose result rests mostly (over ``most``, by default
    :data:`~softlab.commands.ui.FLAGGED_MOST`) on flagged samples: the share, the flags, what to
    do. Also in ``--json`` as ``warnings``."""
    from softlab.commands.ui import FLAGGED_MOST

    most = FLAGGED_MOST if most is None else most
    lines = []
    for r in report.results:
        if r.skipped is not None or not r.metrics.get("samples"):
            continue
        n = r.metrics["samples"]
        counts = r.metrics["flags"]
        flagged = n - counts.get("nominal", n)
        if flagged <= most * n:
            continue
        named = {k: v for k, v in counts.items() if k != "nominal" and v}
        top = max(named, key=named.get) if named else None
        advice = FLAG_ADVICE.get(top, f"see the '{top}' flag in docs/estimate.md")
        lines.append(f"{r.model}: {flagged:,} of {n:,} samples ({100.0 * flagged / n:.0f} %) "
                     f"are flagged ({_flags(counts)}); its errors are not a sound result: "
                     f"{advice}")
    return lines


def leaderboard(report) -> Table:
    """The models' metrics as a rich table, best mean marker error first (mm for people)."""
    from softlab.formats.json_values import json_safe

    rows = [json_safe(r.metrics) for r in report.results if r.skipped is None]
    rows.sort(key=lambda m: (m["marker_error_mean_m"] is None, m["marker_error_mean_m"] or 0.0))
    many = len(rows) > 1
    axes = "xy" if report.planar else "xyz"
    title = (f"{report.input.name} · {report.rig} · {report.samples:,} samples"
             f"{f' · {report.configurations} configurations' if report.configurations else ''}"
             " · errors in mm")
    table = Table(title=title)
    if many:
        table.add_column("#", justify="right")
    table.add_column("model", style="bold", no_wrap=True)
    table.add_column("mean", justify="right")
    table.add_column("median", justify="right")
    if report.configurations:
        table.add_column("config\nmedian", justify="right")
    table.add_column(f"tip RMSE\n{' '.join(axes)}", justify="right", no_wrap=True)
    table.add_column(f"NRMSE %\n{' '.join(axes)}", justify="right", no_wrap=True)
    table.add_column("flagged", justify="right")
    for i, m in enumerate(rows, 1):
        cells = [str(i)] if many else []
        cells += [m["model"], _mm(m["marker_error_mean_m"]), _mm(m["marker_error_median_m"])]
        if report.configurations:
            conf = m.get("configurations") or {}
            cells.append(_mm(conf.get("config_median_mean_m")))
        flagged = m["samples"] - m["flags"].get("nominal", m["samples"])
        cells += [_axes(m["tip_rmse_m"], _mm, axes), _axes(m["tip_nrmse_percent"], _pct, axes),
                  f"{flagged:,}"]
        table.add_row(*cells)
    if report.configurations:
        table.caption = ("mean, median: every marker of every held sample; config median: seed "
                         "000's mean over configurations of the median marker error of "
                         "window-averaged estimates")
    return table


def _print_report(report, console) -> None:
    if report.has_truth:
        console.print(leaderboard(report))
    else:
        console.print(f"{report.input}: no ground truth in this recording, estimates only "
                      f"({report.samples:,} samples)")
    for r in report.results:
        if r.skipped is None:
            flags = _flags(r.metrics["flags"])
            source = r.metrics.get("source") or "its sensors"
            console.print(f"  {r.model}: from {source}{f'; flags: {flags}' if flags else ''}",
                          soft_wrap=True, highlight=False)
    for r in report.results:
        if r.skipped is not None:
            console.print(f"  [dim]{r.model}: skipped — {r.skipped}[/dim]", soft_wrap=True,
                          highlight=False)
    if report.length_rmse_m:
        text = ", ".join(f"{k} {v * MM:.2f} mm" for k, v in report.length_rmse_m.items())
        console.print(f"  calibrated sensor lengths, RMSE vs truth: {text}", highlight=False)
    if report.output is not None:
        console.print(f"estimates written to {report.output}", highlight=False, markup=False)
    for p in report.plots:
        console.print(f"plot: {p}", highlight=False, markup=False)
    from softlab.commands.ui import warn

    for line in flagged_warnings(report):
        warn(console, line)


def estimate_file(path: Path, model: str = "all", calibration: Path | None = None,
                  output_filter_hz: float | None = None) -> dict:
    """One file of ``softlab estimate A.h5 B.h5 ...`` (in a worker): its report as JSON."""
    from softlab.protocols.estimate import estimate_session

    report = estimate_session(path, model, calibration=calibration,
                              output_filter_hz=output_filter_hz)
    return report.to_json()


def summary_table(results) -> Table:
    """One row per file: its samples and each model's mean marker error (mm), or its error."""
    from rich.markup import escape

    models: list[str] = []
    for r in results:
        for m in (r.value or {}).get("models", []):
            if m["model"] not in models:
                models.append(m["model"])
    table = Table(title=f"{len(results)} files · mean marker error in mm")
    table.add_column("file", no_wrap=True)
    table.add_column("rig")
    table.add_column("samples", justify="right")
    for name in models:
        table.add_column(name, justify="right")
    table.add_column("best")
    table.add_column("s", justify="right")
    for r in results:
        if r.value is None:
            table.add_row(escape(r.path.name), "", "", *[""] * len(models), "[red]error[/red]",
                          f"{r.seconds:.1f}")
            continue
        means = {m["model"]: m.get("marker_error_mean_m") for m in r.value["models"]}
        scored = {k: v for k, v in means.items() if v is not None}
        best = min(scored, key=scored.get) if scored else "–"
        table.add_row(escape(r.path.name), escape(r.value["rig"]), f"{r.value['samples']:,}",
                      *(_mm(means.get(name)) for name in models), best, f"{r.seconds:.1f}")
    return table


def _estimate_many(files, model, output, plot, calibration, output_filter_hz, jobs, scheduler,
                   as_json) -> None:
    """Several files (or a cluster): every file in parallel, one progress bar, one table."""
    from softlab.commands import batch
    from softlab.commands.ui import err, out
    from softlab.errors import BadInput

    if output is not None or plot is not None:
        raise BadInput("--output and --plot take one input file; estimate the files one by one "
                       "to write their outputs or figures")
    results = batch.run_with_progress("estimate", files, estimate_file, jobs=jobs,
                                      scheduler=scheduler, model=model,
                                      calibration=calibration,
                                      output_filter_hz=output_filter_hz)
    if as_json:
        print(json.dumps([r.value if r.value is not None else
                          {"input": str(r.path), "error": r.error} for r in results], indent=2))
    else:
        out.print(summary_table(results))
    batch.report_errors(results, err)


def register(app: typer.Typer) -> None:
    @app.command()
    def estimate(
        files: Annotated[list[Path], input_argument(
            help="Session files (.h5) to estimate from; several run in parallel (--jobs) "
            "with one summary table.", show_default=False)],
        model: Annotated[str, typer.Option(
            "--model", "-m", help="cc, lvpcc, poly, discs, continuous, or all (every model "
            "that applies to the rig, as a leaderboard).")] = "all",
        output: Annotated[Path | None, output_option(
            "--output", "-o", help="Write a copy of the input with the estimates added "
            "(estimates/<model>/...). The input is never modified.")] = None,
        force: Annotated[bool, typer.Option("--force/--no-force",
                                            help="Overwrite an existing output.")] = False,
        plot: Annotated[Path | None, output_option(
            "--plot", help="Folder for PNG figures: overlays, error per marker, "
            "histogram.")] = None,
        as_json: Annotated[bool, typer.Option("--json",
                                              help="Print the metrics as JSON.")] = False,
        calibration: Annotated[Path | None, input_option(
            "--calibration", help="A calibration file (softlab calibrate) that turns resistive "
            "sensors into lengths.")] = None,
        output_filter_hz: Annotated[float | None, typer.Option(
            "--output-filter-hz", help="Low-pass the estimates at this cut-off, Hz (Maselli "
            "et al.: 0.5, a 50th-order zero-phase FIR).")] = None,
        jobs: JobsOpt = None,
        scheduler: SchedulerOpt = None,
        strict: StrictOpt = False,
    ) -> None:
        """Estimate the robot's shape in every sample and compare it with the ground truth.

        Prints the papers' metrics (in mm): mean, median and 95th-percentile error of the
        tracked markers, Sorensen & Killpack's per-configuration median, tip RMSE per axis and
        Maselli et al.'s normalized RMSE. --json prints them in SI units for scripts.

        Example: softlab estimate run.h5 --model all --plot figures/ -o run-estimated.h5;
        softlab estimate day1/*.h5 --jobs 4
        """
        from softlab.commands.ui import err, finish_unsound, out, warn

        if len(files) > 1 or scheduler is not None:
            _estimate_many(files, model, output, plot, calibration, output_filter_hz, jobs,
                           scheduler, as_json)
            return
        from softlab.protocols.estimate import estimate_session

        report = estimate_session(files[0], model, output=output, force=force,
                                  calibration=calibration, plot_dir=plot,
                                  output_filter_hz=output_filter_hz)
        warnings = flagged_warnings(report)
        if as_json:
            print(json.dumps({**report.to_json(), "warnings": warnings}, indent=2))
            for line in warnings:
                warn(err, line)
        else:
            _print_report(report, out)
        finish_unsound(warnings, strict)

    @app.command("record-protocol")
    @param_options(CONFIGURATIONS, {"device": ("--device", "-d")})
    def record_protocol(
        protocol: Annotated[Path, input_argument(
            help="A configurations protocol: a file or a built-in name (lvpcc-56).")],
        output: Annotated[Path | None, output_option(
            "--output", "-o", help="Session file to write (.h5).")] = None,
        tracker: TrackerOpt = None,
        sets: SetOption = None,
        force: Annotated[bool, typer.Option("--force/--no-force",
                                            help="Overwrite an existing output.")] = False,
        no_wire: Annotated[bool, typer.Option("--no-wire",
                                              help="Do not keep the raw wire traffic.")] = False,
        dry_run: Annotated[bool, typer.Option(
            "--dry-run", help="Check the plan against the rig's limits and print it; move "
            "nothing.")] = False,
        as_json: Annotated[bool, typer.Option("--json",
                                              help="Print the file's summary as JSON.")] = False,
        named: dict[str, Any] | None = None,
    ) -> None:
        """Hold the rig in a series of configurations and record each (Sorensen & Killpack's
        experiment).

        Every command of the whole plan is checked against the rig's limits before anything
        moves; Ctrl-C stops cleanly, releasing the loads and keeping every sample.

        Example: softlab record-protocol lvpcc-56 -o lvpcc-56.h5
        """
        from softlab.commands.ui import LiveDisplay, err, finish_run, out, print_result
        from softlab.device import open_device
        from softlab.errors import BadInput
        from softlab.protocols import configurations as conf
        from softlab.rigs import load_rig
        from softlab.store import SessionReader, check_output

        spec = conf.load_spec(protocol, {**protocol_sets(sets), **(named or {})})
        if dry_run:
            steps = conf.prepare(spec, load_rig(spec.rig))
            rig = load_rig(spec.rig)
            efforts = conf.draw_efforts(spec, rig)
            table = Table(title=f"{spec.name}: {spec.configurations} configurations, "
                                f"{spec.duration_s:g} s, {len(steps)} steps (limits checked)")
            table.add_column("configuration", justify="right")
            for a in rig.actuators:
                table.add_column(f"{a.name} effort", justify="right")
            for k, row in enumerate(efforts):
                table.add_row(str(k), *(f"{v:.4f}" for v in row))
            out.print(table)
            return
        if output is None:
            raise BadInput("record-protocol needs --output FILE.h5 (or --dry-run)")
        check_output(output, force)
        url = spec.device  # --device, else the file's
        if not url:
            raise BadInput(f"protocol '{spec.name}' names no device: pass --device")
        with open_device(url, tracker=tracker) as dev:
            conf.prepare(spec, dev.rig)  # refuse before the file exists
            with LiveDisplay(err, spec.duration_s, f"{spec.name} on {dev.rig.name}") as display:
                result = conf.run(dev, spec, output, force=force, wire=not no_wire,
                                  subscribers=[display])
        print_result(result, output)
        if as_json:
            with SessionReader(output) as reader:
                print(json.dumps(reader.summary(), indent=2))
        finish_run(result)


def demo_step(ctx) -> None:
    """Estimate the demo's recording with every model that applies and print the leaderboard;
    then the same on the shipped recording of the loaded LVPCC joint, where the models differ."""
    from softlab.protocols.estimate import estimate_session
    from softlab.rigs import DATA_DIR

    path = ctx.files.get("record")
    if path is not None:
        ctx.console.print(f"[bold]softlab demo[/bold]: estimate {path} --model all")
        report = estimate_session(path, "all", calibration=ctx.files.get("calibration"))
        _print_report(report, ctx.console)
    joint = DATA_DIR / "replays" / "lvpcc-joint-configs.h5"
    if joint.exists():
        ctx.console.print(f"[bold]softlab demo[/bold]: estimate {joint.name} --model all "
                          "(4 loaded configurations of the simulated LVPCC joint, Sorensen & "
                          "Killpack)")
        _print_report(estimate_session(joint, "all"), ctx.console)
