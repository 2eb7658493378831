"""The output rule, for every command: written beside the target and renamed when complete; an
output that is an input (by inode) refused even with --force; --force never touches a file
another softlab process holds; a file being written is "in use", not "corrupt"."""

from __future__ import annotations

import os
import shutil

import h5py
import numpy as np
import pytest

from softlab.errors import OutputExists, OutputInUse
from softlab.store import (
    ColumnSpec,
    SessionReader,
    SessionWriter,
    atomic_output,
    check_output,
    partial_path,
)

from .conftest import REPLAYS, assert_one_line_error

VSIM = "sim://sperling-arm?seed=1&clock=virtual"


def _writer(path, **kw):
    return SessionWriter(path, rig_text="", rig_name="test-rig", device_url="sim://x",
                         device_info={"board": "b", "firmware": "f", "protocol": 1},
                         protocol="record", params={},
                         streams={"samples": [ColumnSpec("a", "m", "length")]}, **kw)


def _rows(start, n):
    seq = np.arange(start, start + n)
    return {"t": seq * 0.1, "seq": seq, "board_time": seq * 0.1, "host_time": seq * 0.1,
            "a": seq * 1e-3}


def _digest(path) -> bytes:
    return path.read_bytes()


@pytest.fixture
def run(tmp_path):
    path = tmp_path / "run.h5"
    shutil.copyfile(REPLAYS / "sperling-arm-idle.h5", path)
    return path


# --- 1. a second recorder with --force while the first is writing -----------------------------
def test_force_never_touches_a_file_another_writer_holds(tmp_path, cli):
    same = tmp_path / "same.h5"
    first = _writer(same)
    first.append("samples", _rows(0, 50))
    first.flush()
    assert partial_path(same).exists() and not same.exists()
    second = cli("record", "--device", VSIM, "--duration", "0.5", "-o", same, "--force")
    assert_one_line_error(second, 2, "in use by another softlab process")
    with pytest.raises(OutputInUse):
        _writer(same, force=True)
    # inspect says "in use", not "truncated or corrupt"
    assert_one_line_error(cli("inspect", same), 2, "in use")
    assert_one_line_error(cli("inspect", partial_path(same)), 2, "in use")
    first.append("samples", _rows(50, 50))
    first.close("ok", "completed")
    with SessionReader(same) as r:  # the first recording survived, whole
        assert r.summary()["samples"] == 100 and r.exit_status == "ok"
        np.testing.assert_array_equal(r.stream()["seq"], np.arange(100))
    assert not partial_path(same).exists()


def test_a_session_is_renamed_into_place_whatever_the_exit_status(tmp_path):
    for status in ("ok", "interrupted", "failed"):
        path = tmp_path / f"{status}.h5"
        w = _writer(path)
        w.append("samples", _rows(0, 10))
        assert not path.exists()
        w.close(status, "x")
        assert path.exists() and not partial_path(path).exists()
        with SessionReader(path) as r:
            assert r.exit_status == status and r.summary()["samples"] == 10


def test_an_old_file_stays_until_the_new_one_is_complete(tmp_path):
    path = tmp_path / "s.h5"
    w = _writer(path)
    w.append("samples", _rows(0, 5))
    w.close()
    before = _digest(path)
    w = _writer(path, force=True)
    w.append("samples", _rows(0, 7))
    w.flush()
    assert _digest(path) == before  # still the old, complete file
    w.close()
    with SessionReader(path) as r:
        assert r.summary()["samples"] == 7


def test_a_killed_runs_partial_file_is_never_overwritten_without_force(tmp_path):
    path = tmp_path / "s.h5"
    w = _writer(path)
    w.append("samples", _rows(0, 5))
    w.flush()
    w.file.close()
    w._out.release()  # as if killed: the partial file stays, unlocked
    with pytest.raises(OutputExists, match="partial file"):
        _writer(path)
    with SessionReader(path) as r:  # read by the name it was being written as
        assert r.path == partial_path(path) and r.summary()["samples"] == 5
    _writer(path, force=True).close()


# --- 2-5. an output that is an input: refused by inode, even with --force ---------------------
def test_output_that_is_an_input_is_refused_even_with_force(tmp_path, run):
    link = tmp_path / "link.h5"
    os.link(run, link)  # another name, the same file
    with pytest.raises(OutputExists, match="input"):
        check_output(link, True, inputs=[run])
    with pytest.raises(OutputExists, match="input"):
        with atomic_output(link, force=True, inputs=[f"replay://{run}"]):
            pass
    with pytest.raises(OutputExists, match="input"):
        _writer(run, force=True, inputs=[link])


def test_train_contact_never_replaces_its_campaign(tmp_path, run, cli):
    before = _digest(run)
    res = cli("train-contact", run, "-o", run, "--force")
    assert_one_line_error(res, 2, "input")
    res = cli("train-contact", run, run, "-o", tmp_path / "m.skops")
    assert_one_line_error(res, 2, "given twice")
    assert _digest(run) == before


def test_detect_contact_never_replaces_its_model(tmp_path, cli):
    model = tmp_path / "model.skops"
    model.write_bytes(b"a model")
    res = cli("detect-contact", "--model", model, "--device", "sim://squishy?clock=virtual",
              "-o", model, "--force")
    assert_one_line_error(res, 2, "input")
    assert model.read_bytes() == b"a model"


def test_calibrate_never_replaces_the_recording_it_replays(tmp_path, run, cli):
    before = _digest(run)
    for opt in ("-o", "--session"):
        args = ["calibrate", "-d", f"replay://{run}", "-p", "sperling-cycles", "--force",
                opt, run]
        if opt == "--session":
            args += ["-o", tmp_path / "cal.h5"]
        assert_one_line_error(cli(*args), 2, "input")
    assert _digest(run) == before


def test_record_and_estimate_never_replace_their_source(tmp_path, run, cli):
    before = _digest(run)
    res = cli("record", "--device", f"replay://{run}?clock=virtual", "-o", run, "--force")
    assert_one_line_error(res, 2, "input")
    link = tmp_path / "same.h5"
    os.link(run, link)
    res = cli("estimate", run, "-o", link, "--force")
    assert res.code == 2 and "input" in res.err, res
    assert _digest(run) == before


def test_demo_never_overwrites_without_force(tmp_path, cli):
    folder = tmp_path / "demo"
    folder.mkdir()
    (folder / "record.h5").write_bytes(b"mine")
    res = cli("demo", "--output-dir", folder, "--duration", "1", "--clock", "virtual")
    assert_one_line_error(res, 2, "not empty", "--force")
    assert (folder / "record.h5").read_bytes() == b"mine"


def test_calibration_files_follow_the_rule(tmp_path):
    path = tmp_path / "out.h5"
    with atomic_output(path) as tmp:
        with h5py.File(tmp, "w", locking=False) as f:
            f.attrs["x"] = 1
        assert not path.exists()
    assert path.exists() and not partial_path(path).exists()
    with pytest.raises(RuntimeError):
        with atomic_output(path, force=True) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("boom")
    with h5py.File(path) as f:  # untouched by the failed write
        assert f.attrs["x"] == 1


def test_replaying_a_killed_runs_partial_file_never_overwrites_it(tmp_path, cli):
    killed = tmp_path / "killed.h5"
    w = _writer(killed)
    w.append("samples", _rows(0, 20))
    w.flush()
    w.file.close()
    w._out.release()  # killed: only killed.h5.part is left
    before = _digest(partial_path(killed))
    res = cli("record", "--device", f"replay://{killed}?clock=virtual", "-o", killed, "--force")
    assert_one_line_error(res, 2, "input")
    assert _digest(partial_path(killed)) == before


def test_a_second_recorder_process_with_force_leaves_the_first_intact(tmp_path, cli):
    """The issue's case across processes: `record -o same.h5 --force` while another records."""
    import signal

    from .conftest import spawn, wait_for_file

    same = tmp_path / "same.h5"
    first = spawn("record", "--device", "sim://sperling-arm?seed=4", "--duration", "30",
                  "--rate", "200", "-o", same)
    wait_for_file(same, then_s=1.0)
    second = cli("record", "--device", VSIM, "--duration", "0.5", "-o", same, "--force")
    assert_one_line_error(second, 2, "in use by another softlab process")
    assert_one_line_error(cli("inspect", same), 2, "in use")
    first.send_signal(signal.SIGINT)
    _, err = first.communicate(timeout=30)
    assert first.returncode == 130, err
    with SessionReader(same) as r:
        s = r.summary()
        seq = r.stream(columns=["seq"])["seq"]
    assert s["exit_status"] == "interrupted" and s["samples"] == len(seq) > 100
    np.testing.assert_array_equal(np.diff(seq), 1)


def test_a_file_name_prints_as_it_is(tmp_path, cli):
    # rich would turn ":smile:" into an emoji and "[bold]" into a style: the line must name the
    # file that was written, character for character.
    name = "run:smile:[bold]x.h5"
    result = cli("record", "--device", VSIM, "--duration", "0.05", "-o", str(tmp_path / name))
    assert result.code == 0, result.err
    assert (tmp_path / name).exists()
    assert name in (result.out + result.err).replace("\n", "")
