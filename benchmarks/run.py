"""``make bench``: run every benchmarks/bench_*.py in turn (each prints its own table), the
lab-scale table first (``bench_lab_scale.py``: every figure of docs/performance.md against its
yardstick, measured in the same run).

Figures are ratios against a baseline measured in the same run: this machine is shared and noisy.
``python benchmarks/run.py NAME`` runs only bench_NAME.py (``startup``: ``softlab --help`` and the
time to the first recorded sample as whole processes, against ``python -c pass``).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv: list[str]) -> int:
    wanted = set(argv)
    failures = 0
    # The lab-scale table (issue 23's figures, docs/performance.md) first, then the rest.
    paths = sorted(HERE.glob("bench_*.py"), key=lambda p: (p.stem != "bench_lab_scale", p.name))
    for path in paths:
        name = path.stem.removeprefix("bench_")
        if wanted and name not in wanted:
            continue
        print(f"\n=== {path.name} ===", flush=True)
        failures += subprocess.call([sys.executable, str(path)]) != 0
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
