"""``softlab estimate A.h5 B.h5 ... --jobs N``: files in parallel processes, one summary table,
the same numbers as one file at a time; ``--scheduler``: the same on a (local) Dask cluster."""

from __future__ import annotations

import json
import shutil

import pytest

from softlab.commands import batch
from softlab.commands.estimate import estimate_file

from .conftest import REPLAYS, assert_one_line_error


@pytest.fixture
def files(tmp_path):
    joint = REPLAYS / "lvpcc-joint-configs.h5"
    paths = [tmp_path / "a.h5", tmp_path / "b.h5", tmp_path / "arm.h5"]
    shutil.copyfile(joint, paths[0])
    shutil.copyfile(joint, paths[1])
    shutil.copyfile(REPLAYS / "sperling-arm-idle.h5", paths[2])
    return paths


def _means(report):
    return {m["model"]: m["marker_error_mean_m"] for m in report["models"]}


def test_several_files_in_parallel_give_each_files_own_report(files, cli):
    result = cli("estimate", *files, "--jobs", "2", "--json")
    assert result.code == 0, result
    reports = json.loads(result.out)
    assert [r["input"] for r in reports] == [str(p) for p in files]
    for i in (0, 2):
        alone = estimate_file(files[i])          # this process, one file
        assert _means(reports[i]) == _means(alone)
        assert reports[i]["samples"] == alone["samples"]
    assert _means(reports[1]) == _means(reports[0])
    assert _means(reports[0])["rod"] < _means(reports[0])["cc"]
    table = cli("estimate", *files, "--jobs", "1")
    assert table.code == 0, table
    for name in ("a.h5", "b.h5", "arm.h5", "rod", "lvpcc"):
        assert name in table.out


def test_a_bad_file_among_many_is_one_line_and_the_others_still_run(files, tmp_path, cli):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not a session")
    result = cli("estimate", files[0], bad, "--jobs", "2", "--json")
    assert result.code == 2
    reports = json.loads(result.out)
    assert reports[0]["samples"] > 0 and "error" in reports[1]
    lines = [line for line in result.err.splitlines() if line.startswith("softlab: error:")]
    assert len(lines) == 1 and "bad.h5" in lines[0] and "Traceback" not in result.err


@pytest.mark.parametrize("extra, words", [
    (("--jobs", "0"), ("--jobs", "at least 1")),
    (("-o", "out.h5"), ("--output", "one input")),
])
def test_bad_options_for_many_files(files, cli, extra, words):
    assert_one_line_error(cli("estimate", *files, *extra), 2, *words)


def test_a_local_dask_cluster_of_two_workers_gives_the_same_reports(files, cli):
    distributed = pytest.importorskip("distributed", reason="dask.distributed is not installed "
                                      "(the dask extra)")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  protocol="tcp://", host="127.0.0.1",
                                  dashboard_address=None) as cluster:   # loopback only
        result = cli("estimate", *files, "--scheduler", cluster.scheduler_address, "--json")
    assert result.code == 0, result
    reports = json.loads(result.out)
    local = json.loads(cli("estimate", *files, "--jobs", "1", "--json").out)
    assert [_means(r) for r in reports] == [_means(r) for r in local]


def test_an_unreachable_scheduler_is_a_run_failure(files, cli, monkeypatch):
    pytest.importorskip("distributed", reason="dask.distributed is not installed")
    monkeypatch.setattr(batch, "CONNECT_TIMEOUT_S", 1.0)
    assert_one_line_error(cli("estimate", *files, "--scheduler", "tcp://127.0.0.1:9"), 3,
                          "Dask scheduler")


def test_configuration_errors_of_several_files_match_each_file_alone(files, cli):
    many = cli("configuration-errors", *files[:2], "--jobs", "1", "--json")
    assert many.code == 0, many
    one = cli("configuration-errors", files[0], "--json")
    assert json.loads(many.out)[0] == json.loads(one.out)
    table = cli("configuration-errors", *files[:2], "--jobs", "1")
    assert table.code == 0 and "a.h5" in table.out and "b.h5" in table.out


def test_export_of_several_files_writes_each_beside_its_input(files, cli):
    result = cli("export", *files, "--format", "mat", "--jobs", "2")
    assert result.code == 0, result
    for path in files:
        assert path.with_suffix(".mat").exists()
    assert_one_line_error(cli("export", *files, "-o", "x.mat"), 2, "--output")
