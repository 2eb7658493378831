"""``softlab tracking``: a move's tip from the tracker, the stretch sensors and the counters.

Thin: parse, call :mod:`softlab.protocols.tracking`, print RMSE (mm) or JSON (SI).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from softlab.commands.ui import Table, input_argument, input_option, output_option


def register(app: typer.Typer) -> None:
    """Add ``tracking`` to the softlab CLI."""

    @app.command()
    def tracking(
        file: Annotated[Path, input_argument(help="A move session (softlab move "
                                             "--trajectory circle).")],
        calibration: Annotated[Path, input_option(
            "--calibration", help="The stretch-sensor calibration (softlab calibrate).")],
        plot: Annotated[Path | None, output_option(
            "--plot", help="Folder for Figs. 6.4 and 6.5 (PNG).")] = None,
        force: Annotated[bool, typer.Option("--force", help="Overwrite the figures.")] = False,
        as_json: Annotated[bool, typer.Option("--json", help="Print SI values as JSON.")]
        = False,
    ) -> None:
        """A move's tip from the EM tracker, the stretch sensors and the counters (Figs 6.4-6.5).

        With each estimate's RMSE against the tracker over the trajectory (Sperling 2018).

        Example: softlab tracking circle.h5 --calibration ws.h5 --plot figs/
        """
        from softlab.commands.ui import err, out
        from softlab.plots.tracking import figures
        from softlab.protocols.tracking import tracking as run

        result = run(file, calibration)
        files = figures(result, plot, force=force) if plot is not None else []
        if as_json:
            print(json.dumps({**result.to_json(), "plots": [str(p) for p in files]}, indent=2))
            return
        t = Table(title=f"{file.name}: tip RMSE against the EM tracker over the trajectory "
                        f"({len(result.t):,} samples), mm")
        for col in ("from", "x", "y", "z", "total"):
            t.add_column(col, justify="right" if col != "from" else "left")
        for name, r in result.rmse().items():
            t.add_row(f"{name}", *(f"{r[k] * 1e3:.2f}" for k in ("x_m", "y_m", "z_m",
                                                                   "total_m")))
        out.print(t)
        if result.slack_fraction:
            out.print(f"a sensor is slack (shorter than its rest length) in "
                      f"{100 * result.slack_fraction:.0f} % of the samples: its resistance then "
                      "says nothing about its length", highlight=False)
        for p in files:
            err.print(f"plot: {p}", markup=False)
