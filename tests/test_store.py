"""The session file: round trip, completeness, crash safety, bad files."""

from __future__ import annotations

import json
import signal

import h5py
import numpy as np
import pytest

from softlab.errors import OutputExists, SessionFileError
from softlab.store import ColumnSpec, SessionReader, SessionWriter

from .conftest import REPLAYS, assert_one_line_error, spawn, wait_for_file

INSPECT_KEYS = {"format", "rig", "device", "protocol", "samples", "duration_s", "channels",
                "lost", "corrupt", "complete", "exit_status"}


def _writer(path, **kw):
    return SessionWriter(path, rig_text="", rig_name="test-rig", device_url="sim://x",
                         device_info={"board": "b", "firmware": "f", "protocol": 1},
                         protocol="record", params={"rate_hz": 10},
                         streams={"samples": [ColumnSpec("a", "m", "length"),
                                              ColumnSpec("b", "ohm", "resistance")]}, **kw)


def _die(w):
    """What a killed writer leaves: the partial file, closed by HDF5 and no longer locked."""
    w.file.close()
    w._out.release()


def _rows(start, n):
    seq = np.arange(start, start + n)
    return {"t": seq * 0.1, "seq": seq, "board_time": seq * 0.1, "host_time": seq * 0.1,
            "a": seq * 1e-3, "b": seq * 10.0}


def test_round_trip_units_and_stop_record(tmp_path):
    path = tmp_path / "s.h5"
    w = _writer(path)
    for k in range(5):
        w.append("samples", _rows(k * 7, 7))
    w.event(0.5, "phase", name="x")
    w.close("ok", "completed")
    with SessionReader(path) as r:
        data = r.stream()
        np.testing.assert_array_equal(data["seq"], np.arange(35))
        np.testing.assert_array_equal(data["b"], np.arange(35) * 10.0)
        assert r.units()["a"] == "m" and r.units()["t"] == "s"
        assert r.complete and r.exit_status == "ok"
        assert r.events() == [(0.5, "phase", {"name": "x"})]
        summary = r.summary()
    assert INSPECT_KEYS <= set(summary)
    assert summary["samples"] == 35 and summary["channels"] == ["a", "b"]
    # Readable without softlab: plain h5py sees the datasets and their units.
    with h5py.File(path) as f:
        assert f["samples/a"].attrs["units"] == "m"
        assert f.attrs["exit_status"] == "ok"


def test_file_without_stop_record_reads_as_incomplete(tmp_path):
    path = tmp_path / "s.h5"
    w = _writer(path)
    w.append("samples", _rows(0, 10))
    w.flush()
    _die(w)  # as if the process died after a flush: no stop record
    with SessionReader(path) as r:
        assert not r.complete and r.exit_status is None
        assert r.summary()["samples"] == 10


def test_unequal_columns_after_a_crash_read_to_the_common_length(tmp_path):
    path = tmp_path / "s.h5"
    w = _writer(path)
    w.append("samples", _rows(0, 10))
    w.flush()
    ds = w.file["samples/a"]
    ds.resize((12,))  # one column got further than the others before the crash
    _die(w)
    with SessionReader(path) as r:
        assert r.stream_length() == 10
        assert len(r.stream()["a"]) == 10


def test_never_overwrites_without_force(tmp_path):
    path = tmp_path / "s.h5"
    _writer(path).close()
    with pytest.raises(OutputExists, match="--force"):
        _writer(path)
    _writer(path, force=True).close()


def test_bad_files_are_one_line_errors(tmp_path, cli):
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5 at all\n")
    with pytest.raises(SessionFileError, match="not an HDF5 file"):
        SessionReader(text)
    assert_one_line_error(cli("inspect", text), 2, "not an HDF5 file")
    assert_one_line_error(cli("inspect", tmp_path / "missing.h5"), 2, "does not exist")
    # A truncated session (copied halfway).
    whole = (REPLAYS / "sperling-arm-idle.h5").read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(whole[: len(whole) // 3])
    assert_one_line_error(cli("inspect", cut), 2, "truncated or corrupt")
    # HDF5 but not ours.
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = [1, 2, 3]
    assert_one_line_error(cli("inspect", other), 2, "not a softlab session")


def test_inspect_json_keys_are_stable(cli):
    result = cli("inspect", REPLAYS / "sperling-arm-idle.h5", "--json")
    assert result.code == 0
    summary = json.loads(result.out)
    assert INSPECT_KEYS <= set(summary)
    assert summary["samples"] == 200 and summary["complete"] is True
    assert summary["channels"] == ["stretch1", "stretch2", "stretch3", "count1", "count2",
                                   "count3"]
    table = cli("inspect", REPLAYS / "sperling-arm-idle.h5")
    assert table.code == 0 and "stretch1 (ohm)" in table.out


def test_sigkill_mid_run_leaves_a_readable_contiguous_file(tmp_path, cli):
    path = tmp_path / "killed.h5"
    child = spawn("record", "--device", "sim://sperling-arm?seed=2", "--duration", "30",
                  "--rate", "200", "-o", path)
    # Wait until the partial file exists and has been written for a while, then kill -9.
    part = tmp_path / "killed.h5.part"
    wait_for_file(part, then_s=2.5)
    child.send_signal(signal.SIGKILL)
    child.wait(10)
    # The killed run leaves its partial file (never renamed into place); every reader opens it,
    # by its own name or by the name the run was writing.
    assert part.exists() and not path.exists()
    assert json.loads(cli("inspect", part, "--json").out)["complete"] is False
    result = cli("inspect", path, "--json")
    assert result.code == 0, result
    summary = json.loads(result.out)
    assert summary["complete"] is False and summary["exit_status"] is None
    assert summary["samples"] > 0
    with SessionReader(path) as r:
        last_t = float(r.stream(columns=["t"])["t"][-1])
        seq = r.stream(columns=["seq"])["seq"]
    # How much a kill loses on the wall clock (at most the last second) is a figure of
    # benchmarks/sigkill_survival.py; here: what is there was flushed, and is contiguous.
    assert last_t > 0 and len(seq) > 0
    np.testing.assert_array_equal(np.diff(seq), 1)


def test_a_killed_file_with_streams_of_different_lengths_replays(tmp_path, cli):
    """After SIGKILL `truth` can end rows before `samples`: replay:// uses each one's length."""
    src = tmp_path / "full.h5"
    assert cli("record", "--device", "sim://sperling-arm?seed=3&clock=virtual", "--duration",
               "2", "--rate", "100", "-o", src).code == 0
    killed = tmp_path / "killed.h5"
    with h5py.File(src) as f, h5py.File(killed, "w") as g:
        for key, value in f.attrs.items():
            if key not in ("exit_status", "stop_reason", "closed_utc", "samples"):
                g.attrs[key] = value
        for name in f:
            f.copy(name, g)
        for ds in g["truth"].values():
            ds.resize((155,))  # truth stopped 45 rows before samples
        g["samples/stretch1"].resize((190,))  # and one sample column 10 rows early
    assert json.loads(cli("inspect", killed, "--json").out)["samples"] == 190
    out = tmp_path / "again.h5"
    res = cli("record", "--device", f"replay://{killed}?clock=virtual", "--duration", "5",
              "-o", out)
    assert res.code == 0, res
    with SessionReader(out) as r, SessionReader(src) as s:
        assert r.stream_length("samples") == r.stream_length("truth") == 155
        np.testing.assert_array_equal(r.stream()["stretch1"], s.stream(stop=155)["stretch1"])


KILLED_CREATING = r"""
import os, sys
import h5py
f = h5py.File(sys.argv[1], "w", locking=False)   # what SessionWriter does first
f.attrs["format"] = "softlab-session"
f.create_group("samples")
os._exit(0)                                       # killed before the creation's flush
"""


def test_a_run_killed_while_creating_its_file_says_it_holds_no_samples(tmp_path, cli):
    """The window before the creation's flush (no sample is written before it): one line that
    says so, not 'truncated or corrupt'."""
    import subprocess
    import sys

    part = tmp_path / "early.h5.part"
    subprocess.run([sys.executable, "-c", KILLED_CREATING, str(part)], check=True, timeout=60)
    assert part.exists() and part.stat().st_size > 0
    assert_one_line_error(cli("inspect", tmp_path / "early.h5"), 2, "holds no samples",
                          "killed while it created the file")
    # A file that was flushed once and then damaged is still called what it is.
    full = tmp_path / "full.h5"
    with _writer(full) as w:
        w.append("samples", _rows(0, 10))
    data = bytearray(full.read_bytes())
    data[100:4000] = bytes(3900)
    broken = tmp_path / "broken.h5.part"
    broken.write_bytes(bytes(data))
    assert_one_line_error(cli("inspect", tmp_path / "broken.h5"), 2, "truncated or corrupt")
