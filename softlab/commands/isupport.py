"""``softlab pattern-errors`` and ``softlab generalize``: Maselli et al.'s Tables II and III.

Thin: parse, call :func:`softlab.protocols.calibrate.session_errors` /
:func:`~softlab.protocols.calibrate.generalize`, print the tables (mm, %) or JSON (SI).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from softlab.commands.ui import (
    SetOption,
    TrackerOpt,
    input_argument,
    input_option,
    output_option,
    param_options,
    protocol_sets,
)
from softlab.params.calibrate import GENERALIZATION


def register(app: typer.Typer) -> None:
    """Add ``pattern-errors`` and ``generalize`` to the softlab CLI."""

    @app.command("pattern-errors")
    def pattern_errors(
        sessions: Annotated[list[Path], input_argument(
            help="I-Support sessions (softlab calibrate -p isupport-pattern1, -pattern2, "
            "-babbling).")],
        calibration: Annotated[Path | None, input_option(
            "--calibration", help="One calibration for every session (Table III: calibrated "
            "on other patterns or strips); default each session's own.")] = None,
        output_filter_hz: Annotated[float, typer.Option(
            "--output-filter-hz", help="The paper's output low-pass, Hz (0 for none).")] = 0.5,
        as_json: Annotated[bool, typer.Option("--json", help="Print SI values as JSON.")]
        = False,
    ) -> None:
        """Maselli et al. Table II: tip RMSE per axis (mm, eq. 2 %), mean ± std over the repeats.

        Example: softlab pattern-errors pattern1-run.h5 pattern2-run.h5 babbling-run.h5
        """
        from softlab.commands.ui import out
        from softlab.errors import BadInput
        from softlab.protocols.calibrate import session_errors

        if output_filter_hz < 0:
            raise BadInput(f"--output-filter-hz must be 0 (none) or more, got "
                           f"{output_filter_hz:g}")
        rows = [session_errors(s, calibration, output_filter_hz or None) for s in sessions]
        if as_json:
            print(json.dumps([r.to_json() for r in rows], indent=2))
            return
        how = f"calibration {calibration}" if calibration else "each session's calibration"
        filt = f"output low-passed at {output_filter_hz:g} Hz" if output_filter_hz else \
            "no output filter"
        out.print(table(rows, f"tip RMSE, mean (± std) over repeats · {how} · {filt}"))
        out.print("Maselli et al. Table II: pattern 1 9.9 (±2.1), 6.7 (±1.8), 10.6 (±1.5) mm; "
                  "pattern 2 10.0 (±0.3), 11.4 (±3.1), 4.2 (±1.0) mm; babbling 8.6, 10.5, "
                  "5.6 mm", highlight=False)

    @app.command()
    @param_options(GENERALIZATION)
    def generalize(
        protocol: Annotated[Path, input_argument(
            help="A generalization protocol: a file or a built-in name "
            "(isupport-generalization).")],
        output: Annotated[Path, output_option(
            "--output", "-o", help="Folder for the sessions.")],
        material: Annotated[str, typer.Option(
            "--material", help="The strips' material curves: a tensile calibration file (or "
            "rig for Table I).")],
        device: Annotated[str, typer.Option(
            "--device", "-d", help="The module to calibrate on.")] = "sim://isupport",
        test_device: Annotated[str | None, typer.Option(
            "--test-device", help="The module with the new strips (default: --device).")]
        = None,
        tracker: TrackerOpt = None,
        duration: Annotated[float | None, typer.Option(
            "--duration", help="Override the babbling duration, s.")] = None,
        repeats: Annotated[int | None, typer.Option(
            "--repeats", help="Override the patterns' repeats.")] = None,
        force: Annotated[bool, typer.Option(
            "--force/--no-force", help="Overwrite the sessions.")] = False,
        as_json: Annotated[bool, typer.Option("--json", help="Print SI values as JSON.")]
        = False,
        sets: SetOption = None,
        named: dict[str, Any] | None = None,
    ) -> None:
        """Maselli et al. Table III: calibrate on one pattern, test on others (new strips).

        --set PATTERN.KEY=VALUE sets one pattern's parameter in this test (over the file's
        overrides table of that pattern), e.g. --set isupport-pattern1.holds_s=0.5,1,0.5.

        Example: softlab generalize isupport-generalization --material
        material.h5 -o gen/ --test-device "sim://isupport?seed=4"
        """
        from softlab.commands.ui import err, out
        from softlab.errors import BadInput
        from softlab.protocols.calibrate import PATTERNS, load_generalization
        from softlab.protocols.calibrate import generalize as run

        given = protocol_sets(sets)
        extra: dict[str, dict] = {}
        for key in [k for k in given if "." in k]:  # PATTERN.KEY: one pattern's parameter
            name, _, param = key.partition(".")
            if name not in PATTERNS:
                raise BadInput(f"--set {key}: '{name}' is not an I-Support pattern "
                               f"({', '.join(PATTERNS)})")
            extra.setdefault(name, {})[param] = given.pop(key)
        spec = load_generalization(protocol, {**given, **(named or {})})
        unused = sorted(set(extra) - {spec.calibrate_on, *spec.test_on})
        if unused:
            raise BadInput(f"--set {unused[0]}.KEY: this test records no {unused[0]} "
                           f"(calibrate_on {spec.calibrate_on}, test_on "
                           f"{', '.join(spec.test_on)})")
        for name in (spec.calibrate_on, *spec.test_on):
            if repeats is not None and name != "isupport-babbling":
                extra.setdefault(name, {})["repeats"] = repeats
            if duration is not None and name == "isupport-babbling":
                extra.setdefault(name, {})["duration_s"] = duration
        report = run(spec, device, test_device, output, material, force=force,
                     overrides=extra, tracker=tracker,
                     on_session=lambda tag, name, path: err.print(f"{tag}: {name} → {path}",
                                                                      markup=False))
        if as_json:
            print(json.dumps(report.to_json(), indent=2))
            return
        out.print(table(report.own, "Table III form: each test session with its own "
                        "calibration (same material curves, fresh tare)"))
        out.print(table(report.cross, f"calibrated on {report.calibrate_session.name}, "
                        "tested on each session"))
        out.print("Maselli et al. Table III: pattern 1 9.1 (±1.7), 8.7 (±2.9), 9.3 (±2.1) mm; "
                  "pattern 2 9.9 (±1.1), 16.2 (±1.3), 5.0 (±0.1) mm; babbling 13.1, 13.7, "
                  "4.8 mm", highlight=False)


def table(rows: list, title: str):
    """Tables II / III's form: per session, mean (± std) of RMSE_x,y,z in mm and in %."""
    import numpy as np
    from rich.table import Table

    t = Table(title=title)
    t.add_column("session", style="bold")
    t.add_column("repeats", justify="right")
    for head in ("RMSE_x mm", "RMSE_y mm", "RMSE_z mm", "RMSE_x %", "RMSE_y %", "RMSE_z %"):
        t.add_column(head, justify="right")

    def cell(mean, std, scale, many):
        if not np.isfinite(mean):
            return "—"
        return f"{mean * scale:.1f} (±{std * scale:.1f})" if many else f"{mean * scale:.1f}"

    for r in rows:
        many = len(r.windows) > 1
        m, s = r.rmse_m.mean(0), r.rmse_m.std(0)
        pm, ps = r.nrmse_percent.mean(0), r.nrmse_percent.std(0)
        label = r.pattern.removeprefix("isupport-") or r.path.name
        t.add_row(f"{label} ({r.path.name})", str(len(r.windows)),
                  *(cell(m[k], s[k], 1e3, many) for k in range(3)),
                  *(cell(pm[k], ps[k], 1.0, many) for k in range(3)))
    return t
