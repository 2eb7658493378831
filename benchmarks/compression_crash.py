"""Why compressing while recording lost files to SIGKILL (docs/format.md, "Compression").

    .venv/bin/python benchmarks/compression_crash.py [N]

Records ``sim://sperling-arm`` at 200 Hz in real time the way softlab first compressed:
every numeric dataset with shuffle + deflate 1 *while recording* (no copy at close), kills the
recorder with SIGKILL 0.5 to 4 s after its partial file appears, then reads every dataset of
the partial file whole (every chunk decompressed). Two arms, taking turns:

* ``reuse``: HDF5's default file-space handling (space freed when a compressed chunk moves is
  reused for the next chunks written);
* ``no-reuse``: the same, with freed space never reused (``fs_strategy="none"``).

If the no-reuse arm never fails where the reuse arm does, the failures come from chunks
written into space still named by the file's (stale) chunk index: what closing the window by
never rewriting a chunk during the run (softlab's compression at close) avoids.
"""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py

ROOT = Path(__file__).resolve().parent.parent

CHILD = r"""
import sys
import h5py
import numpy as np
from softlab import store
path, arm, seed = sys.argv[1], sys.argv[2], int(sys.argv[3])
store.COMPRESSION = None                       # no copy at close: compressed while recording
def _dataset(self, group, name, dtype, unit, chunk, description=""):
    f = {}
    if np.dtype(dtype).kind in "uif":
        f = dict(compression="gzip", compression_opts=1, shuffle=True)
    ds = group.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype,
                              chunks=(chunk,), **f)
    ds.attrs["units"] = unit
    if description:
        ds.attrs["description"] = description
    return ds
store.SessionWriter._dataset = _dataset
if arm == "no-reuse":
    real = h5py.File
    def File(name, mode="r", **kw):
        if mode == "w":
            kw["fs_strategy"] = "none"
        return real(name, mode, **kw)
    h5py.File = File
from softlab.device import open_device
from softlab.protocols.record import record
with open_device(f"sim://sperling-arm?seed={seed}") as dev:
    record(dev, path, 60.0, 200.0)
"""


def read_all(path: Path) -> str:
    """'ok', or which datasets (or the file) HDF5 cannot read whole."""
    bad: list[str] = []
    try:
        with h5py.File(path, "r") as f:
            def visit(name, obj):
                if isinstance(obj, h5py.Dataset):
                    try:
                        obj[()]
                    except (OSError, RuntimeError, ValueError):
                        bad.append(name)
            f.visititems(visit)
    except OSError as exc:
        return f"does not open ({' '.join(str(exc).split())[:60]})"
    return "ok" if not bad else f"unreadable {', '.join(bad[:3])}"


def main(n: int = 24) -> int:
    rng = random.Random(11)
    failed = {"reuse": 0, "no-reuse": 0}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(n):
            for arm in failed:
                path = Path(tmp) / f"{arm}{i}.h5"
                part = path.with_name(path.name + ".part")
                child = subprocess.Popen([sys.executable, "-c", CHILD, str(path), arm, str(i)],
                                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                         cwd=ROOT)
                while not part.exists():
                    time.sleep(0.005)
                wait = 0.5 + 3.5 * rng.random()
                time.sleep(wait)
                child.send_signal(signal.SIGKILL)
                child.wait()
                result = read_all(part)
                failed[arm] += result != "ok"
                print(f"kill {i + 1:2d} {arm:8} at {wait:.2f} s: {result}", flush=True)
                part.unlink()
    for arm, count in failed.items():
        print(f"{arm}: {count} of {n} killed files not readable whole")
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1]) if len(sys.argv) > 1 else 24))
