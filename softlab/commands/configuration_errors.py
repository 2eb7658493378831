"""``softlab configuration-errors``: Sorensen & Killpack's errors per configuration, Fig. 6.

Thin: parse, call :mod:`softlab.numerics.configurations`, print a table (mm) or JSON (SI).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from softlab.commands.ui import (
    JobsOpt,
    SchedulerOpt,
    Table,
    input_argument,
    input_option,
    output_option,
)


def _mm(value) -> str:
    return "—" if value is None else f"{value * 1e3:.2f}"


def report_json(path: Path, models: list[str], calibration: Path | None = None,
                report=None) -> dict:
    """One file's per-configuration errors as JSON (SI); also a worker's task for many files."""
    from softlab.formats.json_values import json_safe
    from softlab.numerics.metrics import per_configuration_errors
    from softlab.protocols.estimate import configuration_errors

    if report is None:
        report = configuration_errors(path, models, calibration=calibration)
    return json_safe({
        "input": str(path), "configurations": report.configurations,
        "point_names": report.point_names,
        "models": [{**m.summary(),
                    "point_median_m": per_configuration_errors(m.point).median,
                    "curve_median_m": per_configuration_errors(m.curve).median}
                   for m in report.models]})


SUMMARY_KEYS = ("point_average_median_m", "curve_average_median_m", "point_min_median_m",
                "curve_min_median_m", "point_mean_m", "curve_mean_m")
SUMMARY_HEADS = ("avg median\npoint", "avg median\ncurve", "min median\npoint",
                 "min median\ncurve", "mean\npoint", "mean\ncurve")


def _many(files, models, plot, calibration, jobs, scheduler, as_json) -> None:
    """Several files (or a cluster): in parallel, one progress bar, one table of every model."""
    from rich.markup import escape

    from softlab.commands import batch
    from softlab.commands.ui import err, out
    from softlab.errors import BadInput

    if plot is not None:
        raise BadInput("--plot takes one input file; plot the files one by one")
    results = batch.run_with_progress("configuration-errors", files, report_json, jobs=jobs,
                                      scheduler=scheduler, models=models,
                                      calibration=calibration)
    if as_json:
        print(json.dumps([r.value if r.value is not None else
                          {"input": str(r.path), "error": r.error} for r in results], indent=2))
    else:
        t = Table(title=f"{len(files)} files: window-averaged estimates (mm)")
        t.add_column("file", no_wrap=True)
        t.add_column("configurations", justify="right")
        t.add_column("model", style="bold")
        for head in SUMMARY_HEADS:
            t.add_column(head, justify="right")
        for r in results:
            if r.value is None:
                t.add_row(escape(r.path.name), "", "[red]error[/red]", *[""] * 6)
                continue
            for m in r.value["models"]:
                t.add_row(escape(r.path.name), str(r.value["configurations"]), m["model"],
                          *(_mm(m.get(k)) for k in SUMMARY_KEYS))
        out.print(t)
    batch.report_errors(results, err)


def register(app: typer.Typer) -> None:
    """Add ``configuration-errors`` to the softlab CLI."""

    @app.command("configuration-errors")
    def configuration_errors_command(
        files: Annotated[list[Path], input_argument(
            help="Configurations sessions (softlab record-protocol), with ground truth; "
            "several run in parallel (--jobs) with one table.", show_default=False)],
        model: Annotated[str, typer.Option(
            "--model", "-m", help="Comma-separated models (default cc,lvpcc).")] = "cc,lvpcc",
        plot: Annotated[Path | None, output_option(
            "--plot", help="Fig. 6 box plots (PNG): per configuration, both metrics.")] = None,
        shown: Annotated[int, typer.Option(
            "--shown", help="Configurations in the figure (Sorensen & Killpack show 28 of "
            "56).")] = 28,
        calibration: Annotated[Path | None, input_option(
            "--calibration", help="A calibration file for resistive sensors.")] = None,
        force: Annotated[bool, typer.Option(
            "--force/--no-force", help="Overwrite the plot.")] = False,
        as_json: Annotated[bool, typer.Option("--json", help="Print SI values as JSON.")]
        = False,
        jobs: JobsOpt = None,
        scheduler: SchedulerOpt = None,
    ) -> None:
        """Sorensen & Killpack per configuration: point-to-point and marker-to-curve errors, Fig. 6.

        Both from window-averaged estimates; prints Sorensen & Killpack's average and minimum
        median error.

        Example: softlab configuration-errors lvpcc-56.h5 --plot fig6.png
        """
        from softlab.commands.ui import err, out
        from softlab.errors import BadInput
        from softlab.plots.estimates import boxplots
        from softlab.protocols.estimate import configuration_errors
        from softlab.store import check_output

        models = [m.strip() for m in model.split(",") if m.strip()]
        if not models:
            raise BadInput("--model names no model")
        if shown < 1:
            raise BadInput(f"--shown must be at least 1, got {shown}")
        if len(files) > 1 or scheduler is not None:
            _many(files, models, plot, calibration, jobs, scheduler, as_json)
            return
        file = files[0]
        if plot is not None:
            check_output(plot, force)
        report = configuration_errors(file, models, calibration=calibration)
        if plot is not None:
            err.print(f"plot: {boxplots(report, plot, shown=shown, force=force)}", markup=False)
        if as_json:
            print(json.dumps(report_json(file, models, report=report), indent=2))
            return
        t = Table(title=f"{file.name}: {report.configurations} configurations, "
                        "window-averaged estimates (mm)")
        t.add_column("model", style="bold")
        for head in SUMMARY_HEADS:
            t.add_column(head, justify="right")
        for m in report.models:
            s = m.summary()
            t.add_row(m.model, *(_mm(s[k]) for k in SUMMARY_KEYS))
        t.caption = ("average median: the mean over configurations of the median over markers "
                     "(Sorensen & Killpack: CC 16.61, LVPCC 2.35 mm, marker to centre line)")
        out.print(t)
        for m in report.models:
            out.print(f"  {m.model}: centre line = {m.curve_source}", highlight=False)
