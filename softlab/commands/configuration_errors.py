"""``softlab configuration-errors``: Sorensen & Killpack's errors per configuration, Fig. 6.

Thin: parse, call :mod:`softlab.numerics.configurations`, print a table (mm) or JSON (SI).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table


def _mm(value) -> str:
    return "—" if value is None else f"{value * 1e3:.2f}"


def register(app: typer.Typer) -> None:
    """Add ``configuration-errors`` to the softlab CLI."""

    @app.command("configuration-errors")
    def configuration_errors_command(
        file: Annotated[Path, typer.Argument(help="A configurations session (softlab "
                                             "record-protocol), with ground truth.")],
        model: Annotated[str, typer.Option(
            "--model", "-m", help="Comma-separated models (default cc,lvpcc).")] = "cc,lvpcc",
        plot: Annotated[Path | None, typer.Option(
            "--plot", help="Fig. 6 box plots (PNG): per configuration, both metrics.")] = None,
        shown: Annotated[int, typer.Option(
            "--shown", help="Configurations in the figure (Sorensen & Killpack show 28 of "
            "56).")] = 28,
        calibration: Annotated[Path | None, typer.Option(
            "--calibration", help="A calibration file for resistive sensors.")] = None,
        force: Annotated[bool, typer.Option(
            "--force/--no-force", help="Overwrite the plot.")] = False,
        as_json: Annotated[bool, typer.Option("--json", help="Print SI values as JSON.")]
        = False,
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
        if plot is not None:
            check_output(plot, force)
        report = configuration_errors(file, models, calibration=calibration)
        if plot is not None:
            err.print(f"plot: {boxplots(report, plot, shown=shown, force=force)}")
        if as_json:
            from softlab.commands.motion import json_safe
            from softlab.numerics.metrics import per_configuration_errors

            print(json.dumps(json_safe({
                "input": str(file), "configurations": report.configurations,
                "point_names": report.point_names,
                "models": [{**m.summary(),
                            "point_median_m": per_configuration_errors(m.point).median,
                            "curve_median_m": per_configuration_errors(m.curve).median}
                           for m in report.models]}), indent=2))
            return
        t = Table(title=f"{file.name}: {report.configurations} configurations, "
                        "window-averaged estimates (mm)")
        t.add_column("model", style="bold")
        for head in ("avg median\npoint", "avg median\ncurve",
                     "min median\npoint", "min median\ncurve", "mean\npoint", "mean\ncurve"):
            t.add_column(head, justify="right")
        for m in report.models:
            s = m.summary()
            t.add_row(m.model, *(_mm(s[k]) for k in (
                "point_average_median_m", "curve_average_median_m", "point_min_median_m",
                "curve_min_median_m", "point_mean_m", "curve_mean_m")))
        t.caption = ("average median: the mean over configurations of the median over markers "
                     "(Sorensen & Killpack: CC 16.61, LVPCC 2.35 mm, marker to centre line)")
        out.print(t)
        for m in report.models:
            out.print(f"  {m.model}: centre line = {m.curve_source}", highlight=False)
