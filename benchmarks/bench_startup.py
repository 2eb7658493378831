"""Start-up benchmark (issue 11): each figure is a whole process, against ``python -c pass``.

    python benchmarks/bench_startup.py [--runs 5]

1. ``python -c pass`` (the interpreter's own start-up, the baseline),
2. ``softlab --help`` (target <= 0.4 s),
3. time to the first sample of ``softlab record`` from ``sim://sperling-arm`` (real clock), from
   the process's start to the first sample's arrival (the session's ``created_utc`` plus the
   sample's ``host_time``; target <= 1 s). It includes the simulated board's 0.5 s boot after
   the port opens (an Uno resets then, and the rig says ``reset_on_open``) and the
   sperling-arm twin's rod table (shipped with the package: ``sperling_arm_table.npz``),
   and, for scale, the same process to its exit (a 0.01 s recording: one sample),
4. ``softlab record --duration 1`` (real clock), start to exit, for scale (1 s of it recording).

Each is run ``--runs`` times; the first run (the coldest this machine allows without dropping
the page cache of a shared machine), the median and the median minus the baseline are printed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGETS = {"softlab --help": 0.4, "record: first sample": 1.0}
SIM_BOOT_S = 0.5  # the simulated board's boot after a reset (device/sim/board.py, boot_s)


def _time(cmd: list[str], cwd: str) -> tuple[float, float]:
    """(seconds to exit, wall-clock start) of one process."""
    # An empty user cache: a table that is not shipped would be computed in the first run
    # (and read from this cache after it), never taken from an earlier session's cache.
    # PYTHONDONTWRITEBYTECODE off: a user's install caches bytecode (with it, every start
    # compiles every module: ~0.25 s more for softlab's commands alone).
    env = {**{k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"},
           "COLUMNS": "100", "XDG_CACHE_HOME": str(Path(cwd) / "cache")}
    wall = time.time()
    start = time.perf_counter()
    done = subprocess.run(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True)
    elapsed = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: {done.stderr.strip()[-300:]}")
    return elapsed, wall


def _first_sample(path: str, wall_start: float) -> float:
    """Seconds from the process's start to the arrival of the session's first sample."""
    import datetime as dt

    import h5py

    with h5py.File(path, "r") as f:
        created = dt.datetime.fromisoformat(f.attrs["created_utc"].replace("Z", "+00:00"))
        host = float(f["samples/host_time"][0])
    return created.timestamp() + host - wall_start


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args(argv)
    softlab = [sys.executable, "-m", "softlab.cli"]
    load_before = os.getloadavg() if hasattr(os, "getloadavg") else None
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "run.h5")
        cases = {
            "python -c pass": [sys.executable, "-c", "pass"],
            "softlab --help": [*softlab, "--help"],
            "record 0.01 s, to exit": [*softlab, "record", "-d", "sim://sperling-arm",
                                     "--duration", "0.01", "--rate", "100", "-o", out,
                                     "--force", "--no-wire"],
            "record --duration 1": [*softlab, "record", "-d", "sim://sperling-arm",
                                    "--duration", "1", "-o", out, "--force"],
        }
        times: dict[str, list[float]] = {name: [] for name in cases}
        times["record: first sample"] = []
        for _ in range(args.runs):  # interleaved: a busy moment hits every case alike
            for name, cmd in cases.items():
                elapsed, wall = _time(cmd, tmp)
                times[name].append(elapsed)
                if name == "record 0.01 s, to exit":
                    times["record: first sample"].append(_first_sample(out, wall))
    base = statistics.median(times["python -c pass"])
    print(f"{'process':<24}{'first':>9}{'median':>9}{'- pass':>9}{'target':>9}")
    ok = True
    for name, ts in times.items():
        med = statistics.median(ts)
        target = TARGETS.get(name)
        mark = ""
        if target is not None:
            mark = f"{target:>8.2f}{' ok' if med <= target else ' MISSED'}"
            ok &= med <= target
        print(f"{name:<24}{ts[0]:>8.3f}s{med:>8.3f}s{med - base:>8.3f}s{mark}")
    first = statistics.median(times["record: first sample"])
    print(f"({args.runs} runs each, interleaved; all figures are whole processes; the first "
          f"sample less the simulated board's {SIM_BOOT_S:g} s boot: {first - SIM_BOOT_S:.3f} s)")
    if hasattr(os, "getloadavg"):  # a shared machine: say how busy it was
        print("load average before / after: " + " / ".join(
            ", ".join(f"{x:.2f}" for x in load) for load in (load_before, os.getloadavg())))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
