"""``softlab calibrate``: run a calibration protocol on a rig, fit, store, compare, plot.

The protocol (a TOML file in ``protocols/``) moves the rig and records a session; its analysis
fits the curves; the calibration goes into the session (``calibration`` group) and into a
standalone file (``-o cal.h5``) that ``softlab record``/``softlab estimate --calibration`` read.
Lengths are SI in files and JSON; the tables print millimetres for people.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any

import typer

from softlab.commands.ui import (
    SetOption,
    Table,
    TrackerOpt,
    input_option,
    output_option,
    param_options,
    protocol_sets,
    rig_option,
)
from softlab.errors import BadInput
from softlab.params import calibrate as calibrate_params

#: One option per parameter name of the calibration protocols; -p NAME's Params read them.
CALIBRATE_PARAMS, CALIBRATE_HELPS = calibrate_params.options()

DEFAULT_DRIFT_MM = 1.0


def _mm(value, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    return f"{value * 1000:.{digits}f}"


def run_calibration(device_url: str, protocol_spec: str, output: Path, *,
                    session: Path | None = None, rig: str | None = None,
                    overrides: dict[str, Any] | None = None, force: bool = False,
                    wire: bool = True, material: str | None = None, display: bool = True,
                    tracker: str | None = None):
    """Load the protocol, run it on the device, save the standalone file. Returns the Outcome.

    Raises the calibration's error (exit 2) after the session has been written, so the
    recorded data is never lost."""
    from softlab.commands.ui import LiveDisplay, err
    from softlab.device import open_device
    from softlab.formats.calibration import save_calibration
    from softlab.protocols import calibrate as pc
    from softlab.protocols.runner import check_limits, collect, planned_duration
    from softlab.store import check_output

    proto = pc.load_protocol(protocol_spec, overrides)
    session = session or output.with_name(f"{output.stem}-run{output.suffix or '.h5'}")
    if Path(session).resolve() == Path(output).resolve():
        raise BadInput("--session and --output must be different files")
    check_output(output, force, inputs=[device_url])  # a replay:// file is an input
    check_output(session, force, inputs=[device_url])
    if material is not None:
        proto.params["material"] = material
    with open_device(device_url, rig, tracker=tracker) as dev:
        pc.check_rig_for(proto, dev.rig)
        steps = collect(pc.plan(proto, dev.rig))
        check_limits(steps, dev.rig)
        subscribers = []
        live = None
        if display:
            live = LiveDisplay(err, planned_duration(steps), f"calibrating {dev.rig.name}",
                               channels=dev.info.channels)
            subscribers.append(live)
        try:
            outcome = pc.run(dev, proto, session, force=force, wire=wire,
                             subscribers=subscribers)
        finally:
            if live is not None:
                live.__exit__(None, None, None)
    if outcome.calibration is not None:
        save_calibration(outcome.calibration, output, force=force)
    return proto, outcome


def print_report(console, outcome, output: Path | None) -> None:
    report = outcome.report
    cal = outcome.calibration
    t = Table(title=f"calibration of {report.get('rig')} ({report.get('protocol')})")
    for col in ("sensor", "kind", "R²", "fit RMSE mm", "sample RMSE mm", "held-out RMSE mm",
                "R range Ω", "length range mm", "reference"):
        t.add_column(col)
    for row in report["sensors"]:
        rr = row["range"].get("resistance_ohm", [math.nan, math.nan])
        lr = row["range"].get("length_m", [math.nan, math.nan])
        r2 = row.get("r2")
        t.add_row(row["sensor"], row["kind"], "—" if r2 is None else f"{r2:.5f}",
                  _mm(row.get("residual_rmse_m")), _mm(row.get("sample_rmse_m")),
                  _mm(row.get("heldout_rmse_m")), f"{rr[0]:.4g} – {rr[1]:.4g}",
                  f"{lr[0] * 1000:.2f} – {lr[1] * 1000:.2f}",
                  row.get("reference") or "—")
    console.print(t)
    if report.get("cycles"):
        c = Table(title="resistance range per cycle (the decay of Fig. 6.1)")
        for col in ("sensor", "cycle", "used", "min Ω", "max Ω", "span Ω", "span / cycle 0"):
            c.add_column(col)
        for row in report["cycles"]:
            c.add_row(row["sensor"], str(row["cycle"]), "yes" if row["used"] else "discarded",
                      f"{row['r_min_ohm']:.1f}", f"{row['r_max_ohm']:.1f}",
                      f"{row['r_span_ohm']:.1f}", f"{row['span_ratio']:.4f}")
        console.print(c)
    if report.get("material") and isinstance(report["material"], dict):
        m = report["material"]
        mt = Table(title="material curves, strain = p(R/R0), highest power first (Table I form)")
        for col in ("curve", "coefficients", "R²", "R/R0 range"):
            mt.add_column(col)
        for name in ("load", "unload", "single"):
            if name in m:
                coef = ", ".join(f"{v:.4g}" for v in m[name]["coefficients"])
                rng = m[name].get("range_x_ratio")
                mt.add_row(name if name != "single" else "one curve, all data", coef,
                           f"{m[name]['r2']:.4f}",
                           "" if rng is None else f"{rng[0]:.3f} – {rng[1]:.3f}")
        if m.get("table1"):
            for name in ("load", "unload"):
                mt.add_row(f"Table I {name}", ", ".join(f"{v:.4g}" for v in m["table1"][name]),
                           "0.991" if name == "load" else "0.996", "")
        console.print(mt)
    if report.get("strips"):
        st = Table(title=f"strips calibrated from {report.get('material')}, against the "
                         "tracker")
        for col in ("strip", "length RMSE mm", "in range", "slack"):
            st.add_column(col)
        for row in report["strips"]:
            slack = row.get("slack_fraction")
            st.add_row(row["sensor"], _mm(row.get("length_rmse_m"), 2),
                       f"{row['in_range_fraction'] * 100:.1f} %",
                       "—" if slack is None else f"{slack * 100:.1f} %")
        console.print(st)
    for w in report.get("warnings", []):
        console.print(f"[yellow]warning[/yellow]: {w}")
    if cal is not None and output is not None:
        console.print(f"calibration → {output}; session → {outcome.session}", markup=False)


def print_drift(console, drift, old: Path, threshold_m: float) -> None:
    t = Table(title=f"drift against {old}")
    for col in ("sensor", "max shift mm", "rms shift mm", "reading shift at mid Ω", "note"):
        t.add_column(col)
    for row in drift:
        note = row.get("note", "")
        if row.get("warn") and not note:
            note = f"[yellow]beyond {threshold_m * 1000:g} mm[/yellow]"
        t.add_row(row["sensor"], _mm(row.get("max_length_shift_m")),
                  _mm(row.get("rms_length_shift_m")),
                  f"{row.get('resistance_shift_at_mid_ohm', math.nan):.2f}", note)
    console.print(t)
    for row in drift:
        if row.get("warn"):
            console.print(f"[yellow]warning[/yellow]: sensor '{row['sensor']}' drifted "
                          + (f"{row['max_length_shift_m'] * 1000:.2f} mm" if row.get(
                              "comparable") else "(not comparable)")
                          + f" since {old} (threshold {threshold_m * 1000:g} mm): the sensors "
                          "have aged; recalibrate before every experiment")


def register(app: typer.Typer) -> None:
    @app.command()
    @param_options(CALIBRATE_PARAMS, {"c_max_counts": "--c-max"}, parse=False,
                   helps=CALIBRATE_HELPS, declared={"material": "--material"})
    def calibrate(
        protocol: Annotated[str, typer.Option(
            "--protocol", "-p", help="Protocol file (protocols/*.toml) or its name, e.g. "
            "sperling-cycles.")],
        device: Annotated[str, typer.Option(
            "--device", "-d", help="Device URL: sim://RIG[?seed=N&clock=virtual], "
            "replay://FILE.h5, /dev/ttyACM0 or a pyserial URL.")] = "sim://sperling-arm",
        tracker: TrackerOpt = None,
        output: Annotated[Path, output_option(
            "--output", "-o", help="Standalone calibration file to write (.h5).")]
        = Path("calibration.h5"),
        session: Annotated[Path | None, output_option(
            "--session", help="Session file of the run (default: OUTPUT-run.h5).")] = None,
        rig: Annotated[str | None, rig_option(
            "--rig", help="Rig name or file; by default the board's identification.")] = None,
        compare: Annotated[Path | None, input_option(
            "--compare", help="An earlier calibration (.h5): report the drift against it.")]
        = None,
        drift_threshold: Annotated[float, typer.Option(
            "--drift-threshold", help="Warn when a sensor drifted more than this, mm.")]
        = DEFAULT_DRIFT_MM,
        as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")]
        = False,
        plot: Annotated[Path | None, output_option(
            "--plot", help="Write PNG figures into this folder.")] = None,
        force: Annotated[bool, typer.Option(
            "--force/--no-force", help="Overwrite existing outputs.")]
        = False,
        no_wire: Annotated[bool, typer.Option("--no-wire",
                                              help="Do not keep the raw wire traffic.")] = False,
        material: Annotated[str | None, rig_option(
            "--material", help="I-Support: material curves, 'rig' (Table I) or a file made by "
            "electrolycra-load-unload.")] = None,
        sets: SetOption = None,
        named: dict[str, Any] | None = None,
    ) -> None:
        """Run a calibration protocol on a rig, fit its sensors, store the calibration.

        Writes the run's session (OUTPUT-run.h5, with a 'calibration' group) and OUTPUT,
        the file that 'record --calibration' and 'estimate --calibration' read.

        Example: softlab calibrate -d sim://sperling-arm -p sperling-cycles -o cal.h5
        """
        from softlab.commands.ui import err, finish_run, out, print_result
        from softlab.formats.calibration import load_calibration
        from softlab.store import check_output

        if not drift_threshold >= 0:
            raise BadInput(f"--drift-threshold must be 0 mm or more, got {drift_threshold:g}")
        for path in (output, session):  # the output rule before any input is read
            if path is not None:
                check_output(path, force)
        if plot is not None:
            from softlab.plots.calibration import FIGURES
            from softlab.plots.figures import check_figures

            check_figures(plot, FIGURES, force)
        old = load_calibration(compare) if compare is not None else None
        _proto, outcome = run_calibration(
            device, protocol, output, session=session, rig=rig,
            overrides={**protocol_sets(sets), **(named or {})}, force=force, wire=not no_wire,
            material=material, tracker=tracker)
        print_result(outcome.result, outcome.session)
        finish_run(outcome.result)
        if outcome.error is not None:
            raise outcome.error
        console = err if as_json else out
        drift = None
        threshold_m = drift_threshold / 1000.0
        if old is not None:
            drift = outcome.calibration.compare(old, threshold_m)
        if plot is not None:
            from softlab.plots.calibration import write_plots
            from softlab.protocols.calibrate import read_recording

            for f in write_plots(plot, outcome.calibration, read_recording(outcome.session),
                                 force=force):
                err.print(f"figure → {f}")
        if as_json:
            data = {**outcome.report, "output": str(output), "device": device}
            if drift is not None:
                data["drift"] = drift
                data["drift_threshold_m"] = threshold_m
            from softlab.formats.json_values import json_safe

            print(json.dumps(json_safe(data), indent=2))
            if drift is not None:
                for row in drift:
                    if row.get("warn"):
                        err.print(f"[yellow]warning[/yellow]: sensor '{row['sensor']}' drifted "
                                  f"beyond {drift_threshold:g} mm since {compare}")
            return
        print_report(console, outcome, output)
        if drift is not None:
            print_drift(console, drift, compare, threshold_m)


def demo_step(ctx) -> None:
    """A short calibration of the simulated sperling-arm in virtual time; prints the fit."""
    console = ctx.console
    output = ctx.output_dir / "calibration.h5"
    url = "sim://sperling-arm?seed=2&clock=virtual"
    console.print(f"[bold]softlab demo[/bold]: calibrating {url} (2 cycles, 4 steps, the first "
                  "cycle discarded) → " + str(output))
    _proto, outcome = run_calibration(
        url, "sperling-cycles", output, force=True, display=False,
        overrides={"cycles": 2, "steps": 4, "settle_s": 1.5, "read_s": 0.5})
    if outcome.error is not None:
        raise outcome.error
    print_report(console, outcome, output)
    ctx.files["calibration"] = output
    ctx.files["calibration_session"] = outcome.session
