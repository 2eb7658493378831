"""What the file-safety checks of issue 20 cost, as ratios measured in the same run.

    .venv/bin/python benchmarks/file_safety.py

* opening a session with every check (regular file, not in use, self-contained: no external
  link, external storage or virtual dataset, depth and names; the session structure) against a
  bare ``h5py.File(path, "r")`` of the same file, for the shipped replays;
* loading a trained random-forest contact model with its internals validated against skops'
  load alone;
* a partial file created exclusively (``O_EXCL | O_NOFOLLOW``, locked, inode checked before
  it is removed) against a plain ``open(..., "w")``, write, close and unlink.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from softlab.store import PartialOutput, SessionReader

ROOT = Path(__file__).resolve().parent.parent
REPLAYS = sorted((ROOT / "data" / "replays").glob("*.h5"))


def _best(fn, repeat: int = 7, number: int = 20) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - start) / number)
    return min(times)


def sessions() -> None:
    for path in REPLAYS:
        def bare(path=path):
            with h5py.File(path, "r") as f:
                f.attrs.get("format")

        def checked(path=path):
            with SessionReader(path) as r:
                r.attr("format")

        b, c = _best(bare), _best(checked)
        print(f"open {path.name:24s} bare {b * 1e3:6.2f} ms  checked {c * 1e3:6.2f} ms  "
              f"ratio {c / b:4.1f}")


def model() -> None:
    import skops.io

    from softlab.formats.contact_model import (
        MODEL_FORMAT,
        MODEL_FORMAT_VERSION,
        TRUSTED_TYPES,
        check_pipeline,
        load_model,
    )
    from softlab.numerics import contact

    rng = np.random.default_rng(0)
    x = rng.normal(size=(2400, len(contact.FEATURES)))
    y = np.array(contact.LABELS)[np.arange(2400) % 12]
    pipeline = contact.make_pipeline("rf").fit(x, y)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "m.skops"
        skops.io.dump({"format": MODEL_FORMAT, "format_version": MODEL_FORMAT_VERSION,
                       "pipeline": pipeline, "features": list(contact.FEATURES),
                       "labels": [str(c) for c in pipeline.classes_],
                       "spheres": {"disc2": [0.0, 0.0, 0.0, 0.01]}}, path)
        trusted = [t for t in skops.io.get_untrusted_types(file=path) if t in TRUSTED_TYPES]
        bare = _best(lambda: skops.io.load(path, trusted=trusted), repeat=3, number=2)
        check = _best(lambda: check_pipeline(pipeline, len(contact.FEATURES), path),
                      repeat=3, number=2)
        full = _best(lambda: load_model(path), repeat=3, number=2)
    print(f"rf model (50 trees): skops load {bare * 1e3:.0f} ms, validation {check * 1e3:.0f} ms "
          f"({check / bare:.2f} of the load), load_model {full * 1e3:.0f} ms")


def partial_files() -> None:
    """Creating, writing and removing a partial file: the store's (O_EXCL | O_NOFOLLOW, flock,
    the inode checked before the removal) against a plain open/write/close/unlink. The commit's
    fsyncs are left out of both: they are the disk's time, not the mechanism's."""
    with tempfile.TemporaryDirectory() as tmp:
        target = Path(tmp) / "out.bin"
        data = b"x" * 4096

        def plain():
            part = target.with_name(target.name + ".tmp")
            with open(part, "wb") as fh:
                fh.write(data)
            part.unlink()

        def exclusive():
            out = PartialOutput(target)
            os.write(out.fd, data)
            out.abort()

        p, e = _best(plain, number=200), _best(exclusive, number=200)
        print(f"partial file 4 KiB (create, write, remove): plain {p * 1e6:.0f} us, "
              f"exclusive+locked+checked {e * 1e6:.0f} us, ratio {e / p:.1f}")


if __name__ == "__main__":
    import sys

    parts = {"sessions": sessions, "model": model, "partial": partial_files}
    for name in sys.argv[1:] or parts:
        parts[name]()
