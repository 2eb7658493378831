"""``softlab fit-photocells``: Squishy's eqs 7-10 constants from a recording with a tracker.

Thin: parse, call :func:`softlab.protocols.contact.fit_photocell_session`, print the constants
beside the rig's.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from softlab.commands.ui import Table, input_argument, output_option


def register(app: typer.Typer) -> None:
    """Add ``fit-photocells`` to the softlab CLI."""

    @app.command("fit-photocells")
    def fit_photocells(
        file: Annotated[Path, input_argument(help="A Squishy recording with a tracker, e.g. "
                                             "softlab record-contact --sweep-only.")],
        output: Annotated[Path | None, output_option(
            "--output", "-o", help="Calibration file to write (.h5), for softlab estimate "
            "--model discs --calibration.")] = None,
        initial_s: Annotated[float | None, typer.Option(
            "--initial-s", help="Seconds at the start that are the initial state (default: "
            "the settle phase before the sweep).")] = None,
        force: Annotated[bool, typer.Option(
            "--force/--no-force", help="Overwrite the output.")] = False,
        as_json: Annotated[bool, typer.Option("--json", help="Print SI values as JSON.")]
        = False,
    ) -> None:
        """Fit R0, alpha0, V_b0, beta_b, V_t0, beta_t of eqs 7-10 (Squishy) to tracked poses.

        Example: softlab fit-photocells sweep.h5 -o photocells.h5
        """
        from softlab.commands.ui import err, out
        from softlab.errors import BadInput
        from softlab.protocols.contact import fit_photocell_session, save_photocell_calibration
        from softlab.store import SessionReader, check_output

        if initial_s is not None and not initial_s > 0:
            raise BadInput(f"--initial-s must be more than 0 s, got {initial_s:g}")
        if output is not None:
            check_output(output, force)
        result = fit_photocell_session(file, initial_s)
        if output is not None:
            with SessionReader(file) as reader:
                rig_name = reader.attr("rig_name", "")
            save_photocell_calibration(result, rig_name, output, file, force=force)
            err.print(f"wrote {output}", markup=False)
        if as_json:
            print(json.dumps(result.to_json(), indent=2))
            return
        t = Table(title=f"eqs 7-10 fitted to {file.name} ({result.samples} samples; truth: "
                        f"{result.truth_source})")
        t.add_column("constant")
        t.add_column("rig file", justify="right")
        t.add_column("fitted", justify="right")
        rig = result.to_json()["rig_constants"] or {}
        for key, value in result.params().items():
            t.add_row(key, f"{rig[key]:.6g}" if key in rig else "—", f"{value:.6g}")
        out.print(t)
        for name, r in result.rmse.items():
            out.print(f"{name} constants: RMSE R {r['radius_m'] * 1000:.3f} mm, alpha "
                      f"{r['turning_rad'] * 180 / 3.141592653589793:.3f}° (alpha within "
                      "12°)", highlight=False)
