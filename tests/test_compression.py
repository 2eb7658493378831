"""With ``store.COMPRESSION`` set, session files are compressed losslessly with HDF5's own
deflate + shuffle (readable by MATLAB and HDFView without plugins); uncompressed files (the
default, and every file written before) read and replay the same."""

from __future__ import annotations

import h5py
import numpy as np

from softlab import store
from softlab.device import open_device
from softlab.protocols.record import record
from softlab.store import SessionReader

from .conftest import REPLAYS

URL = "sim://lvpcc-joint?clock=virtual&seed=4"


def _datasets(path):
    with h5py.File(path, "r") as f:
        out = {}
        f.visititems(lambda name, obj: out.__setitem__(name, obj) if isinstance(
            obj, h5py.Dataset) else None)
        return {name: (ds[()], ds.compression, ds.compression_opts, ds.shuffle)
                for name, ds in out.items()}


def _record(path):
    with open_device(URL) as dev:
        assert record(dev, path, 4.0, 500.0).exit_status == "ok"


LEVEL = 1


def test_a_recording_is_compressed_losslessly(tmp_path, monkeypatch):
    packed, plain = tmp_path / "packed.h5", tmp_path / "plain.h5"
    level = LEVEL
    assert store.COMPRESSION is None            # off by default (crash safety)
    _record(plain)
    monkeypatch.setattr(store, "COMPRESSION", ("gzip", LEVEL))
    _record(packed)
    a, b = _datasets(packed), _datasets(plain)
    assert set(a) == set(b)
    numeric = [n for n, v in a.items() if v[0].dtype.kind in "uif"]
    assert {"samples/t", "truth/marker0_x", "wire/rx_bytes"} <= set(numeric)
    for name in numeric:
        data, kind, level, shuffle = a[name]
        assert (kind, level, shuffle) == ("gzip", level, True), name
        assert b[name][1] is None, name
        np.testing.assert_array_equal(data, b[name][0], err_msg=name)  # bit for bit
    with h5py.File(packed) as f:   # the values: decompressed exactly as they were stored
        rows = f["samples/seq"][()]
    np.testing.assert_array_equal(rows, np.arange(len(rows)))
    assert packed.stat().st_size < 0.7 * plain.stat().st_size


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
