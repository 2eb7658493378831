"""How many recordings killed with SIGKILL stay readable, and how much each loses.

    .venv/bin/python benchmarks/sigkill_survival.py [N]

Records at 200 Hz in real time, kills the recorder with SIGKILL after 1.5 to 4.5 s, then reads
the partial file it left (``NAME.h5.part``) through ``softlab inspect`` and replay://. Prints
one line per kill and the totals (docs/reliability.md quotes them).
"""

from __future__ import annotations

import datetime as dt
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SOFTLAB = [sys.executable, "-m", "softlab.cli"]


def main(n: int = 16) -> None:
    readable = replayable = 0
    worst = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(n):
            path = Path(tmp) / f"k{i}.h5"
            part = path.with_name(path.name + ".part")
            child = subprocess.Popen([*SOFTLAB, "record", "--device",
                                      f"sim://sperling-arm?seed={i}", "--duration", "60",
                                      "--rate", "200", "-o", str(path)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                     cwd=ROOT)
            while not part.exists():
                time.sleep(0.02)
            time.sleep(1.5 + 3.0 * ((i * 7919) % 100) / 100)
            killed_at = dt.datetime.now(dt.UTC)
            child.send_signal(signal.SIGKILL)
            child.wait()
            res = subprocess.run([*SOFTLAB, "inspect", str(path), "--json"], capture_output=True,
                                 text=True, cwd=ROOT)
            ok = res.returncode == 0
            missing = float("nan")
            if ok:
                readable += 1
                from softlab.store import SessionReader

                with SessionReader(path) as r:
                    stamp = r.attr("created_utc").replace("Z", "+00:00")
                    created = dt.datetime.fromisoformat(stamp)
                    n_rows = r.stream_length("samples")
                    last_t = float(r.stream(columns=["t"])["t"][-1]) if n_rows else 0.0
                missing = (killed_at - created).total_seconds() - last_t
                worst = max(worst, missing)
                again = Path(tmp) / f"r{i}.h5"
                rep = subprocess.run([*SOFTLAB, "record", "--device",
                                      f"replay://{path}?clock=virtual", "--duration", "100",
                                      "-o", str(again)], capture_output=True, text=True, cwd=ROOT)
                replayable += rep.returncode == 0
            summary = json.loads(res.stdout) if ok else {}
            print(f"kill {i + 1:2d}: readable={ok} samples={summary.get('samples')} "
                  f"missing={missing:.2f} s (includes start-up)", flush=True)
            for p in (path, part):
                if p.exists():
                    os.unlink(p)
    print(f"{readable}/{n} killed files readable, {replayable}/{n} replay, worst loss "
          f"{worst:.2f} s")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 16)
