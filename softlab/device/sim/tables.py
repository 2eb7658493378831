"""Precomputed tables of the simulated plants (issue 11, start-up): shipped, cached or computed.

A plant whose construction solves a batch of statics (the sperling-arm's rod table, the growing
robot's body table) ships the table of its built-in rig as a small ``.npz`` beside its module
(package data), keyed by a SHA-256 of exactly the inputs of the computation (floats bit for bit,
as ``float.hex``) and the table's format version. Any other key (a rig file with its own
geometry) is computed and cached in the user's cache folder (``$XDG_CACHE_HOME/softlab`` or
``~/.cache/softlab``), written to a temporary file beside the target and renamed; any OSError
there only means "not cached". A file that is missing, damaged or made for another key is
recomputed, never an error.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np


def table_key(kind: str, fmt: int, inputs, constants=()) -> str:
    """SHA-256 of a table's kind, format version, inputs and the module constants it uses."""
    def exact(x):
        if isinstance(x, float | np.floating):
            return float(x).hex()
        return int(x) if isinstance(x, np.integer) else x

    spec = {"kind": kind, "format": int(fmt), "inputs": [exact(x) for x in inputs],
            "constants": [exact(x) for x in constants]}
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()


def read_table(path: Path, key: str) -> dict[str, np.ndarray] | None:
    """The arrays at ``path`` if the file is there, readable and made for ``key``; else None."""
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {name: f[name] for name in f.files}
        ok = str(data["key"]) == key
    except Exception:  # noqa: BLE001 - missing, unreadable or damaged: compute it instead
        return None
    return data if ok else None


def write_table(path: Path, data: dict[str, np.ndarray]) -> bool:
    """Write atomically (a temporary file beside ``path``, then renamed); False on any OSError."""
    import tempfile

    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
        os.fchmod(fd, 0o644)                               # mkstemp makes it 0600
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **data)
        os.replace(tmp, path)
        return True
    except BaseException as exc:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
        if isinstance(exc, OSError):
            return False
        raise


def cache_dir() -> Path:
    """The user's cache folder for computed tables: ``$XDG_CACHE_HOME/softlab`` or
    ``~/.cache/softlab``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "softlab"


def load_table(kind: str, key: str, shipped: Path,
               compute: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The table for ``key``: the one shipped at ``shipped`` (the built-in rig's), else the
    user's cached one, else ``compute()`` (with ``key`` stored in it), cached when it can be."""
    data = read_table(shipped, key)
    if data is None:
        cached = cache_dir() / f"{kind}-table-{key[:32]}.npz"
        data = read_table(cached, key)
        if data is None:
            data = {**compute(), "key": np.array(key)}
            write_table(cached, data)
    return data


def table_command(module: str, description: str, path: Path, compute: Callable[[], dict],
                  argv: list[str] | None = None) -> int:
    """``python -m MODULE --write-table [-o PATH]``: recompute a built-in rig's table and write
    it (atomically) where the package ships it."""
    import argparse

    ap = argparse.ArgumentParser(prog=f"python -m {module}", description=description)
    ap.add_argument("--write-table", action="store_true",
                    help=f"recompute the built-in rig's table into {path.name}")
    ap.add_argument("-o", "--output", type=Path, default=path)
    args = ap.parse_args(argv)
    if not args.write_table:
        ap.print_help()
        return 2
    if not write_table(Path(args.output), compute()):
        raise SystemExit(f"could not write {args.output}")
    print(args.output)
    return 0


def last_call_cache(method: Callable) -> Callable:
    """A one-entry cache for a method of float arrays: a call whose arguments equal the
    previous call's bit for bit (dtype, shape and bytes: ``-0.0`` is not ``0.0``, a NaN is
    its payload) returns the previous result, else the method runs and its result is kept.

    For a computation that is a pure function of its arguments, so every bit is kept (the
    cached result is the one the method returned). The arrays of a kept result are made
    read-only: a caller that would write into them raises instead of changing the next
    call's result. Meant for ``BicubicTable._basis`` (``softlab.device.sim.sperling_arm``),
    whose statics evaluate the same point set several times in a row (the tip and the
    sensors' lengths at one set of tensions, the last residual of a solve).
    """
    slot = f"_last_call_{method.__name__}"

    def cached(self, *arrays):
        key = tuple((a.dtype.str, a.shape, a.tobytes())
                    for a in (np.asarray(x) for x in arrays))
        last = self.__dict__.get(slot)
        if last is not None and last[0] == key:
            return last[1]
        result = _read_only(method(self, *arrays))
        self.__dict__[slot] = (key, result)
        return result

    cached.__name__ = method.__name__
    cached.__doc__ = method.__doc__
    cached.uncached = method
    return cached


def _read_only(value):
    if isinstance(value, np.ndarray):
        value.setflags(write=False)
    elif isinstance(value, tuple):
        for v in value:
            _read_only(v)
    return value
