"""The one protocol loader (softlab/protocols/files.py): header, sections, defaults, --set and
free sections, each checked by its declared Param; and every protocol declared once."""

from __future__ import annotations

import pytest

from softlab.errors import BadInput
from softlab.params import STREAM_RATE, Param
from softlab.protocols import files

SPEC = files.ProtocolSpec("demo", {
    "rate_hz": STREAM_RATE,
    "count": Param(int, 3, unit="1", min=1, max=10),
    "gain": Param(float, section="controller"),                       # required
    "sweep": Param(bool, True, section="sweep", key="enabled"),
}, free={"efforts": Param("floats", min=-1, max=1, max_items=2)})


def _file(tmp_path, text, name="p.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_header_sections_defaults_free_and_overrides(tmp_path):
    path = _file(tmp_path, 'protocol = "demo"\ntitle = "a demo"\nrig = "sperling-arm"\n'
                 "count = 4\n[controller]\ngain = 2\n[sweep]\nenabled = false\n"
                 "[efforts]\nwinch = [0.0, 1.0]\nhand = 0.5\n")
    loaded = files.load(SPEC, path, {"rate_hz": "200", "count": None})
    assert loaded.values == {"rate_hz": 200.0, "count": 4, "gain": 2.0, "sweep": False}
    assert loaded.given == {"rate_hz", "count", "gain", "sweep"}
    assert (loaded.rig, loaded.title, loaded.name) == ("sperling-arm", "a demo", "demo")
    assert loaded.free == {"efforts": {"winch": [0.0, 1.0], "hand": [0.5]}}
    assert files.load(SPEC, _file(tmp_path, 'protocol = "demo"\n[controller]\ngain = 1\n')
                      ).values == {"rate_hz": 100.0, "count": 3, "gain": 1.0, "sweep": True}


@pytest.mark.parametrize("text, overrides, words", [
    ('protocol = "demo"\n[controller]\ngain = 1\nkp = 2\n', {}, "unknown key 'controller.kp'"),
    ('protocol = "demo"\ncolour = 2\n[controller]\ngain = 1\n', {}, "unknown key 'colour'"),
    ('protocol = "demo"\n[controller]\ngain = 1\n[timing]\nx = 1\n', {}, "unknown key 'timing'"),
    ('protocol = "demo"\n', {}, "key 'controller.gain' is required"),
    ('protocol = "other"\n[controller]\ngain = 1\n', {}, "protocol = 'other'"),
    ('protocol = "demo"\n[controller]\ngain = "fast"\n', {}, "controller.gain"),
    ('protocol = "demo"\nrate_hz = 100.5\n[controller]\ngain = 1\n', {}, "whole number of Hz"),
    ('protocol = "demo"\n[controller]\ngain = 1\n', {"colour": "3"}, "unknown parameter 'colour'"),
    ('protocol = "demo"\n[controller]\ngain = 1\n', {"count": "many"}, "expected an integer"),
    ('protocol = "demo"\n[controller]\ngain = 1\n', {"count": "11"}, "between 1 and 10"),
    ('protocol = "demo"\n[controller]\ngain = 1\n[efforts]\nhand = 2.0\n', {}, "efforts.hand"),
    ('protocol = "demo"\ntitle = 3\n[controller]\ngain = 1\n', {}, "key 'title'"),
])
def test_every_failure_is_one_line_naming_the_file_or_option_and_the_key(tmp_path, text,
                                                                         overrides, words):
    with pytest.raises(BadInput) as info:
        files.load(SPEC, _file(tmp_path, text), overrides)
    assert words in str(info.value) and "\n" not in str(info.value)


def test_declared_runs_without_a_file_and_parse_sets():
    assert files.declared(SPEC, {"gain": 0.5}).values["count"] == 3
    with pytest.raises(BadInput, match="'gain' is required"):
        files.declared(SPEC)
    assert files.parse_sets(["a=1", " b = [1, 2] "]) == {"a": "1", "b": "[1, 2]"}
    with pytest.raises(BadInput, match="KEY=VALUE"):
        files.parse_sets(["a"])


def test_the_one_json_cleaner():
    import json
    from pathlib import Path

    import numpy as np

    from softlab.formats.json_values import json_safe

    value = {1: [np.float64("nan"), np.int64(3), np.array([1.0, np.inf])], "p": Path("/x"),
             "t": (1, 2.5, -np.inf), "s": "nan"}
    assert json_safe(value) == {"1": [None, 3, [1.0, None]], "p": "/x", "t": [1, 2.5, None],
                                "s": "nan"}
    assert json.loads(json.dumps(json_safe(value), allow_nan=False))["t"] == [1, 2.5, None]


# --- every protocol, declared once ------------------------------------------------------------
def _declarations():
    from softlab.protocols import calibrate, configurations, contact, control, move, record
    from softlab.protocols import growing_steering as steering

    specs = [control.CONTROL, move.MOVE, steering.STEERING, configurations.CONFIGURATIONS,
             contact.CONTACT, record.RECORD, calibrate.GENERALIZATION_SPEC,
             *calibrate.PROTOCOLS.values()]
    return {s.name: s for s in specs}


NUMERIC = (int, float, "floats", "ints", "rows")


def test_every_parameter_is_declared_once_with_its_meaning_unit_and_a_valid_default():
    specs = _declarations()
    assert len(specs) == 13
    for spec in specs.values():
        seen = set()
        for name, p in spec.params.items():
            assert p.doc, f"{spec.name}.{name} has no doc"
            if p.kind in NUMERIC and p.kind != "rows":
                assert p.unit, f"{spec.name}.{name} has no unit"
            if not p.required and p.default is not None:
                p.coerce(p.default, f"{spec.name}.{name}")  # its own range admits its default
            where = (p.section, p.key or name)
            assert where not in seen, f"{spec.name}: two parameters at {where}"
            seen.add(where)
        for p in spec.free.values():
            assert p.doc


def test_every_shipped_protocol_file_has_the_header_and_loads_through_the_one_loader():
    from softlab.rigs import builtin_rig_names

    specs = _declarations()
    names = files.builtin_protocols()
    assert len(names) == 13
    for name in names:
        path, data = files.read(name)
        assert {"protocol", "title", "rig", "source"} <= set(data), f"{name}: header"
        assert data["rig"] in builtin_rig_names()
        loaded = files.load(specs, path)
        assert loaded.name == data["protocol"] and loaded.rig == data["rig"]
        # Every value the file sets is its declaration's; a --set of it by name round-trips.
        for key in loaded.given:
            again = files.load(specs, path, {key: loaded.values[key]})
            assert again.values == loaded.values


@pytest.mark.parametrize("args", [
    ["calibrate", "-p", "sperling-cycles", "-o", "{tmp}/c.h5"],
    ["control", "--step", "-0.01", "-o", "{tmp}/c.h5"],
    ["move", "--to", "0,0,0.2", "--dry-run"],
    ["steer", "protocols/growing-steering.toml", "--dry-run"],
    ["record-protocol", "protocols/lvpcc-56.toml", "--dry-run"],
    ["record-contact", "-o", "{tmp}/c.h5"],
    ["record", "-o", "{tmp}/r.h5"],
])
def test_every_protocol_command_takes_set_by_the_declared_name(cli, tmp_path, args, monkeypatch):
    from tests.conftest import ROOT, assert_one_line_error

    monkeypatch.chdir(ROOT)
    args = [a.format(tmp=tmp_path) for a in args]
    assert_one_line_error(cli(*args, "--set", "colour=3"), 2, "unknown parameter 'colour'")
    assert_one_line_error(cli(*args, "--set", "colour"), 2, "KEY=VALUE")
    assert "--set" in cli(args[0], "--help").out
    assert not list(tmp_path.iterdir())  # refused before any file exists


# --- docs/architecture.md's protocol from scratch -----------------------------------------------
def _stairs_snippet() -> str:
    from tests.conftest import ROOT

    text = (ROOT / "docs" / "architecture.md").read_text()
    start = text.index("# stairs: every tendon")
    return text[start:text.index("```", start)]


def test_the_architecture_docs_protocol_runs_on_the_simulated_arm(tmp_path):
    from softlab.device import open_device
    from softlab.errors import LimitError

    code = _stairs_snippet()
    assert len(code.strip().splitlines()) < 60
    stairs: dict = {}
    exec(compile(code, "docs/architecture.md", "exec"), stairs)  # noqa: S102 - our own docs
    with open_device("sim://sperling-arm?seed=2&clock=virtual") as dev:
        result, means = stairs["run"](dev, tmp_path / "stairs.h5", {"steps": "4"})
        with pytest.raises(LimitError, match="outside its counter_counts limits"):
            stairs["run"](dev, tmp_path / "no.h5", {"top_counts": "5000"})
        with pytest.raises(BadInput, match="'dwell_s': must be in"):
            stairs["run"](dev, tmp_path / "no.h5", {"dwell_s": "0"})
    assert result.exit_status == "ok" and not (tmp_path / "no.h5").exists()
    # The board's own loop holds each target: counter 1 averages to it within the settle's
    # tolerance (2 counts) over every dwell.
    assert means == pytest.approx([15, 30, 45, 60], abs=2.0)
