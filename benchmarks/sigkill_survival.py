"""How many recordings killed with SIGKILL stay readable, and how much each loses.

    .venv/bin/python benchmarks/sigkill_survival.py [N]
    .venv/bin/python benchmarks/sigkill_survival.py N --duration 2 --rate 500 \\
        --device sim://lvpcc-joint --kill 0.05-3.5 --pairs --seed 1

Default: records at 200 Hz in real time, kills the recorder with SIGKILL after 1.5 to 4.5 s,
then reads the partial file it left (``NAME.h5.part``) through ``softlab inspect`` and
replay://. Prints one line per kill and the totals (docs/reliability.md quotes them).

``--duration``/``--kill`` make the kill land anywhere in a short run's life: while it
records, while it closes (the compressed copy of docs/format.md is written then) or after it
ended; each line says where (``run``: an incomplete ``.part``; ``close``: a complete
``.part``, the copy beside it or not; ``done``: the file in place). ``--pairs``: two
recorders at once, both killed (the load of the harsher series). ``--in-copy``: every kill
while the compressed copy is being written (0 to HI s after it appears). The kill moment is drawn
uniformly in the ``--kill`` range (seconds after the partial file appears), from ``--seed``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SOFTLAB = [sys.executable, "-m", "softlab.cli"]


def _where(path: Path, part: Path, complete: bool | None) -> str:
    if path.exists():
        return "done"
    return "close" if complete else "run"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("n", nargs="?", type=int, default=16)
    ap.add_argument("--duration", type=float, default=60.0, help="recording length, s")
    ap.add_argument("--rate", type=float, default=200.0, help="sample rate, Hz")
    ap.add_argument("--device", default="sim://sperling-arm")
    ap.add_argument("--kill", default="", help="LO-HI: the kill's range, s after the partial "
                    "file appears (default: 1.5 to 4.5 s, spread evenly)")
    ap.add_argument("--pairs", action="store_true", help="two recorders at once")
    ap.add_argument("--in-copy", action="store_true", help="kill while the compressed copy "
                    "is written: as soon as it appears, then 0 to --kill HI seconds later")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    lo, hi = map(float, args.kill.split("-")) if args.kill else (None, None)
    n = args.n
    readable = replayable = 0
    worst = 0.0
    places: dict[str, int] = {}
    strays = 0
    with tempfile.TemporaryDirectory() as tmp:
        i = 0
        while i < n:
            group = [i, i + 1] if args.pairs and i + 1 < n else [i]
            runs = []
            for k in group:
                path = Path(tmp) / f"k{k}.h5"
                sep = "&" if "?" in args.device else "?"
                child = subprocess.Popen([*SOFTLAB, "record", "--device",
                                          f"{args.device}{sep}seed={k}", "--duration",
                                          f"{args.duration:g}", "--rate", f"{args.rate:g}",
                                          "-o", str(path)],
                                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                         cwd=ROOT)
                runs.append((k, path, path.with_name(path.name + ".part"), child))
            for _, path, part, _ in runs:
                while not part.exists() and not path.exists():
                    time.sleep(0.005)
            if args.in_copy:  # the copy's name: .softlab-PID-HEX.tmp beside the partial file
                while not any(p.name.startswith(".softlab-") for p in Path(tmp).iterdir()):
                    if all(c.poll() is not None for *_, c in runs):
                        break
                    time.sleep(0.001)
                wait = (hi or 0.0) * rng.random()
            else:
                wait = (lo + (hi - lo) * rng.random() if lo is not None
                        else 1.5 + 3.0 * ((i * 7919) % 100) / 100)
            time.sleep(wait)
            killed_at = dt.datetime.now(dt.UTC)
            for _, _, _, child in runs:
                child.send_signal(signal.SIGKILL)
            for _, _, _, child in runs:
                child.wait()
            for k, path, part, _ in runs:
                res = subprocess.run([*SOFTLAB, "inspect", str(path), "--json"],
                                     capture_output=True, text=True, cwd=ROOT)
                ok = res.returncode == 0
                summary = json.loads(res.stdout) if ok else {}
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
                    if not summary.get("complete"):
                        worst = max(worst, missing)
                    again = Path(tmp) / f"r{k}.h5"
                    rep = subprocess.run([*SOFTLAB, "record", "--device",
                                          f"replay://{path}?clock=virtual", "--duration",
                                          "100", "-o", str(again)], capture_output=True,
                                         text=True, cwd=ROOT)
                    replayable += rep.returncode == 0
                    if again.exists():
                        os.unlink(again)
                place = _where(path, part, summary.get("complete"))
                places[place] = places.get(place, 0) + 1
                stray = [p for p in Path(tmp).iterdir() if p.name.startswith(".softlab-")]
                strays += len(stray)
                print(f"kill {k + 1:2d} at {wait:.2f} s ({place}): readable={ok} "
                      f"samples={summary.get('samples')} complete={summary.get('complete')} "
                      f"missing={missing:.2f} s (includes start-up)"
                      + (f" stray copy {stray[0].name}" if stray else ""), flush=True)
                for p in (path, part, *stray):
                    if p.exists():
                        os.unlink(p)
            i += len(group)
    print(f"{readable}/{n} killed files readable, {replayable}/{n} replay, worst loss of an "
          f"incomplete run {worst:.2f} s; killed while {places}; {strays} stray copies; "
          f"load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
