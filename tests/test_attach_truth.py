"""softlab attach-truth: a tracker's C3D (written by ezc3d, in mm) or CSV export attached to a
session, the offset found by a motion both see (within one tracker frame), the inputs untouched."""

import hashlib
import json
import shutil

import ezc3d
import h5py
import numpy as np
import pytest

from softlab.device import open_device
from softlab.protocols import record as rec
from softlab.store import SessionReader

from .conftest import assert_one_line_error

TRUE_LAG = -37.123     # session time = tracker time + lag: the tracker started 37 s earlier
RATE = 100.0


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """An exercise of the twin (each tendon pulled and released) and the tip as a tracker
    on its own clock saw it: 100 Hz, 0.2 mm noise."""
    d = tmp_path_factory.mktemp("attach")
    path = d / "run.h5"
    with open_device("sim://sperling-arm?seed=1&clock=virtual") as dev:
        rec.record_exercise(dev, path, 8.0, 100.0)
    with SessionReader(path) as r:
        truth = r.stream("truth")
    frames = np.arange(int(np.ceil((0.1 - TRUE_LAG) * RATE)),
                       int((7.9 - TRUE_LAG) * RATE))
    ft = frames / RATE
    tip = np.column_stack([np.interp(ft + TRUE_LAG, truth["t"], truth[f"tip_{a}"])
                           for a in "xyz"])
    tip += np.random.default_rng(7).normal(0.0, 2e-4, tip.shape)
    c3d = d / "vicon.c3d"
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [RATE]
    c["parameters"]["POINT"]["LABELS"]["value"] = ("tip", "wand")
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    data = np.zeros((4, 2, len(ft)))
    data[:3, 0, :] = tip.T * 1000.0
    data[3] = 1.0
    c["data"]["points"] = data
    c["header"]["points"]["first_frame"] = int(frames[0])
    c.write(str(c3d))
    csv = d / "motive.csv"
    lines = ["time,tip_x,tip_y,tip_z"] + [f"{t:.4f},{x:.6f},{y:.6f},{z:.6f}"
                                            for t, (x, y, z) in zip(ft, tip, strict=True)]
    csv.write_text("\n".join(lines) + "\n")
    bare = d / "bare.h5"  # the same session as a real rig would leave it: no truth at all
    shutil.copy(path, bare)
    with h5py.File(bare, "r+") as f:
        del f["truth"]
    return path, c3d, csv, bare, tip, ft


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("which", ["c3d", "csv"])
def test_attached_within_one_frame_and_inputs_untouched(session, tmp_path, cli, which):
    path, c3d, csv, _, tip, ft = session
    src = c3d if which == "c3d" else csv
    before = (_digest(path), _digest(src))
    out = tmp_path / "with-truth.h5"
    res = cli("attach-truth", path, src, "-o", out, "--json")
    assert res.code == 0, res
    found = json.loads(res.out)
    print(f"{which}: offset {found['offset_s']:.5f} s (true {TRUE_LAG}), "
          f"± {found['uncertainty_s'] * 1e3:.2f} ms")
    assert abs(found["offset_s"] - TRUE_LAG) < 1.0 / RATE          # within one frame
    assert abs(found["offset_s"] - TRUE_LAG) < 3 * found["uncertainty_s"] + 1e-3
    assert "tracked points the session has too" in found["method"]
    assert (_digest(path), _digest(src)) == before                  # never modified
    with SessionReader(out) as r:
        attrs, truth = r.attrs("truth"), r.stream("truth")
        assert attrs["clock"] == "tracker" and attrs["offset_uncertainty_s"] > 0
        assert "truth_replaced" in r.stream_groups()                # the twin's, kept
        np.testing.assert_allclose(truth["board_time"], ft)        # the tracker's own times
        np.testing.assert_allclose(truth["t"], ft + found["offset_s"])
        # metres, whatever the file's unit (the C3D holds mm)
        np.testing.assert_allclose(truth["tip_z"], tip[:, 2], atol=1e-6)
        assert r.truth_on_samples()["tip_z"].shape == (r.stream_length("samples"),)


def test_a_session_without_truth_aligns_on_the_board_channels(session, tmp_path, cli):
    _, c3d, _, bare, _, _ = session
    res = cli("attach-truth", bare, c3d, "-o", tmp_path / "o.h5", "--json")
    assert res.code == 0, res
    found = json.loads(res.out)
    error = found["offset_s"] - TRUE_LAG
    # What the board sees is not the tip: the counters lead it by the tendons' friction play,
    # the stretch sensors lag it (viscoelastic). Measured on the twin: a few frames.
    print(f"board channels: offset error {error * 1e3:+.1f} ms, reported "
          f"± {found['uncertainty_s'] * 1e3:.1f} ms")
    assert "board's channels" in found["method"]
    assert abs(error) < 0.05


def test_given_offsets_and_sync_pairs(session, tmp_path, cli):
    path, c3d, _, _, _, _ = session
    res = cli("attach-truth", path, c3d, "-o", tmp_path / "a.h5", "--offset", "-37", "--json")
    assert json.loads(res.out)["offset_s"] == -37.0
    res = cli("attach-truth", path, c3d, "-o", tmp_path / "b.h5", "--sync", "2.5=39.75",
              "--json")
    found = json.loads(res.out)
    assert found["offset_s"] == pytest.approx(-37.25) and found["method"] == "sync pair"


@pytest.mark.parametrize("args, words", [
    (["--sync", "a=b"], ["--sync 'a=b'"]),
    (["--offset", "1", "--sync", "1=2"], ["not both"]),
    (["--max-lag", "0"], ["--max-lag"]),
])
def test_bad_options_are_one_line(session, tmp_path, cli, args, words):
    path, c3d, _, _, _, _ = session
    res = cli("attach-truth", path, c3d, "-o", tmp_path / "x.h5", *args)
    assert_one_line_error(res, 2, *words)
    assert not (tmp_path / "x.h5").exists()


def test_bad_files_are_one_line(session, tmp_path, cli):
    path, c3d, _, _, _, _ = session
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,wand_x,wand_y,wand_z\n1,0,0,0\n2,0,0,0\n")
    assert_one_line_error(cli("attach-truth", path, bad, "-o", tmp_path / "x.h5"), 2,
                          "no time column")
    other = tmp_path / "other.csv"
    other.write_text("time,wand_x,wand_y,wand_z\n0,0,0,0\n0.01,0,0,0\n0.02,0,0,0\n")
    assert_one_line_error(cli("attach-truth", path, other, "-o", tmp_path / "x.h5"), 2,
                          "no point 'tip'", "wand")
    assert_one_line_error(cli("attach-truth", path, c3d, "-o", path, "--force"), 2,
                          "also an input")
    assert not (tmp_path / "x.h5").exists()
