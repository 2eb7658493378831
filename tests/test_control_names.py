"""``control``: a protocol file's rig, output names too long, default names of runs in the same
second (issue 20, item 16)."""

from __future__ import annotations

import datetime as dt

from .conftest import ROOT, assert_one_line_error

V = "sim://sperling-arm?clock=virtual"
RUN = ["control", "-d", V, "--tendon", "1", "--step", "-0.005", "--duration", "0.6",
       "--no-plot"]


def test_a_protocol_file_for_another_rig_is_refused(cli, tmp_path):
    text = (ROOT / "protocols" / "pi-step.toml").read_text()
    proto = tmp_path / "squishy-step.toml"
    proto.write_text(text.replace('rig = "sperling-arm"', 'rig = "squishy"'))
    out = tmp_path / "c.h5"
    result = cli("control", "-d", V, "--protocol", proto, "-o", out, "--no-plot")
    assert_one_line_error(result, 2, "squishy", "sperling-arm")
    assert not out.exists() and not out.with_name("c.h5.part").exists()


def test_the_protocol_files_own_rig_runs(cli, tmp_path):
    out = tmp_path / "c.h5"
    result = cli("control", "-d", V, "--protocol", ROOT / "protocols" / "pi-step.toml",
                 "--duration", "0.6", "-o", out, "--no-plot")
    assert result.code == 0, result


def test_a_name_too_long_for_its_partial_file_is_refused_up_front(cli, tmp_path):
    for command in (RUN, ["record", "-d", V, "--duration", "0.2"]):
        out = tmp_path / ("n" * 250 + ".h5")  # 253 bytes: fits, its .part (258) does not
        result = cli(*command, "-o", out)
        assert_one_line_error(result, 2, "too long", "255 bytes")
        assert not list(tmp_path.iterdir())


def test_two_runs_in_the_same_second_get_distinct_default_names(cli, tmp_path, monkeypatch):
    from softlab.commands import motion

    class Frozen(dt.datetime):
        @classmethod
        def now(cls, tz=None):
            return cls(2026, 12, 19, 21, 30, 5, 123456)

    monkeypatch.setattr(motion._dt, "datetime", Frozen)
    monkeypatch.chdir(tmp_path)
    for _ in range(2):
        assert cli(*RUN).code == 0
    names = sorted(p.name for p in tmp_path.glob("*.h5"))
    assert names == ["control-20261219-213005-123456-2.h5", "control-20261219-213005-123456.h5"]
