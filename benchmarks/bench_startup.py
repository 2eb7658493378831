"""Start-up benchmark (issue 11): each figure is a whole process, against ``python -c pass``.

    python benchmarks/bench_startup.py [--runs 5]

1. ``python -c pass`` (the interpreter's own start-up, the baseline),
2. ``softlab --help`` (target <= 0.4 s),
3. time to the first sample of ``softlab record`` from ``sim://sperling-arm`` (real clock):
   a recording of 0.01 s at 100 Hz (one sample), process start to exit, an upper bound of the
   time to its first sample (target <= 1 s),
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


def _time(cmd: list[str], cwd: str) -> float:
    env = {**os.environ, "COLUMNS": "100"}
    start = time.perf_counter()
    done = subprocess.run(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True)
    elapsed = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: {done.stderr.strip()[-300:]}")
    return elapsed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args(argv)
    softlab = [sys.executable, "-m", "softlab.cli"]
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "run.h5")
        cases = {
            "python -c pass": [sys.executable, "-c", "pass"],
            "softlab --help": [*softlab, "--help"],
            "record: first sample": [*softlab, "record", "-d", "sim://sperling-arm",
                                     "--duration", "0.01", "--rate", "100", "-o", out,
                                     "--force", "--no-wire"],
            "record --duration 1": [*softlab, "record", "-d", "sim://sperling-arm",
                                    "--duration", "1", "-o", out, "--force"],
        }
        times: dict[str, list[float]] = {name: [] for name in cases}
        for _ in range(args.runs):  # interleaved: a busy moment hits every case alike
            for name, cmd in cases.items():
                times[name].append(_time(cmd, tmp))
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
    print(f"({args.runs} runs each, interleaved; all figures are whole processes)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
