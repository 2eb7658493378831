"""Motion benchmarks: IK speed and accuracy, PI step response, loop jitter, the open-loop circle.

Run: ``python benchmarks/bench_motion.py [--realtime-s S] [--out DIR] [--no-stretch]``.
Prints each figure against its target (issue 6):

* CC tendon IK, vectorized: >= 1 M targets/s (best of 5, 1 M targets);
* growing-robot IK: <= 1 ms median per target, model residual <= 1e-9 m, and the error of
  the simulated robot (``sim://growing-robot``) reaching the solved (L0, P), reported apart;
* PI on the simulated sperling arm, a 10 mm step of tendon 1: settling <= 2 s, overshoot
  <= 10 %, steady-state error <= 0.5 mm (virtual time, and again in real time);
* the 100 Hz loop's period jitter p99 <= 2 ms in real time, with its histogram, beside a bare
  fixed-rate loop (sleep + spin, no work) measured in the same run: the machine is shared, and
  the bare loop shows what the machine alone adds;
* the open-loop circle (protocols/circle.toml) on the simulated arm: tip tracking RMSE against
  ground truth;
* (with softlab.numerics.calibration) PI on the calibrated stretch sensors, all three tendons.

Histograms (PNG) and the sessions go to ``--out`` (default: a temporary folder, printed).
"""

from __future__ import annotations

import argparse
import math
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from softlab.device import open_device
from softlab.models import cc, ik
from softlab.protocols import control as pc
from softlab.protocols import move as mv
from softlab.rigs import load_rig

ROOT = Path(__file__).resolve().parent.parent
REPEATS = 5
RESULTS: list[tuple[str, str, str, bool | None]] = []


def report(name: str, value: str, target: str = "", met: bool | None = None) -> None:
    RESULTS.append((name, value, target, met))
    verdict = "" if met is None else ("met" if met else "NOT met")
    print(f"  {name:52s} {value:>22s}  {target:18s} {verdict}", flush=True)


def best_time(function, repeats=REPEATS):
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


# --- IK -------------------------------------------------------------------------------------
def bench_tendon_ik(n: int) -> None:
    print(f"\nCC tendon IK, {n:,} targets (bending 0-170 deg), best of {REPEATS}")
    arm = ik.TendonArm.from_rig(load_rig("sperling-arm"))
    rng = np.random.default_rng(0)
    ell = rng.uniform(0.15, 0.2, n)
    kappa = rng.uniform(0.0, np.radians(170), n) / ell
    xyz = cc.tip(kappa, rng.uniform(-np.pi, np.pi, n), ell)

    def core():  # target -> (kappa, phi, ell) -> tendon lengths -> counter targets
        _, _, _, lengths = ik.tendon_lengths_from_tip(xyz, arm.radius, arm.angles)
        return arm.counts_from_travel(arm.rest_length - lengths)

    rate = n / best_time(core)
    report("targets -> counts (IK proper)", f"{rate / 1e6:.2f} M/s", ">= 1 M/s", rate >= 1e6)
    rate = n / best_time(lambda: arm.solve(xyz, check=False), repeats=3)
    report("... plus residual and quantized-tip forward", f"{rate / 1e6:.2f} M/s", "", None)
    sol = arm.solve(xyz, check=False)
    report("model residual (max)", f"{np.max(sol.residual_m):.1e} m", "", None)
    report("counter quantization of the tip (median)",
           f"{np.median(sol.quantization_m) * 1000:.3f} mm", "", None)


def bench_growing_ik() -> None:
    print("\nGrowing-robot IK (order 2, eq 4, rig growing-robot)")
    robot = ik.GrowingRobot.from_rig(load_rig("growing-robot"))
    rng = np.random.default_rng(1)
    length0 = rng.uniform(0.55, 1.2, 2000)
    theta = rng.uniform(0.0, np.pi / 2, 2000)
    xy = robot.forward(length0, theta)
    robot.solve(xy[:1])  # warm-up (imports, the one-time monotonicity check)
    times = []
    for p in xy[:500]:
        start = time.perf_counter()
        robot.solve(p[None, :])
        times.append(time.perf_counter() - start)
    median = statistics.median(times)
    report("median per target (one at a time)", f"{median * 1e3:.3f} ms", "<= 1 ms",
           median <= 1e-3)
    per = best_time(lambda: robot.solve(xy, check=False), repeats=3) / len(xy)
    report("vectorized, per target", f"{per * 1e6:.2f} us", "", None)
    sol = robot.solve(xy, check=False)
    res = float(np.nanmax(sol.residual_m))
    report("model residual (max over 2000 targets)", f"{res:.1e} m", "<= 1e-9 m", res <= 1e-9)
    err = max(float(np.max(np.abs(sol.theta - theta))), float(np.max(np.abs(sol.length0
                                                                             - length0))))
    report("recovered (L0, theta) error (max)", f"{err:.1e}", "", None)


def bench_growing_sim(out: Path) -> None:
    print("\nGrowing robot on its simulator (sim://growing-robot), the paper's 3 IK checks")
    try:
        from softlab.device.sim import has_simulator

        if not has_simulator(load_rig("growing-robot")):
            print("  (no growing-robot simulator in this checkout)")
            return
    except Exception as exc:  # noqa: BLE001
        print(f"  (skipped: {exc})")
        return
    targets = [(0.55, 0.18), (0.75, 0.33), (1.05, 0.30)]
    for noise, label in (("0", "exact tracker"), ("1", "tracker noise 0.2 mm")):
        errors = []
        for i, target in enumerate(targets):
            with open_device(f"sim://growing-robot?seed={i}&clock=virtual&noise={noise}") as dev:
                r = mv.move(dev, out / f"growing-{noise}-{i}.h5", mv.single_target(target),
                            force=True, wire=False)
            errors.append(r.points[0]["tracking_error_m"])
        rel = [e / math.hypot(*t) for e, t in zip(errors, targets, strict=True)]
        report(f"simulated-robot tip error, {label}",
               "/".join(f"{e * 1000:.2f}" for e in errors) + " mm", "", None)
        report("  ... relative to |p| (paper: 2.9-7.9 % real)",
               "/".join(f"{x * 100:.3f}" for x in rel) + " %", "", None)


# --- PI ---------------------------------------------------------------------------------------
def run_step(url: str, path: Path, measure: str = "counters", tendons=(0,), step=-0.010,
             duration=3.0, calibration=None):
    with open_device(url) as dev:
        arm = ik.TendonArm.from_rig(dev.rig)
        meas = pc.make_measurement(measure, dev.rig, arm, calibration, "bench calibration")
        tendons = list(tendons)
        schedule = pc.step_schedule(pc.initial_lengths(dev, meas, tendons), step, None, 0.5)
        spec = pc.make_spec(dev.rig, tendons, schedule, duration_s=duration, gains=pc.Gains(),
                            measurement=meas, arm=arm)
        return pc.run_control(dev, path, spec, force=True)


def _f(value, scale=1.0, digits=3, unit=""):
    return "never" if value is None else f"{value * scale:.{digits}f}{unit}"


def report_step(s: dict, label: str, judge: bool = True) -> None:
    """The step metrics; ``judge=False`` reports them without holding them to the targets."""

    def verdict(ok):
        return ok if judge else None

    settle = s["settling_time_s"]
    report(f"{label}: rise time", _f(s["rise_time_s"], unit=" s"), "", None)
    report(f"{label}: settling time (2 %)", _f(settle, unit=" s"), "<= 2 s",
           verdict(settle is not None and settle <= 2.0))
    report(f"{label}: overshoot", _f(s["overshoot"], 100, 2, " %"), "<= 10 %",
           verdict(s["overshoot"] is not None and s["overshoot"] <= 0.10))
    report(f"{label}: steady-state error", _f(s["steady_state_error_m"], 1000, 3, " mm"),
           "<= 0.5 mm", verdict(s["steady_state_error_m"] is not None
                                and s["steady_state_error_m"] <= 0.0005))
    if "truth_steady_state_error_m" in s:
        report(f"{label}: vs ground truth: settling/overshoot/SSE",
               f"{_f(s['truth_settling_time_s'], digits=2, unit=' s')}/"
               f"{_f(s['truth_overshoot'], 100, 1, ' %')}/"
               f"{_f(s['truth_steady_state_error_m'], 1000, 3, ' mm')}", "", None)


def histogram(deviations_s: np.ndarray, title: str) -> None:
    """A text histogram of |period - 10 ms|, log-spaced bins (ms)."""
    edges = np.array([0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, np.inf])
    counts, _ = np.histogram(deviations_s * 1000, bins=edges)
    total = max(1, counts.sum())
    print(f"    {title}: |period - 10 ms|, {len(deviations_s)} periods")
    for lo, hi, c in zip(edges[:-1], edges[1:], counts, strict=True):
        bar = "#" * int(round(50 * c / total))
        hi_text = "inf" if not np.isfinite(hi) else f"{hi:g}"
        print(f"    {lo:>6g} - {hi_text:<4s} ms {c:6d} {bar}")


def bare_loop(seconds: float, period: float = 0.01, spin: float = pc.SPIN_S) -> np.ndarray:
    """Tick times of a fixed-rate loop that does nothing (the machine's own jitter)."""
    n = int(seconds / period)
    ticks = np.empty(n)
    start = time.monotonic()
    for k in range(n):
        due = start + k * period
        left = due - time.monotonic()
        if left > spin:
            time.sleep(left - spin)
        while time.monotonic() < due:
            pass
        ticks[k] = time.monotonic()
    return ticks


def _load_average() -> str:
    try:
        return Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        return "?"


def bench_pi_virtual(out: Path) -> None:
    print("\nPI on the simulated sperling arm: a 10 mm pull of tendon 1 (counters measured)")
    r = run_step("sim://sperling-arm?seed=1&clock=virtual", out / "pi-virtual.h5")
    report_step(r.summary, "virtual time")
    _plot(r, out / "pi-virtual.png")


def bench_pi_realtime(out: Path, realtime_s: float) -> None:
    print(f"\nThe same in real time, {realtime_s:g} s of loop, and a bare loop beside it "
          f"(load average {_load_average()})")
    base1 = bare_loop(realtime_s / 2)
    r = run_step("sim://sperling-arm?seed=1", out / "pi-realtime.h5", duration=realtime_s)
    base2 = bare_loop(realtime_s / 2)
    s = r.summary
    report_step(s, "real time")
    dev = np.abs(np.diff(r.log["t"]) - 0.01)
    bare = np.abs(np.r_[np.diff(base1), np.diff(base2)] - 0.01)
    report("control loop period jitter p99", f"{s['period_jitter_p99_s'] * 1000:.3f} ms",
           "<= 2 ms", s["period_jitter_p99_s"] <= 0.002)
    report("  ... p50 / max", f"{np.percentile(dev, 50) * 1000:.3f} / {dev.max() * 1000:.2f} ms",
           "", None)
    report("bare loop (machine only) jitter p99 / max",
           f"{np.percentile(bare, 99) * 1000:.3f} / {bare.max() * 1000:.2f} ms", "", None)
    histogram(dev, "PI control loop")
    histogram(bare, "bare loop")
    _jitter_png(dev, bare, out / "jitter.png")


def bench_stretch(out: Path) -> None:
    try:
        from softlab.protocols import calibrate as cp
    except ImportError:
        print("\n(no softlab.numerics.calibration: the stretch-sensor case is skipped)")
        return
    print("\nPI on the calibrated stretch sensors (sperling-cycles, 3rd-order fits): all three "
          "tendons pulled 10 mm")
    url = "sim://sperling-arm?seed=4&clock=virtual"
    protocol = cp.load_protocol(ROOT / "protocols" / "sperling-cycles.toml",
                                {"cycles": 3, "settle_s": 2.0})
    with open_device(url) as dev:
        outcome = cp.run(dev, protocol, out / "calibration-run.h5", force=True, wire=False)
    if outcome.calibration is None:
        print(f"  (calibration failed: {outcome.error or outcome.result.reason})")
        return
    cal = outcome.calibration
    r = run_step("sim://sperling-arm?seed=5&clock=virtual", out / "pi-stretch.h5",
                 measure="stretch", tendons=(0, 1, 2), calibration=cal, duration=4.0)
    report_step(r.summary, "stretch sensors (informational)", judge=False)
    _plot(r, out / "pi-stretch.png")


def _plot(result, path: Path) -> None:
    try:
        from softlab.plots.control import plot_step_response

        plot_step_response(result, path)
    except Exception as exc:  # noqa: BLE001 - a plot is a bonus here
        print(f"  (no plot: {exc})")


def _jitter_png(dev, bare, path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(7, 3.5))
    bins = np.logspace(-3, 2, 51)
    ax.hist(np.maximum(dev * 1000, 1e-3), bins=bins, alpha=0.7, label="PI control loop")
    ax.hist(np.maximum(bare * 1000, 1e-3), bins=bins, alpha=0.5, label="bare loop")
    ax.axvline(2.0, color="k", ls="--", lw=1, label="2 ms")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("|period - 10 ms| (ms)")
    ax.set_ylabel("periods")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- open-loop circle -------------------------------------------------------------------------
def bench_circle(out: Path) -> None:
    print("\nOpen-loop circle (protocols/circle.toml) on the simulated arm, virtual time")
    tr = mv.load_trajectory(ROOT / "protocols" / "circle.toml")
    with open_device("sim://sperling-arm?seed=1&clock=virtual") as dev:
        r = mv.move(dev, out / "circle.h5", tr, force=True)
    s = r.summary
    errors = np.array([p["tracking_error_m"] for p in s["points"]])
    model = np.array([p["model_error_m"] for p in s["points"]])
    report("points reached", f"{s['reached']}/{s['targets']}", "", s["reached"] == s["targets"])
    report("tip tracking RMSE vs ground truth", f"{s['tracking_rmse_m'] * 1000:.3f} mm", "",
           None)
    report("  ... max", f"{errors.max() * 1000:.3f} mm", "", None)
    report("  ... forward model from the counters vs target (RMSE)",
           f"{np.sqrt(np.mean(model**2)) * 1000:.3f} mm", "", None)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=int, default=1_000_000)
    parser.add_argument("--realtime-s", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--no-stretch", action="store_true")
    parser.add_argument("--only", default="",
                        help="comma-separated parts: ik, growing, circle, pi, realtime, stretch")
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench-motion-"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"outputs: {out}")
    only = {x.strip() for x in args.only.split(",") if x.strip()}

    def want(name):
        return not only or name in only

    if want("ik"):
        bench_tendon_ik(args.targets)
    if want("growing"):
        bench_growing_ik()
        bench_growing_sim(out)
    if want("circle"):
        bench_circle(out)
    if want("pi"):
        bench_pi_virtual(out)
    if want("realtime") or want("pi"):
        bench_pi_realtime(out, args.realtime_s)
    if (want("stretch") or want("pi")) and not args.no_stretch:
        bench_stretch(out)
    judged = [m for *_, m in RESULTS if m is not None]
    ok = all(judged)
    print(f"\n{sum(judged)}/{len(judged)} targets met" + ("" if ok else " (see NOT met above)"))
    print(f"histogram: {out / 'jitter.png'}; step responses: {out}/pi-*.png")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
