"""``softlab move`` and ``softlab control``: IK moves and closed-loop PI control.

Thin: parse options, call :mod:`softlab.protocols.move` / :mod:`softlab.protocols.control`,
print. Options and files are SI (m, s); the tables a person reads are in mm and degrees.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from pathlib import Path
from typing import Annotated, Any

import typer

from softlab.commands.ui import (
    SetOption,
    StrictOpt,
    Table,
    TrackerOpt,
    input_option,
    output_option,
    param_options,
    protocol_sets,
    rig_option,
)
from softlab.errors import BadInput
from softlab.params.control import GAINS, TARGET
from softlab.params.move import MOVE

DEFAULT_DEVICE = "sim://sperling-arm"
#: ``move --tip-tolerance``: a tracked tip further than this from its targets (RMS) warns.
DEFAULT_TIP_TOLERANCE_MM = 5.0


def _default_output(protocol: str) -> Path:
    """``PROTOCOL-DATE-TIME-MICROSECONDS.h5``: two runs in the same second never share it (a
    name already taken, or its partial file, gets ``-2``, ``-3``, ...)."""
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    path, k = Path(f"{protocol}-{stamp}.h5"), 1
    while path.exists() or path.with_name(path.name + ".part").exists():
        k += 1
        path = Path(f"{protocol}-{stamp}-{k}.h5")
    return path


def _floats(text: str, option: str, count: tuple[int, ...] | None = None) -> list[float]:
    try:
        values = [float(x) for x in text.replace(" ", "").split(",") if x != ""]
    except ValueError:
        raise BadInput(f"{option} expects comma-separated numbers in metres, got "
                       f"'{text}'") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise BadInput(f"{option} expects finite numbers, got '{text}'")
    if count is not None and len(values) not in count:
        want = " or ".join(str(c) for c in count)
        raise BadInput(f"{option} expects {want} comma-separated numbers (m), got '{text}'")
    return values


def _rig_for_dry_run(device: str, rig: str | None):
    from urllib.parse import urlsplit

    from softlab.rigs import load_rig

    if rig is not None:
        return load_rig(rig)
    parts = urlsplit(device)
    if parts.scheme == "sim" and (parts.netloc + parts.path).strip("/"):
        return load_rig((parts.netloc + parts.path).strip("/"))
    raise BadInput("--dry-run needs --rig (or a sim://RIG device) to know the robot")


def _mm(v) -> str:
    import numpy as np

    return "—" if v is None or not np.isfinite(v) else f"{v * 1000:.2f}"


def _print_plan(console, plan) -> None:
    t = Table(title=f"move plan: {len(plan.targets)} target(s), model {plan.model}")
    axes = plan.point_names
    t.add_column("point")
    for a in axes:
        t.add_column(f"{a} mm", justify="right")
    if plan.model == "cc-tendon":
        sol = plan.solution
        t.add_column("bend °", justify="right")
        t.add_column("φ °", justify="right")
        t.add_column("ℓ mm", justify="right")
    else:
        sol = plan.solution
        t.add_column("θ °", justify="right")
        t.add_column("L0 mm", justify="right")
        t.add_column("P rad", justify="right")
    t.add_column("counts")
    for i, label in enumerate(plan.trajectory.labels):
        p = plan.targets[i]
        cells = [label, *(f"{v * 1000:.1f}" for v in p)]
        if plan.model == "cc-tendon":
            cells += [f"{math.degrees(sol.bending_angle[i]):.1f}",
                      f"{math.degrees(sol.phi[i]):.1f}", f"{sol.ell[i] * 1000:.1f}"]
        else:
            cells += [f"{math.degrees(sol.theta[i]):.1f}", f"{sol.length0[i] * 1000:.1f}",
                      f"{sol.pull[i]:.3f}"]
        cells.append(",".join(str(int(c)) for c in plan.counts[i]))
        t.add_row(*cells)
    console.print(t)


def _print_points(console, result) -> None:
    plan = result.plan
    t = Table(title="move: per point (mm)")
    t.add_column("point")
    t.add_column("target")
    t.add_column("reached")
    t.add_column("tip (ground truth)")
    t.add_column("error", justify="right")
    t.add_column("model error", justify="right")
    for p in result.points:
        t.add_row(p["label"], ", ".join(f"{v * 1000:.1f}" for v in p["target"]),
                  "yes" if p["reached"] else "[red]no[/red]",
                  ", ".join(_mm(v) for v in p["truth"]), _mm(p["tracking_error_m"]),
                  _mm(p["model_error_m"]))
    console.print(t)
    s = result.summary
    rmse = s["tracking_rmse_m"]
    missed = [p["label"] for p in result.points if not p["reached"]]
    if missed:
        console.print(f"[yellow]not reached: {', '.join(missed)}[/yellow] (the counters did not "
                      "arrive in the time allowed: a motor stalled, e.g. at the arm's stop, or "
                      "was too slow)")
    tracked = ("no tracker in this session" if rmse is None
               else f"tracked tip error RMSE {_mm(rmse)} mm")
    console.print(f"reached by the counters {s['reached']}/{s['targets']}; {tracked}; IK "
                  f"residual {s['model_residual_m']:.2e} m; median solve "
                  f"{s['solve_time_s'] * 1e6:.0f} µs per target ({plan.model})",
                  highlight=False)


def move_warnings(summary: dict[str, Any], tolerance_m: float) -> list[str]:
    """What makes a move unsound: targets the counters did not reach, and a tracked tip that
    missed the targets by more than ``tolerance_m`` RMS (the counters arrived, the tip did not:
    the open-loop model is off for this arm)."""
    lines = []
    missed = summary["targets"] - summary["reached"]
    if missed:
        lines.append(f"{missed} of {summary['targets']} targets not reached by the counters")
    rmse = summary.get("tracking_rmse_m")
    if rmse is not None and rmse > tolerance_m:
        lines.append(f"the tracked tip missed the targets by {rmse * 1000:.1f} mm RMS (over "
                     f"{tolerance_m * 1000:g} mm) although the counters reached "
                     f"{summary['reached']}/{summary['targets']}: the open-loop model does not "
                     "match this arm (calibrate, or close the loop)")
    return lines


def control_warnings(summary: dict[str, Any]) -> list[str]:
    """What makes a control run unsound: a loop that never settled (2 % band) within the run,
    by the controller's measurement or, where the simulator knows it, by the true length."""
    lines: list[str] = []
    if not summary.get("steps"):
        return lines  # no step to settle
    tendons = ", ".join(summary["tendons"])
    if summary.get("settling_time_s") is None:
        lines.append(f"{tendons}: the controller's measurement did not settle (2 % band) "
                     "within the run: lengthen --duration or retune --kp/--ki")
    if "truth_settling_time_s" in summary and summary.get("truth_settling_time_s") is None:
        sse = summary.get("truth_steady_state_error_m")
        off = "" if sse is None else f", {sse * 1000:.2f} mm off at the end"
        lines.append(f"{tendons}: the true tendon length did not settle (2 % band) within the "
                     f"run{off}, whatever the measurement ({summary['measurement']}) says")
    return lines


def _require_actuators(dev) -> None:
    """Refuse, before any file exists, a board that takes no commands (csv://)."""
    if not dev.can_actuate:
        from softlab.device.csvboard import REFUSE_ACTUATORS

        raise BadInput(REFUSE_ACTUATORS)


def _counters_now(dev, tr):
    if tr.home is not None:
        return None
    from softlab.rigs import counter_channels

    reading = dev.read_now()
    return [reading[c] for _, c in counter_channels(dev.rig) if c in reading]


def register(app: typer.Typer) -> None:
    """Add ``move`` and ``control`` to the softlab CLI."""

    @app.command()
    @param_options(MOVE)
    def move(
        device: Annotated[str, typer.Option(
            "--device", "-d", help="Device URL: sim://RIG[?seed=N&clock=virtual], a serial "
            "port or a pyserial URL.")] = DEFAULT_DEVICE,
        tracker: TrackerOpt = None,
        rig: Annotated[str | None, rig_option(
            "--rig", help="Rig name or rig file; by default the board's identification.")]
        = None,
        to: Annotated[str | None, typer.Option(
            "--to", help="One target: X,Y,Z in metres (tendon arm) or X,Y (growing robot).")]
        = None,
        trajectory: Annotated[Path | None, input_option(
            "--trajectory", help="A move protocol: a file or a built-in name (circle).")] = None,
        sets: SetOption = None,
        output: Annotated[Path | None, output_option(
            "--output", "-o", help="Session file to write (default move-DATE-TIME.h5).")]
        = None,
        force: Annotated[bool, typer.Option(
            "--force/--no-force", help="Overwrite the output.")] = False,
        no_wire: Annotated[bool, typer.Option(
            "--no-wire", help="Do not keep the raw wire traffic.")] = False,
        dry_run: Annotated[bool, typer.Option(
            "--dry-run", help="Solve and check the whole move, print the plan; move nothing.")]
        = False,
        as_json: Annotated[bool, typer.Option("--json", help="Print the results as JSON.")]
        = False,
        plot: Annotated[Path | None, output_option(
            "--plot", help="PNG of the targets, reached and tracked tip, in 3-D and over "
            "time.")] = None,
        tip_tolerance: Annotated[float, typer.Option(
            "--tip-tolerance", help="Warn when the tracked tip misses the targets by more "
            "than this RMS, mm.")] = DEFAULT_TIP_TOLERANCE_MM,
        strict: StrictOpt = False,
        named: dict[str, Any] | None = None,
    ) -> None:
        """Move the tip to a target, or along a trajectory, by inverse kinematics (open loop).

        Every target is solved and the whole move checked against the rig's limits before
        anything moves; one unreachable point refuses the move. The session records every
        command, counter, sensor and ground-truth sample, and a row per point.

        Example: softlab move --device sim://sperling-arm --trajectory circle
        """
        from dataclasses import replace

        from softlab.commands.ui import (
            LiveDisplay,
            err,
            finish_run,
            finish_unsound,
            out,
            print_result,
            warn,
        )
        from softlab.device import open_device
        from softlab.protocols import move as mv
        from softlab.store import check_output

        if (to is None) == (trajectory is None):
            raise BadInput("give one of --to X,Y,Z or --trajectory FILE")
        given = dict(named or {})
        home = given.pop("home", None)  # --home/--no-home: as the file says, off for --to
        if trajectory is not None:
            tr = mv.load_trajectory(trajectory, {**protocol_sets(sets), **given})
            if home is not None:
                tr = replace(tr, home=(tr.home or mv.Homing()) if home else None)
        else:
            tr = mv.single_target(_floats(to, "--to", (2, 3)), home=bool(home),
                                  **mv.target_settings({**protocol_sets(sets), **given}))
        if dry_run:
            import numpy as np

            plan = mv.plan_move(_rig_for_dry_run(device, rig), tr)
            if as_json:
                from softlab.formats.json_values import json_safe

                print(json.dumps(json_safe({
                    "targets": len(plan.targets), "model": plan.model,
                    "counts": plan.counts, "model_residual_m": float(
                        np.max(plan.model_residual_m)),
                    "solve_time_s": float(np.median(plan.solve_times_s)),
                    "steps": len(plan.steps)}), indent=2))
            else:
                _print_plan(out, plan)
                out.print(f"{len(plan.steps)} plan steps, all within the rig's limits (dry "
                          "run: nothing sent)")
            return
        output = output or _default_output("move")
        check_output(output, force)
        if plot is not None:
            check_output(plot, force)
        with open_device(device, rig, wire_log=not no_wire, tracker=tracker) as dev:
            _require_actuators(dev)
            budget = mv.expected_duration(mv.plan_move(dev.rig, tr, _counters_now(dev, tr)))
            with LiveDisplay(err, budget, f"moving {dev.rig.name} (at most)",
                             channels=dev.info.channels) as display:
                result = mv.move(dev, output, tr, force=force, wire=not no_wire,
                                 subscribers=[display])
        print_result(result.run, output)
        if plot is not None and result.points:
            from softlab.plots.figures import move_figure

            err.print(f"move plot: {move_figure(output, plot, force=force)}", markup=False)
        warnings = move_warnings(result.summary, tip_tolerance / 1000.0)
        if as_json:
            from softlab.formats.json_values import json_safe

            print(json.dumps(json_safe({**result.summary, "session": str(output),
                                        "warnings": warnings}), indent=2))
        else:
            _print_points(out, result)
        for line in warnings:
            warn(err, line)
        finish_run(result.run)
        finish_unsound(warnings, strict)

    @app.command()
    @param_options({**GAINS, **TARGET}, {"filter_samples": "--filter", "tendons": "--tendon",
                                         "length_m": "--target"}, keep={"tendons": ["all"]})
    def control(
        device: Annotated[str, typer.Option(
            "--device", "-d", help="Device URL: sim://RIG[?seed=N&clock=virtual], a serial "
            "port or a pyserial URL.")] = DEFAULT_DEVICE,
        tracker: TrackerOpt = None,
        rig: Annotated[str | None, rig_option(
            "--rig", help="Rig name or rig file; by default the board's identification.")]
        = None,
        targets: Annotated[str | None, typer.Option(
            "--targets", help="A sequence of target lengths L1,L2,... in m, each held --hold "
            "seconds.")] = None,
        hold: Annotated[float, typer.Option("--hold", help="Seconds per --targets entry.")]
        = 2.0,
        targets_file: Annotated[Path | None, input_option(
            "--targets-file", help="CSV of targets: t_s, length_m[, length_m ...].")] = None,
        protocol: Annotated[Path | None, input_option(
            "--protocol", help="A control protocol file (gains, targets), e.g. "
            "pi-step (a built-in name); options override it.")] = None,
        sets: SetOption = None,
        calibration: Annotated[Path | None, input_option(
            "--calibration", help="Stretch-sensor calibration (softlab calibrate): measure "
            "the tendon length from the stretch sensors.")] = None,
        output: Annotated[Path | None, output_option(
            "--output", "-o", help="Session file to write (default control-DATE-TIME-US.h5).")]
        = None,
        force: Annotated[bool, typer.Option(
            "--force/--no-force", help="Overwrite the output.")] = False,
        plot: Annotated[Path | None, output_option(
            "--plot", help="Step-response plot (PNG); default: beside the session.")] = None,
        no_plot: Annotated[bool, typer.Option("--no-plot", help="Write no plot.")] = False,
        no_wire: Annotated[bool, typer.Option(
            "--no-wire", help="Do not keep the raw wire traffic.")] = False,
        as_json: Annotated[bool, typer.Option("--json", help="Print the results as JSON.")]
        = False,
        strict: StrictOpt = False,
        named: dict[str, Any] | None = None,
    ) -> None:
        """Closed-loop PI control of tendon length(s), with step-response metrics.

        The controlled variable is the tendon length in m (L0 - travel). It is measured from
        the calibrated stretch sensors (--calibration), else from the motor counters;
        --measure truth uses the simulator's ground truth. Reports rise time, overshoot,
        settling time, steady-state error and the loop's period jitter, and plots the step
        response.

        Example: softlab control --device sim://sperling-arm --tendon 1 --step -0.01
        --duration 3
        """
        from softlab.commands.ui import (
            LiveDisplay,
            err,
            finish_run,
            finish_unsound,
            out,
            print_result,
            warn,
        )
        from softlab.device import open_device
        from softlab.models import ik
        from softlab.protocols import control as pc
        from softlab.store import check_output

        named = dict(named or {})
        # The gains override the file's; the targets given here replace the file's [target].
        given_target = {k: named.pop(k) for k in list(named) if k in TARGET}
        proto = pc.load_protocol(protocol, {**protocol_sets(sets), **named})
        gains = pc.Gains(**proto.gains)
        pt = proto.target
        step, target = given_target.get("step_m"), given_target.get("length_m")
        sequence = given_target.get("sequence")
        tendon = given_target.get("tendons")
        measure, step_at = given_target.get("measure"), given_target.get("step_at_s")
        duration = given_target.get("duration_s")
        given = [x is not None for x in (step, target, targets, targets_file, sequence)]
        if sum(given) > 1:
            raise BadInput("give only one of --step, --target, --targets, --targets-file, "
                           "--sequence")
        if sequence is not None:
            pt = {**pt, "sequence": sequence}
        elif not any(given):
            if "sequence" in pt:
                pass
            elif "step_m" in pt:
                step = pt["step_m"]
            elif "length_m" in pt:
                target = pt["length_m"]
            else:
                raise BadInput("give a target: --step METRES, --target METRES, --targets "
                               "L1,L2,... or --targets-file FILE")
        if tendon is None:
            tendon = pt.get("tendons", [1])
        measure = measure if measure is not None else pt.get("measure")
        step_at_s = step_at if step_at is not None else pt.get("step_at_s", 0.5)
        duration_s = duration if duration is not None else pt.get("duration_s")
        output = output or _default_output("control")
        check_output(output, force)
        if plot is not None and not no_plot and not plot.parent.exists():
            raise BadInput(f"--plot: the folder '{plot.parent}' does not exist")
        if not no_plot:  # the figure is an output too: refused now, not after the run
            check_output(plot or output.with_suffix(".png"), force)
        with open_device(device, rig, wire_log=not no_wire, tracker=tracker) as dev:
            _require_actuators(dev)
            pc.check_protocol_rig(proto, dev.rig)
            arm = ik.TendonArm.from_rig(dev.rig)
            cal = None
            if calibration is not None:
                cal = pc.load_calibration_file(calibration, dev.rig)
            meas = pc.make_measurement(measure, dev.rig, arm, cal, str(calibration or ""))
            tendons = pc.parse_tendons(tendon, arm)
            if targets_file is not None:
                schedule = pc.read_targets_file(targets_file, len(tendons))
            elif targets is not None:
                schedule = pc.sequence_schedule(_floats(targets, "--targets"), hold,
                                                len(tendons))
            elif step is None and target is None and "sequence" in pt:  # --sequence or file
                schedule = pc.schedule_from_rows(pt["sequence"], len(tendons), proto.source)
            else:
                initial = pc.initial_lengths(dev, meas, tendons)
                schedule = pc.step_schedule(initial, step, target, step_at_s)
            if duration_s is None:
                duration_s = float(schedule.times[-1]) + 3.0
            spec = pc.make_spec(dev.rig, tendons, schedule, duration_s=duration_s,
                                gains=gains, measurement=meas, arm=arm)
            err.print(f"measurement: {meas.label}")
            with LiveDisplay(err, duration_s + 0.5, f"PI control {', '.join(spec.names)}",
                             channels=dev.info.channels) as display:
                result = pc.run_control(
                    dev, output, spec, force=force, wire=not no_wire, subscribers=[display],
                    calibration=str(calibration or ""),
                    extra_params={"protocol_file": str(protocol or "")})
        print_result(result.run, output)
        summary = {**result.summary, "session": str(output)}
        if not no_plot and len(result.log.get("t", ())):
            from softlab.plots.control import plot_step_response

            plot_path = plot or output.with_suffix(".png")
            plot_step_response(result, plot_path, force=force)
            summary["plot"] = str(plot_path)
        warnings = control_warnings(summary)
        if as_json:
            from softlab.formats.json_values import json_safe

            print(json.dumps(json_safe({**summary, "warnings": warnings}), indent=2))
        else:
            _print_control(out, summary)
        for line in warnings:
            warn(err, line)
        finish_run(result.run)
        finish_unsound(warnings, strict)


def _print_control(console, s: dict[str, Any]) -> None:
    t = Table(title=f"PI control of {', '.join(s['tendons'])} ({s['measurement']})")
    t.add_column("metric")
    t.add_column("controller's measurement", justify="right")
    has_truth = "truth_rise_time_s" in s
    if has_truth:
        t.add_column("ground truth", justify="right")

    def sec(v):
        return "—" if v is None else f"{v:.3f} s"

    def settled(v):
        return "[yellow]did not settle[/yellow]" if v is None else f"{v:.3f} s"

    def pct(v):
        return "—" if v is None else f"{v * 100:.1f} %"

    def mm(v):
        return "—" if v is None else f"{v * 1000:.3f} mm"

    for label, key, fmt in (("rise time (10-90 %)", "rise_time_s", sec),
                            ("overshoot", "overshoot", pct),
                            ("settling time (2 %)", "settling_time_s", settled),
                            ("steady-state error", "steady_state_error_m", mm)):
        row = [label, fmt(s.get(key))]
        if has_truth:
            row.append(fmt(s.get(f"truth_{key}")))
        t.add_row(*row)
    console.print(t)
    jit = s.get("period_jitter_p99_s")
    console.print(f"loop: {s['ticks']} ticks, mean period "
                  f"{(s.get('mean_period_s') or float('nan')) * 1000:.3f} ms, jitter p99 "
                  f"{'—' if jit is None else f'{jit * 1000:.3f} ms'} ({s['clock']} time); "
                  f"measurement: {s['measurement_label']}")
    if s.get("plot"):
        console.print(f"step response plot: {s['plot']}", markup=False)


def demo_step(ctx) -> None:
    """A short IK move and a 10 mm PI step on the simulated arm, in virtual time."""
    from softlab.device import open_device
    from softlab.models import ik
    from softlab.protocols import control as pc
    from softlab.protocols import move as mv

    url = "sim://sperling-arm?seed=1&clock=virtual"
    console = ctx.console
    path = ctx.output_dir / "move.h5"
    tr = mv.single_target([0.04, 0.02, 0.185], point_time_s=2.0, dwell_s=0.3)
    with open_device(url) as dev:
        result = mv.move(dev, path, tr, force=True)
    s = result.summary
    console.print(f"[bold]move[/bold] (virtual time) to (40, 20, 185) mm: reached "
                  f"{s['reached']}/{s['targets']}, tip error "
                  f"{_mm(s['tracking_rmse_m'])} mm → {path}")
    ctx.files["move"] = path
    path = ctx.output_dir / "control.h5"
    with open_device(url) as dev:
        arm = ik.TendonArm.from_rig(dev.rig)
        meas = pc.make_measurement("counters", dev.rig, arm)
        tendons = [0]
        schedule = pc.step_schedule(pc.initial_lengths(dev, meas, tendons), -0.010, None, 0.5)
        spec = pc.make_spec(dev.rig, tendons, schedule, duration_s=3.0, gains=pc.Gains(),
                            measurement=meas, arm=arm)
        result = pc.run_control(dev, path, spec, force=True)
    s = result.summary
    console.print(f"[bold]control[/bold] (virtual time) 10 mm step of tendon1: rise "
                  f"{s['rise_time_s']:.2f} s, overshoot {s['overshoot'] * 100:.1f} %, settling "
                  f"{s['settling_time_s']:.2f} s, steady-state error "
                  f"{s['steady_state_error_m'] * 1000:.2f} mm → {path}")
    from softlab.plots.control import plot_step_response

    plot_step_response(result, ctx.output_dir / "control.png", force=True)  # demo-output/
    ctx.files["control"] = path
