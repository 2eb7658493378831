"""Session files are compressed losslessly with HDF5's own deflate + shuffle (readable by MATLAB
and HDFView without plugins), at close: the file is recorded uncompressed (crash-safe) and a
compressed copy, read back and compared whole, replaces it. Uncompressed files (every file
written before, and ``store.COMPRESSION = None``) read and replay the same."""

from __future__ import annotations

import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from softlab import store
from softlab.device import open_device
from softlab.protocols.record import record
from softlab.store import ColumnSpec, SessionReader, SessionWriter

from .conftest import REPLAYS, ROOT

URL = "sim://lvpcc-joint?clock=virtual&seed=4"
LEVEL = 1


def _datasets(path):
    with h5py.File(path, "r") as f:
        out = {}
        f.visititems(lambda name, obj: out.__setitem__(name, obj) if isinstance(
            obj, h5py.Dataset) else None)
        return {name: (ds[()], ds.compression, ds.compression_opts, ds.shuffle)
                for name, ds in out.items()}


def _record(path, seconds=4.0):
    with open_device(URL) as dev:
        assert record(dev, path, seconds, 500.0).exit_status == "ok"


def _strays(folder):
    return [p.name for p in folder.iterdir() if p.name.startswith(".softlab-")]


def test_a_recording_is_compressed_losslessly(tmp_path, monkeypatch):
    packed, plain = tmp_path / "packed.h5", tmp_path / "plain.h5"
    # On by default since the compression moved to close (issue 23c): was None, off for
    # crash safety while chunks were compressed as they filled.
    assert store.COMPRESSION == ("gzip", LEVEL)
    _record(packed)
    monkeypatch.setattr(store, "COMPRESSION", None)
    _record(plain)
    a, b = _datasets(packed), _datasets(plain)
    # The received bytes' sample lines are stored as the rows they were decoded from
    # (format version 2, issue 23 round 3): rx_rest and rx_lines_* stand for rx_bytes,
    # which comes back whole, bit for bit (tests/test_store_wire.py).
    lines = {"wire/rx_rest", "wire/rx_lines_at", "wire/rx_lines_row"}
    assert set(a) - lines == set(b) - {"wire/rx_bytes"} and lines <= set(a)
    with h5py.File(packed) as f, h5py.File(plain) as g:
        assert store.wire_bytes(f) == g["wire/rx_bytes"][()].tobytes()
    numeric = [n for n, v in a.items() if v[0].dtype.kind in "uif"]
    assert {"samples/t", "truth/marker0_x", "wire/rx_rest"} <= set(numeric)
    for name in numeric:
        data, kind, level, shuffle = a[name]
        assert (kind, level, shuffle) == ("gzip", LEVEL, True), name
        if name in lines:
            continue
        assert b[name][1] is None, name
        np.testing.assert_array_equal(data, b[name][0], err_msg=name)  # bit for bit
        assert data.dtype == b[name][0].dtype, name
    with h5py.File(packed) as f:   # the values: decompressed exactly as they were stored
        rows = f["samples/seq"][()]
    np.testing.assert_array_equal(rows, np.arange(len(rows)))
    assert packed.stat().st_size < 0.6 * plain.stat().st_size
    assert _strays(tmp_path) == []
    with h5py.File(packed) as f:   # 2,000 rows: a stream column keeps its one recorded chunk
        assert f["samples/t"].chunks == (store.STREAM_CHUNK,)


def test_the_copy_shares_chunks_among_threads_only_when_there_are_enough(tmp_path, monkeypatch):
    """The deflate threads start for a dataset of several chunks, never for a short run's."""
    import concurrent.futures

    made = []
    own = concurrent.futures.ThreadPoolExecutor

    def counted(*args, **kwargs):
        made.append(args)
        return own(*args, **kwargs)

    monkeypatch.setattr(concurrent.futures, "ThreadPoolExecutor", counted)
    for rows, pools in ((4096, 0), (8 * 4096, 1)):
        src_path, dst_path = tmp_path / f"src{rows}.h5", tmp_path / f"dst{rows}.h5"
        values = np.random.default_rng(rows).normal(size=rows)
        with h5py.File(src_path, "w") as f:
            f.create_dataset("x", data=values, chunks=(4096,), maxshape=(None,))
        with h5py.File(src_path, "r") as src, h5py.File(dst_path, "w") as dst:
            store.compress_copy(src, dst, ("gzip", LEVEL), threads=2)
        with h5py.File(dst_path, "r") as f:
            np.testing.assert_array_equal(f["x"][()], values)
            assert f["x"].compression == "gzip"
        assert len(made) == pools, rows


def test_every_value_and_attribute_round_trips_exactly(tmp_path):
    """Values a filter could bend (NaN payloads, -0.0, extremes, incompressible noise, int
    limits) and every attribute come back bit for bit and type for type."""
    rng = np.random.default_rng(7)
    n = 10_000
    noise = rng.integers(0, 256, n * 8, dtype=np.uint8).view("f8")  # NaNs of every payload
    special = np.resize(np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 5e-324, 1.7e308]), n)
    cols = {"t": np.arange(n) * 1e-3, "seq": np.arange(n), "board_time": np.arange(n) * 1e-3,
            "host_time": np.full(n, np.nan), "noise": noise, "special": special,
            "count": rng.integers(np.iinfo("i8").min, np.iinfo("i8").max, n)}
    specs = [ColumnSpec("noise", "1"), ColumnSpec("special", "m"),
             ColumnSpec("count", "1", dtype="i8")]
    paths = {}
    for setting in (("gzip", LEVEL), None):
        paths[setting] = tmp_path / f"{'packed' if setting else 'plain'}.h5"
        store_setting = store.COMPRESSION
        store.COMPRESSION = setting
        try:
            with SessionWriter(paths[setting], rig_text="", rig_name="r", device_url="sim://x",
                               device_info={}, protocol="p", params={"a": [1, 2]},
                               streams={"samples": specs}) as w:
                w.set_attrs("samples", note="ünïcode", flag=True, rate=0.1, count=3)
                for lo in range(0, n, 1000):
                    w.append("samples", {k: v[lo:lo + 1000] for k, v in cols.items()})
                w.event(0.5, "phase", name="x")
            assert w.compressed is (setting is not None)
        finally:
            store.COMPRESSION = store_setting
    def attrs(node):
        return {k: (node.attrs.get_id(k).dtype, repr(node.attrs[k])) for k in node.attrs
                if not k.endswith("_utc")}

    with h5py.File(paths[("gzip", LEVEL)]) as a, h5py.File(paths[None]) as b:
        assert a["samples/noise"].compression == "gzip" and b["samples/noise"].compression is None
        # 10,000 rows: four recorded chunks in each of the copy's (deflate shares more)
        assert a["samples/noise"].chunks == (4 * store.STREAM_CHUNK,)
        for k, v in cols.items():
            np.testing.assert_array_equal(a["samples"][k][()].view(np.uint8),
                                          np.asarray(v).view(np.uint8), err_msg=k)
        for path in ("/", "samples", "samples/noise", "samples/count", "events", "events/t"):
            assert attrs(a[path]) == attrs(b[path]), path
        assert attrs(a)["protocol_params"] == (attrs(a)["protocol_params"][0], "'{\"a\": [1, 2]}'")
        assert list(a["events/detail"][()]) == list(b["events/detail"][()])
        assert a["events/detail"].dtype == b["events/detail"].dtype


def test_a_compressed_file_reads_and_replays_from_its_wire_bytes(tmp_path):
    packed = tmp_path / "packed.h5"
    _record(packed, 2.0)
    assert _datasets(packed)["wire/rx_rest"][1] == "gzip"   # was rx_bytes: the lines as rows
    again = tmp_path / "again.h5"
    with open_device(f"replay://{packed}?level=wire") as dev:
        assert record(dev, again, 100.0, 500.0).exit_status == "ok"
    with SessionReader(packed) as r, SessionReader(again) as s:
        assert r.complete and r.summary()["samples"] == 1000
        a, b = r.stream(), s.stream()
        chunks = r.wire_chunks("rx")
    wire = b"".join(c for _, c in chunks)
    assert b"\nIlvpcc-joint," in wire and wire.count(b"\nD") >= 1000  # banner, every sample
    for key in ("seq", "board_time", "string_length1", "tip_angle"):
        np.testing.assert_array_equal(a[key], b[key])


def test_an_old_uncompressed_file_reads_and_replays_into_a_compressed_one(tmp_path,
                                                                           monkeypatch):
    monkeypatch.setattr(store, "COMPRESSION", ("gzip", LEVEL))
    source = REPLAYS / "lvpcc-joint-configs.h5"
    old = _datasets(source)
    assert all(v[1] is None for v in old.values())          # written before compression
    out = tmp_path / "again.h5"
    with open_device(f"replay://{source}?level=wire") as dev:
        assert record(dev, out, 100.0, 100.0).exit_status == "ok"
    new = _datasets(out)
    assert new["samples/seq"][1] == "gzip"
    with SessionReader(source) as r, SessionReader(out) as s:
        a, b = r.stream(), s.stream()
    for key in ("seq", "board_time", "string_length1", "tip_angle"):
        np.testing.assert_array_equal(a[key], b[key])


def test_the_comparison_sees_a_single_changed_bit(tmp_path):
    """The read-back check before the swap is real: one flipped bit, a NaN's payload, an
    attribute's type."""
    plain = tmp_path / "plain.h5"
    x = np.arange(5000.0)
    x[7] = np.nan
    with h5py.File(plain, "w") as f:
        f.create_dataset("x", data=x, chunks=(1000,), maxshape=(None,))
        f.attrs["a"] = "b"
    for change in ("bit", "nan", "attr"):
        copy = tmp_path / f"{change}.h5"
        with h5py.File(plain) as src, h5py.File(copy, "w") as dst:
            store.compress_copy(src, dst, ("gzip", LEVEL))
            assert store.same_content(src, dst)
        with h5py.File(copy, "r+") as f:
            y = f["x"][()]
            if change == "bit":
                y.view(np.uint64)[4321] ^= 1
            elif change == "nan":
                y.view(np.uint64)[7] += 1           # still NaN, another payload
            f["x"][:] = y
            if change == "attr":
                f.attrs["a"] = np.bytes_(b"b")      # the same text, another type
        with h5py.File(plain) as a, h5py.File(copy) as b:
            assert not store.same_content(a, b), change


@pytest.mark.parametrize("failure", [OSError, KeyboardInterrupt])
def test_a_failure_while_compressing_keeps_the_uncompressed_file(tmp_path, monkeypatch,
                                                                  failure):
    """A full disk or a stop signal during the compressed copy: the run's file is published
    as it was recorded (complete, uncompressed), the copy removed; a signal is raised after."""
    def broken(src, dst, setting, threads=None):
        dst.create_group("samples")
        raise failure("no room")

    monkeypatch.setattr(store, "compress_copy", broken)
    path = tmp_path / "run.h5"
    if failure is KeyboardInterrupt:
        with pytest.raises(KeyboardInterrupt):
            _record(path, 1.0)
    else:
        _record(path, 1.0)
    with SessionReader(path) as r:
        assert r.complete and r.stream_length() == 500
        assert r.file["samples/t"].compression is None
    assert _strays(tmp_path) == [] and not store.partial_path(path).exists()


KILLED_IN_COPY = r"""
import os, signal, sys
from softlab import store
from softlab.device import open_device
from softlab.protocols.record import record
real = store._deflate_chunks
calls = []
def dying(raws, size, level):
    calls.append(1)
    if len(calls) == 12:                          # halfway through the copy
        os.kill(os.getpid(), signal.SIGKILL)
    return real(raws, size, level)
store._deflate_chunks = dying
with open_device("sim://lvpcc-joint?clock=virtual&seed=4") as dev:
    record(dev, sys.argv[1], 4.0, 500.0)
"""


def test_sigkill_while_compressing_leaves_the_whole_uncompressed_run(tmp_path):
    path = tmp_path / "killed.h5"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", KILLED_IN_COPY, str(path)], env=env,
                          cwd=ROOT, capture_output=True, timeout=120)
    assert done.returncode == -9, done.stderr
    part = store.partial_path(path)
    assert part.exists() and not path.exists()
    assert len(_strays(tmp_path)) == 1            # the half-written copy, beside it
    with SessionReader(path) as r:                # read through the name the run wrote
        assert r.complete and r.exit_status == "ok"
        seq = r.stream(columns=["seq"])["seq"]
        assert r.file["samples/t"].compression is None
    np.testing.assert_array_equal(seq, np.arange(2000))


def test_the_console_says_when_a_session_was_kept_uncompressed(tmp_path, monkeypatch, cli):
    """The record keeps every sample either way; a copy that failed is said in one warning
    line, and a compressed session gets none."""
    args = ("record", "-d", "sim://sperling-arm?clock=virtual", "--duration", "0.5")
    fine = cli(*args, "-o", tmp_path / "fine.h5")
    assert fine.code == 0 and "uncompressed" not in fine.err

    def broken(src, dst, setting, threads=None):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(store, "compress_copy", broken)
    kept = cli(*args, "-o", tmp_path / "kept.h5")
    assert kept.code == 0, kept
    warning = [line for line in kept.err.splitlines() if "kept uncompressed" in line]
    assert len(warning) == 1 and warning[0].startswith("warning"), kept.err
    with SessionReader(tmp_path / "kept.h5") as r:
        assert r.complete and r.file["samples/t"].compression is None
