"""``softlab export``: CSV and MATLAB files that read back, without softlab, to exactly what the
session stores (h5py is the independent reference, the stdlib csv module and scipy.io.loadmat
the readers)."""

from __future__ import annotations

import csv
import json
import os

import h5py
import numpy as np
import pytest
from scipy.io import loadmat

from softlab.formats.export import csv_header, matlab_name

from .conftest import REPLAYS, assert_one_line_error

PULL = REPLAYS / "sperling-arm-pull.h5"
LVPCC = REPLAYS / "lvpcc-joint-configs.h5"


def _h5_group(path, group):
    with h5py.File(path) as f:
        g = f[group]
        names = ["t", "seq", "board_time", "host_time", *json.loads(g.attrs["channels"])]
        return ({n: g[n][:] for n in names}, {n: g[n].attrs["units"] for n in names},
                dict(g.attrs))


def _read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


@pytest.mark.parametrize("replay", [PULL, LVPCC])
def test_csv_round_trip_is_exact_with_units_in_the_header(tmp_path, cli, replay):
    out = tmp_path / "csv"
    res = cli("export", replay, "--format", "csv", "-o", out)
    assert res.code == 0, res
    assert sorted(os.listdir(out)) == ["events.csv", "samples.csv", "truth.csv"]
    for group in ("samples", "truth"):
        data, units, _ = _h5_group(replay, group)
        header, rows = _read_csv(out / f"{group}.csv")
        assert header == [f"{n} [{units[n]}]" for n in data]
        assert len(rows) == len(data["t"]) > 100
        table = np.array(rows, dtype=float).T
        for k, (name, values) in enumerate(data.items()):
            np.testing.assert_array_equal(table[k], values, err_msg=name)  # bit-exact
    header, rows = _read_csv(out / "events.csv")
    assert header == ["t [s]", "kind", "detail"]
    with h5py.File(replay) as f:
        kinds = [k.decode() for k in f["events/kind"][:]]
        details = [json.loads(d) for d in f["events/detail"][:]]
    assert [r[1] for r in rows] == kinds
    assert [json.loads(r[2]) for r in rows] == details  # JSON with commas and quotes survives


def test_mat_round_trip_keeps_data_units_and_attributes(tmp_path, cli):
    out = tmp_path / "pull.mat"
    res = cli("export", PULL, "--format", "mat", "-o", out)
    assert res.code == 0, res
    m = loadmat(out, simplify_cells=True)
    for group in ("samples", "truth"):
        data, units, attrs = _h5_group(PULL, group)
        s = m[group]
        assert list(s["data"]) == list(data)
        for name, values in data.items():
            assert s["data"][name].shape == values.shape  # column vectors, squeezed
            np.testing.assert_array_equal(s["data"][name], values)
            assert s["units"][name] == units[name]
        assert s["attributes"]["kind"] == "stream"
        assert json.loads(s["attributes"]["channels"]) == json.loads(attrs["channels"])
    assert m["samples"]["columns"]["stretch1"]["description"].startswith("stretch sensor 1")
    with h5py.File(PULL) as f:
        root = dict(f.attrs)
        kinds = [k.decode() for k in f["events/kind"][:]]
    assert m["session"]["rig_name"] == root["rig_name"] == "sperling-arm"
    assert m["session"]["samples"] == root["samples"] == 400
    assert m["session"]["rig"] == root["rig"]  # the whole rig TOML, verbatim
    assert list(m["events"]["data"]["kind"]) == kinds
    # Raw MATLAB layout (no simplify): one struct per group, 1-D data as N x 1 columns.
    raw = loadmat(out)
    assert raw["samples"]["data"][0, 0]["t"][0, 0].shape == (400, 1)


def test_mat_export_of_a_move_session_has_its_move_group(tmp_path, cli):
    session = tmp_path / "move.h5"
    res = cli("move", "--device", "sim://sperling-arm?seed=3&clock=virtual", "--to",
              "0.04,0.02,0.185", "-o", session)
    assert res.code == 0, res
    assert cli("export", session, "-f", "mat").code == 0  # default output: beside the input
    m = loadmat(tmp_path / "move.mat", simplify_cells=True)
    data, units, _ = _h5_group(session, "move")
    np.testing.assert_array_equal(np.atleast_1d(m["move"]["data"]["target_x"]),
                                  data["target_x"])
    assert m["move"]["units"]["target_x"] == "m"


def test_outputs_are_refused_not_overwritten(tmp_path, cli):
    out = tmp_path / "csv"
    assert cli("export", PULL, "-o", out).code == 0
    before = (out / "samples.csv").read_bytes()
    assert_one_line_error(cli("export", PULL, "-o", out), 2, "already exists", "--force")
    assert (out / "samples.csv").read_bytes() == before
    assert cli("export", PULL, "-o", out, "--force").code == 0
    assert [p for p in os.listdir(out) if p.startswith(".")] == []  # no temporary files left
    copy = tmp_path / "copy.h5"
    copy.write_bytes(PULL.read_bytes())
    assert_one_line_error(cli("export", copy, "-f", "mat", "-o", copy, "--force"), 2,
                          "also an input")
    assert copy.read_bytes() == PULL.read_bytes()
    assert_one_line_error(cli("export", PULL, "-f", "xlsx", "-o", tmp_path / "x"), 2, "csv, mat")
    assert_one_line_error(cli("export", tmp_path / "none.h5"), 2, "does not exist")


def test_names_and_headers_are_valid_for_matlab_and_csv():
    taken: set[str] = set()
    assert matlab_name("estimates/cc", taken) == "estimates_cc"
    assert matlab_name("1st-marker", taken) == "x1st_marker"
    assert matlab_name("estimates/cc", taken) == "estimates_cc_1"
    long = matlab_name("a" * 80, taken)
    assert len(long) == 63 and matlab_name("a" * 80, taken) == "a" * 61 + "_1"
    assert csv_header(["t", "x,y"], {"t": "s", "x,y": "m"}) == 't [s],"x,y [m]"'
