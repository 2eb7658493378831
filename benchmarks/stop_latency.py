"""How long each kind of command takes to stop after SIGTERM, and how it ends.

    .venv/bin/python benchmarks/stop_latency.py [N]

For every case, N times: start the command, wait until it is in the phase named (a fixed
delay after start-up, or its partial file appearing), send SIGTERM, and time the exit. Prints one
line per case: exit codes seen (-15 means "ended by SIGTERM itself", which a shell reports as
143, as it reports exit 143), the worst and median seconds from the signal to the exit
(docs/reliability.md quotes them).
"""

from __future__ import annotations

import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SOFTLAB = [sys.executable, "-m", "softlab.cli"]
V = "sim://sperling-arm?clock=virtual"


def _damaged(folder: Path) -> Path:
    """A small session with 64 zeroed bytes at offset 17,897: HDF5 spins reading it."""
    path = folder / "s.h5"
    subprocess.run([*SOFTLAB, "record", "-d", V, "--duration", "1", "-o", str(path)],
                   check=True, capture_output=True, cwd=ROOT)
    data = bytearray(path.read_bytes())
    data[17897:17897 + 64] = bytes(64)
    bad = folder / "bad.h5"
    bad.write_bytes(data)
    return bad


def _stop_once(argv: list[str], ready, folder: Path) -> tuple[int, float]:
    child = subprocess.Popen([*SOFTLAB, *argv], stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, cwd=folder)
    ready()
    t0 = time.monotonic()
    child.send_signal(signal.SIGTERM)
    child.communicate(timeout=60)
    return child.returncode, time.monotonic() - t0


def main(n: int = 5) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        bad = _damaged(folder)
        replay = str(ROOT / "data" / "replays" / "lvpcc-joint-configs.h5")
        out = folder / "run.h5"

        def after(s):
            return lambda: time.sleep(s)

        def recording():
            part = out.with_name(out.name + ".part")
            while not part.exists():
                time.sleep(0.01)
            time.sleep(1.0)

        cases = {
            "inspect of a damaged file (HDF5 spinning in C)": (["inspect", str(bad)], after(3.0)),
            "estimate --model all (analysis)": (["estimate", replay, "--model", "all"],
                                                after(2.0)),
            "record, the sample loop (real time, 200 Hz)": (
                ["record", "-d", "sim://sperling-arm", "--duration", "60", "--rate", "200",
                 "-o", str(out), "--force"], recording),
        }
        for label, (argv, ready) in cases.items():
            codes, times = [], []
            for _ in range(n):
                code, dt = _stop_once(argv, ready, folder)
                codes.append(code)
                times.append(dt)
            print(f"{label}: exit {sorted(set(codes))}, worst {max(times):.2f} s, median "
                  f"{statistics.median(times):.2f} s over {n}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
