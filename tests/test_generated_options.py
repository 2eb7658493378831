"""A protocol's parameters are its command's named options, generated from its one Param table
(issue 19): every Param of every protocol has exactly one option, the option's help shows the
Param's unit and default, and the named option and ``--set KEY=VALUE`` give the same value.

The options are read as the command line reads them (click's parser, ``make_context``: no
command runs), then by the command's own reader (``softlab_read``), and compared with what
``--set`` gives through the loader's :func:`softlab.protocols.files.check_values`.
"""

from __future__ import annotations

import math

import pytest
import typer.main

import softlab.cli
from softlab.params import REQUIRED, Param
from softlab.protocols import files

from .conftest import ROOT

#: command -> (the arguments it requires, the protocols whose parameters it takes).
COMMANDS = {
    "record": (["-o", "x.h5"], "softlab.protocols.record:RECORD"),
    "control": ([], "softlab.protocols.control:CONTROL"),
    "move": ([], "softlab.protocols.move:MOVE"),
    "record-protocol": ([str(ROOT / "protocols" / "lvpcc-56.toml")],
                        "softlab.protocols.configurations:CONFIGURATIONS"),
    "steer": ([str(ROOT / "protocols" / "growing-steering.toml")],
              "softlab.protocols.growing_steering:STEERING"),
    "record-contact": (["-o", "x.h5"], "softlab.protocols.contact:CONTACT"),
    "calibrate": (["-p", "sperling-cycles"], "softlab.protocols.calibrate:PROTOCOLS"),
    "generalize": ([str(ROOT / "protocols" / "isupport-generalization.toml"), "-o", "gen",
                    "--material", "rig"], "softlab.protocols.calibrate:GENERALIZATION_SPEC"),
}


def _specs(ref: str) -> list[files.ProtocolSpec]:
    import importlib

    module, name = ref.split(":")
    found = getattr(importlib.import_module(module), name)
    return list(found.values()) if isinstance(found, dict) else [found]


@pytest.fixture(scope="module")
def group():
    return typer.main.get_command(softlab.cli.app)


def _words(value) -> str:
    """A default as the help writes it (TOML): 0.5, true, [1, 2], "E"."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, list):
        return "[" + ", ".join(_words(v) for v in value) + "]"
    return "none" if value is None else str(value)


def _number(p: Param) -> float:
    """A value inside the Param's range (not its default where it can be helped)."""
    lo = p.min if p.min is not None else (p.max - 2 if p.max is not None else 0.0)
    hi = p.max if p.max is not None else lo + 2
    value = (lo + hi) / 2
    if p.kind in (int, "ints"):
        value = math.floor(value)
        if value <= lo and p.min_open:
            value += 1
    return float(value)


def _toml(value) -> str:
    """A value as TOML text, exactly (floats by repr)."""
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value) if isinstance(value, float) else _words(value)


def _sample(p: Param) -> tuple[object, str]:
    """(a value the Param accepts, the text that gives it on the command line)."""
    kind = p.kind
    if isinstance(kind, tuple):
        return kind[-1], str(kind[-1])
    if kind is str:
        value = p.default if isinstance(p.default, str) and p.default else "counters"
        return value, value
    if kind == "strings":
        value = list(p.default[:1]) if p.default and p.default is not REQUIRED else ["stretch1"]
        return value, "[" + ", ".join(f'"{v}"' for v in value) + "]"
    if kind == "table":
        return {"stretch1": "length1"}, '{ stretch1 = "length1" }'
    if kind == "rows":
        return [[0.0, 0.19]], "[[0.0, 0.19]]"
    if kind in ("floats", "ints"):
        n = max(p.min_items or 1, 1)
        x = _number(p)
        value = [int(x) if kind == "ints" else x] * n
        return value, _toml(value)
    x = _number(p)
    value = int(x) if kind is int else x
    return value, _toml(value)


def _cases():
    for command, (_, ref) in COMMANDS.items():
        for spec in _specs(ref):
            for key in spec.params:
                yield pytest.param(command, spec, key, id=f"{command}-{spec.name}-{key}")


def _command(group, name):
    cmd = group.commands[name]
    return cmd, cmd.callback.softlab_options, cmd.callback.softlab_read


@pytest.mark.parametrize("command", list(COMMANDS))
def test_every_parameter_has_exactly_one_option(group, command):
    cmd, options, _ = _command(group, command)
    params = {key for spec in _specs(COMMANDS[command][1]) for key in spec.params}
    assert set(options) == params  # no parameter without its option, no option without one
    assert len(set(options.values())) == len(options)
    for key, option in options.items():
        matching = [p for p in cmd.params if option in p.opts]
        assert len(matching) == 1, (key, option)


@pytest.mark.parametrize("command, spec, key", list(_cases()))
def test_the_help_shows_the_unit_and_the_default(group, command, spec, key):
    cmd, options, _ = _command(group, command)
    p = spec.params[key]
    [option] = [o for o in cmd.params if options[key] in o.opts]
    if key == "material":  # calibrate's own --material (a file or a name)
        return
    if p.unit:
        assert f"unit {p.unit}" in option.help, option.help
    if not p.required:
        words = _words(p.default)
        assert f"default {words}" in option.help or f"{spec.name} {words}" in option.help, \
            option.help


@pytest.mark.parametrize("command, spec, key", list(_cases()))
def test_a_named_option_and_set_give_the_same_value(group, command, spec, key):
    cmd, options, read = _command(group, command)
    if key == "material":  # calibrate's own --material: set on the loaded protocol as given
        return
    p = spec.params[key]
    value, text = _sample(p)
    if p.kind is bool:
        value = not p.default
        text = _words(value)
        args = [options[key] if value else f"--no-{options[key][2:]}"]
    else:
        args = [options[key], text]
    required, _ = COMMANDS[command]
    ctx = cmd.make_context(command, [*required, *args])
    named = files.check_values(spec, read({key: ctx.params[f"param_{key}"]}))
    via_set = files.check_values(spec, files.parse_sets([f"{key}={text}"]))
    assert named == via_set == {key: value}


def test_lists_also_take_commas_and_a_bad_value_names_the_option(group, cli):
    cmd, options, read = _command(group, "record-contact")
    ctx = cmd.make_context("record-contact", ["-o", "x.h5", "--discs", "3,4",
                                              "--directions", "N,E"])
    given = {k: ctx.params[f"param_{k}"] for k in ("discs", "directions")}
    assert read(given) == {"discs": [3, 4], "directions": ["N", "E"]}
    assert files.check_values(_specs(COMMANDS["record-contact"][1])[0],
                              files.parse_sets(["discs=3,4", "directions=N,E"])) == \
        {"discs": [3, 4], "directions": ["N", "E"]}
    from .conftest import assert_one_line_error

    assert_one_line_error(cli("control", "--kp", "-1", "--step", "-0.01"), 2, "'--kp'",
                          "kp_per_m", "between 0 and 1e+06")


def test_the_contact_declarations_name_the_numerics_discs_and_directions():
    from softlab.numerics import contact
    from softlab.params import contact as declared

    assert declared.DISCS == contact.DISCS
    assert declared.DIRECTIONS == tuple(contact.DIRECTION_ANGLES)


def test_the_output_filter_is_the_numerics_one():
    from softlab.numerics.isupport import OUTPUT_FILTER_HZ
    from softlab.params import calibrate

    assert calibrate.OUTPUT_FILTER_HZ == OUTPUT_FILTER_HZ


def test_the_calibration_tables_are_the_protocols_parameters():
    from softlab.params.calibrate import PROTOCOL_TABLES
    from softlab.protocols.calibrate import PROTOCOLS

    assert set(PROTOCOL_TABLES) == set(PROTOCOLS)
    for name, table in PROTOCOL_TABLES.items():
        assert {k: (p.kind, p.default, p.min, p.max) for k, p in table.items()} == \
            {k: (p.kind, p.default, p.min, p.max) for k, p in PROTOCOLS[name].params.items()}
