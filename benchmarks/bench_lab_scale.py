"""Issue 23's table ("fast at lab scale"): every figure against its yardstick, in one run.

    python benchmarks/bench_lab_scale.py [--samples 1000000] [--quick]

Each row is measured here, now, beside the yardstick it is judged by (this machine is shared
and noisy: the ratio in one run is what counts):

* ``estimate big.h5 --model all`` on ``--samples`` samples of the lvpcc-joint (a child
  process, end to end; peak memory is the child's maximum resident set), against the target,
  and the same with ``SOFTLAB_ROD_KERNEL=numpy`` (the rod's numpy path) beside it;
* ``models.rod`` estimate + 10-marker backbone, batched over Sorensen & Killpack's noisy session:
  the compiled kernel (where numba imports; its one-time compile measured apart) against the
  numpy path, and the numpy path against the same code one sample per call (the per-sample
  loop);
* ``record`` of ``sim://lvpcc-joint?clock=virtual`` at 500 Hz, against real time (500
  samples/s), and its session's bytes per sample against the uncompressed writer's
  (``softlab.store.COMPRESSION = None``) on the same recording;
* ``calibrate -p sperling-cycles`` and ``softlab demo`` on the virtual clock, against real time
  (the protocol's own duration) and the target;
* ``softlab --help`` against ``python -c "import typer, rich"``, and ``record --device
  sim://sperling-arm --duration 0.2`` (real clock) beyond its 0.2 s and the simulated board's
  0.5 s boot, against ``python -c "import typer, rich, numpy, h5py"``: medians of 3 runs.

Child processes run with ``PYTHONDONTWRITEBYTECODE`` unset (a user's install caches bytecode).
``--quick``: 100,000 samples and shorter recordings (a smoke run, not the issue's figures);
``--only estimate,startup``: only those rows.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
SOFTLAB = [sys.executable, "-m", "softlab.cli"]
ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
ENV["COLUMNS"] = "120"
SIM_BOOT_S = 0.5


def _hwm_mb(pid: int) -> float:
    """The process's peak resident memory so far (VmHWM of /proc/PID/status), MB."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def child(args: list[str], cwd=ROOT, env: dict | None = None) -> tuple[float, float]:
    """(wall seconds, peak resident MB) of one child process, which must succeed.

    The peak is the child's own VmHWM (its address space after exec), read every 20 ms until
    it exits (the last reading is at most 20 ms before the end). ``ru_maxrss`` would not do:
    a child started from this process inherits this process's high-water mark at exec.
    """
    with tempfile.TemporaryFile("w+") as log:
        start = time.perf_counter()
        proc = subprocess.Popen(args, cwd=cwd, env={**ENV, **(env or {})},
                                stdout=subprocess.DEVNULL, stderr=log, text=True)
        peak = float("nan")
        while proc.poll() is None:
            now = _hwm_mb(proc.pid)
            if now == now:
                peak = now if peak != peak else max(peak, now)
            time.sleep(0.02)
        took = time.perf_counter() - start
        log.seek(0)
        err = log.read()
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, args))} failed: {err.strip()[-400:]}")
    return took, peak


def median_time(args: list[str], runs: int = 3) -> float:
    return statistics.median(child(args)[0] for _ in range(runs))


def row(rows, what, value, unit, yardstick, ratio, target, ok):
    rows.append((what, value, unit, yardstick, ratio, target, ok))


def estimate_rows(rows, folder: Path, samples: int) -> None:
    path = folder / "big.h5"
    # The file is written by a child too: a child forked from a process holding the file's
    # arrays would count them in its own peak memory.
    child([sys.executable, "-c", f"import sys; sys.path.insert(0, {str(HERE)!r}); "
           f"from bench_estimate import big_file; from pathlib import Path; "
           f"big_file(Path({str(path)!r}), {samples})"])
    command = [*SOFTLAB, "estimate", str(path), "--model", "all", "--json"]
    took, peak = child(command)
    # The same with the rod on its numpy path (the compiled kernel is softlab[fast]'s).
    numpy_took, numpy_peak = child(command, env={"SOFTLAB_ROD_KERNEL": "numpy"})
    kernel = "compiled rod kernel" if importlib.util.find_spec("numba") else "numpy rod"
    row(rows, f"estimate big.h5 --model all, {samples:,} samples ({kernel})", took, "s",
        "target 10 s", took / 10.0, "<= 10 s", took <= 10.0)
    row(rows, "  its peak memory", peak, "MB", "target 500 MB", peak / 500.0, "<= 500 MB",
        peak <= 500.0)
    row(rows, "  the same, SOFTLAB_ROD_KERNEL=numpy", numpy_took, "s", f"default {took:.1f} s",
        numpy_took / took, "", True)
    row(rows, "  its peak memory", numpy_peak, "MB", f"default {peak:.0f} MB", numpy_peak / peak,
        "", True)


def rod_rows(rows) -> None:
    from bench_estimate import PROTOCOL, synthetic

    from softlab.device.sim.lvpcc_joint import LVPCCJoint
    from softlab.models import rod
    from softlab.protocols import configurations as conf
    from softlab.rigs import load_rig

    rig = load_rig("lvpcc-joint")
    plant = LVPCCJoint(rig, np.random.default_rng(0), noise=0)
    rows_ = plant.shape_values(conf.draw_efforts(conf.load_spec(PROTOCOL), rig))
    data, _, _ = synthetic(rig, rows_, 200, 1.0)
    g = rig.geometry
    h, r, p1, p2 = (g[k] for k in ("length_m", "sensor_offset_m", "sensor1_fraction_ratio",
                                   "sensor2_fraction_ratio"))
    fractions = np.array(g["marker_positions_m"]) / h
    m1, m2, al = data["string_length1"], data["string_length2"], data["tip_angle"]

    def rate(kernel: str, clock=time.perf_counter) -> float:
        rod.KERNEL = kernel
        best = np.inf
        for _ in range(3):
            start = clock()
            e = rod.estimate(m1, m2, al, h, r, p1, p2)
            rod.backbone(e, h, fractions)
            best = min(best, clock() - start)
        return len(m1) / best

    def cpu_rate(kernel: str) -> float:
        """Samples per CPU second on one thread (the kernel's blocks held to one): what a
        loaded machine's wall clock hides."""
        threads = rod.KERNEL_BLOCK
        rod.KERNEL_BLOCK = 1 << 40
        try:
            return rate(kernel, time.process_time)
        finally:
            rod.KERNEL_BLOCK = threads

    chosen = rod.KERNEL
    try:
        numpy_rate = rate("numpy")
        picks = np.linspace(0, len(m1) - 1, 200).astype(int)
        start = time.perf_counter()
        for i in picks:
            rod.backbone(rod.estimate(m1[i], m2[i], al[i], h, r, p1, p2), h, fractions)
        loop = len(picks) / (time.perf_counter() - start)
        compiled = importlib.util.find_spec("numba") is not None
        if compiled:
            rod.KERNEL = "numba"        # the one-time compile, measured on its own
            start = time.perf_counter()
            rod.backbone(rod.estimate(m1[:64], m2[:64], al[:64], h, r, p1, p2), h, fractions)
            compile_s = time.perf_counter() - start
            kernel_rate = rate("numba")
            kernel_cpu, numpy_cpu = cpu_rate("numba"), cpu_rate("numpy")
    finally:
        rod.KERNEL = chosen
    if compiled:
        row(rows, f"models.rod estimate + backbone, batched ({len(m1):,}), compiled kernel",
            kernel_rate, "samples/s", f"numpy path {numpy_rate:,.0f}/s",
            kernel_rate / numpy_rate, ">= 200,000/s", kernel_rate >= 2e5)
        row(rows, "  the same per CPU second, one thread", kernel_cpu, "samples/s",
            f"numpy path {numpy_cpu:,.0f}/s", kernel_cpu / numpy_cpu, "", True)
        row(rows, "  the kernel's one-time compile (numba import included)", compile_s, "s",
            "", float("nan"), "", True)
    row(rows, f"models.rod estimate + backbone, batched ({len(m1):,}), numpy path", numpy_rate,
        "samples/s", f"per-sample loop {loop:,.0f}/s", numpy_rate / loop, ">= 200,000/s",
        numpy_rate >= 2e5)


def record_rows(rows, folder: Path, seconds: float) -> None:
    from softlab import store
    from softlab.device import open_device
    from softlab.protocols.record import record

    sizes = {}
    # The size with deflate 1 + shuffle (docs/format.md; store.COMPRESSION is off by default).
    for label, setting in (("none", None), ("chosen", ("gzip", 1))):
        chosen = store.COMPRESSION
        store.COMPRESSION = setting
        try:
            path = folder / f"rec-{label}.h5"
            with open_device("sim://lvpcc-joint?clock=virtual&seed=3") as dev:
                start = time.perf_counter()
                result = record(dev, path, seconds, 500.0, force=True)
                took = time.perf_counter() - start
        finally:
            store.COMPRESSION = chosen
        sizes[label] = (path.stat().st_size / result.samples, result.samples / took)
    per, rate = sizes["chosen"][0], sizes["none"][1]     # the rate: the default writer
    row(rows, f"record sim://lvpcc-joint?clock=virtual, 500 Hz, {seconds:g} s", rate,
        "samples/s", "real time 500/s", rate / 500.0, ">= 100,000/s", rate >= 1e5)
    row(rows, "  session size, that recording, deflate 1 + shuffle", per, "B/sample",
        f"uncompressed {sizes['none'][0]:.0f} B", per / sizes["none"][0], "<= 120 B",
        per <= 120)


def calibrate_row(rows, folder: Path) -> None:
    out, session = folder / "cal.h5", folder / "cal-session.h5"
    took, _ = child([*SOFTLAB, "calibrate", "-p", "sperling-cycles", "--device",
                     "sim://sperling-arm?clock=virtual&seed=1", "-o", str(out), "--session",
                     str(session), "--force", "--json"])
    with_json = subprocess.run([*SOFTLAB, "inspect", str(session), "--json"], cwd=ROOT,
                               env=ENV, capture_output=True, text=True)
    protocol_s = float("nan")
    if with_json.returncode == 0:
        summary = json.loads(with_json.stdout)
        protocol_s = float(summary.get("duration_s") or np.nan)
    ratio = protocol_s / took
    row(rows, "calibrate -p sperling-cycles, virtual clock", took, "s",
        f"protocol {protocol_s:.0f} s", ratio, ">= 150x real time", ratio >= 150)


def demo_row(rows, folder: Path) -> None:
    took, _ = child([*SOFTLAB, "demo", "--clock", "virtual", "--force"], cwd=folder)
    row(rows, "softlab demo --clock virtual", took, "s", "target 8 s", took / 8.0, "<= 8 s",
        took <= 8.0)


def startup_rows(rows, folder: Path) -> None:
    help_s = median_time([*SOFTLAB, "--help"])
    floor = median_time([sys.executable, "-c", "import typer, rich"])
    row(rows, "softlab --help", help_s, "s", f"import typer, rich {floor:.3f} s",
        help_s / floor, "<= 1.5x", help_s / floor <= 1.5)
    out = folder / "short.h5"
    rec = median_time([*SOFTLAB, "record", "--device", "sim://sperling-arm", "--duration",
                       "0.2", "-o", str(out), "--force"])
    floor2 = median_time([sys.executable, "-c", "import typer, rich, numpy, h5py"])
    beyond = rec - 0.2 - SIM_BOOT_S
    row(rows, "record sim://sperling-arm 0.2 s, beyond 0.2 s + 0.5 s boot", beyond, "s",
        f"import typer, rich, numpy, h5py {floor2:.3f} s", beyond / floor2, "<= 2x",
        beyond / floor2 <= 2.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--record-seconds", type=float, default=200.0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", default="", help="comma-separated rows to measure: estimate, "
                    "rod, record, calibrate, demo, startup (default: all)")
    args = ap.parse_args(argv)
    only = {x.strip() for x in args.only.split(",") if x.strip()}

    def want(name: str) -> bool:
        return not only or name in only

    if args.quick:
        args.samples, args.record_seconds = 100_000, 20.0
    load = os.getloadavg()
    rows: list = []
    with tempfile.TemporaryDirectory(prefix="bench-lab-scale-") as tmp:
        folder = Path(tmp)
        for name, measure in (("estimate", lambda: estimate_rows(rows, folder, args.samples)),
                              ("rod", lambda: rod_rows(rows)),
                              ("record", lambda: record_rows(rows, folder,
                                                             args.record_seconds)),
                              ("calibrate", lambda: calibrate_row(rows, folder)),
                              ("demo", lambda: demo_row(rows, folder)),
                              ("startup", lambda: startup_rows(rows, folder))):
            if want(name):
                measure()
    print(f"{platform.node()}: {os.cpu_count()} CPUs, {platform.processor() or platform.machine()}"
          f", Python {platform.python_version()}; load average before "
          f"{', '.join(f'{x:.1f}' for x in load)}, after "
          f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}\n")
    print("| what | measured | yardstick (same run) | ratio | target | met |\n"
          "|---|---|---|---|---|---|")
    for what, value, unit, yardstick, ratio, target, ok in rows:
        shown = f"{value:,.0f} {unit}" if value >= 100 else f"{value:.3g} {unit}"
        if not target:      # a figure stated beside a row, judged by no target of its own
            stated = f"{ratio:.2f}x" if ratio == ratio else ""
            print(f"| {what} | {shown} | {yardstick} | {stated} | | |")
            continue
        print(f"| {what} | {shown} | {yardstick} | {ratio:.2f}x | {target} | "
              f"{'yes' if ok else 'no'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
