"""The speed figures the tests used to assert on the wall clock (issue 17), as ratios.

Run: ``python benchmarks/bench_checks.py [--repeats 5]``. A test checks that the work completes
and is right; how fast it is belongs here, measured against a baseline in the same run (this
machine is shared and noisy: an absolute time says more about the neighbours than the code).

The baseline is one **machine unit**: the best time of a fixed numpy workload (sorting 1 M
seeded random floats), measured before and after the figures; each figure is printed in
seconds and in machine units, and judged in machine units. The targets are the old tests'
wall-clock limits divided by the machine unit of the development machine (``QUIET_UNIT_S``,
measured with this script there), so a slower machine's limits stretch with it:

1. CC tendon IK on 100,000 targets, vectorized (was: < 1 s in tests/test_ik.py); also the ratio
   to the same targets solved one at a time (the vectorization itself: >= 50 x);
2. growing-robot IK, one target at a time: the median solve (was: < 5 ms);
3. the calibrate command's demo step in virtual time (was: < 5 s in
   tests/test_calibration_cli.py).

Exits 1 if a target is missed.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: The reference machine unit (s): this script on the 2-core development machine (2026-12-19,
#: 34.2 ms best of 5, then 34.8 ms after the figures, load average about 5). There the demo
#: step took 8.2 s (240 units) against the old test's 5 s: the target is the old limit, kept.
QUIET_UNIT_S = 0.034
RESULTS: list[bool] = []


def best_of(function, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def machine_unit(repeats: int) -> float:
    """The best time (s) of the fixed workload: sort 1 M seeded random floats."""
    x = np.random.default_rng(0).random(1_000_000)
    return best_of(lambda: np.sort(x), repeats)


def report(name: str, seconds: float, unit: float, limit_s: float | None = None) -> None:
    ratio = seconds / unit
    if limit_s is None:
        print(f"  {name:50s} {seconds:10.4f} s {ratio:9.2f} units")
        return
    target = limit_s / QUIET_UNIT_S
    met = ratio <= target
    RESULTS.append(met)
    print(f"  {name:50s} {seconds:10.4f} s {ratio:9.2f} units  <= {target:.1f}  "
          f"{'met' if met else 'NOT met'}", flush=True)


def bench_tendon_ik(unit: float, repeats: int) -> None:
    from softlab.models import cc, ik
    from softlab.rigs import load_rig

    arm = ik.TendonArm.from_rig(load_rig("sperling-arm"))
    rng = np.random.default_rng(3)
    n = 100_000
    ell = rng.uniform(0.15, 0.2, n)
    kappa = rng.uniform(0.0, 1.5, n) / ell
    xyz = cc.tip(kappa, rng.uniform(-np.pi, np.pi, n), ell)
    vectorized = best_of(lambda: arm.solve(xyz, check=False), repeats)
    report("tendon IK, 100k targets vectorized", vectorized, unit, limit_s=1.0)
    few = xyz[:200]
    one_by_one = best_of(lambda: [arm.solve(p[None, :], check=False) for p in few], 2)
    speedup = (one_by_one / len(few)) / (vectorized / n)
    met = speedup >= 50
    RESULTS.append(met)
    print(f"  {'tendon IK, vectorized vs one at a time':50s} {speedup:10.0f} x"
          f"{'':16s}>= 50 x  {'met' if met else 'NOT met'}")


def bench_growing_ik(unit: float) -> None:
    from softlab.models import ik
    from softlab.rigs import load_rig

    robot = ik.GrowingRobot.from_rig(load_rig("growing-robot"))
    target = robot.forward(np.array([0.9]), np.array([1.1]))
    robot.solve(target)  # the one-time checks
    times = []
    for _ in range(50):
        start = time.perf_counter()
        robot.solve(target)
        times.append(time.perf_counter() - start)
    report("growing IK, one target (median of 50)", statistics.median(times), unit,
           limit_s=5e-3)


def bench_calibrate_demo(unit: float, repeats: int) -> None:
    from rich.console import Console

    from softlab.commands import DemoContext
    from softlab.commands.calibrate import demo_step

    def once():
        with tempfile.TemporaryDirectory() as tmp:
            ctx = DemoContext(output_dir=Path(tmp), clock="virtual",
                              console=Console(file=None, quiet=True))
            demo_step(ctx)

    report("calibrate demo step (virtual time)", best_of(once, min(repeats, 3)), unit,
           limit_s=5.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    unit = machine_unit(args.repeats)
    print(f"machine unit (sort 1 M floats, best of {args.repeats}): {unit * 1e3:.1f} ms "
          f"(reference: {QUIET_UNIT_S * 1e3:.1f} ms)")
    bench_tendon_ik(unit, args.repeats)
    bench_growing_ik(unit)
    bench_calibrate_demo(unit, args.repeats)
    after = machine_unit(args.repeats)
    print(f"machine unit again: {after * 1e3:.1f} ms (the load changed by "
          f"{(after / unit - 1) * 100:+.0f} % during the run)")
    return 0 if all(RESULTS) else 1


if __name__ == "__main__":
    sys.exit(main())
