"""Rig descriptions: the built-in rigs load, malformed files fail with precise messages."""

from __future__ import annotations

import math

import pytest

from softlab.errors import RigError
from softlab.rigs import RIGS_DIR, builtin_rig_names, load_rig, parse_rig

from .conftest import assert_one_line_error

SPERLING = (RIGS_DIR / "sperling-arm.toml").read_text()


def test_the_five_rigs_of_the_papers_are_built_in():
    # ... the tensile tester that characterizes the I-Support's Electrolycra strips, and an
    # example lab sketch printing a,b,c lines (csv://, no simulator).
    assert builtin_rig_names() == ["arduino-csv", "growing-robot", "isupport", "lvpcc-joint",
                                   "sperling-arm", "squishy", "tensile"]
    for name in builtin_rig_names():
        rig = load_rig(name)
        assert rig.name == name
        assert rig.serial.board == name
        names = [*rig.channel_names, *rig.truth_names]
        assert len(names) == len(set(names))


def test_sperling_arm_matches_the_thesis():
    rig = load_rig("sperling-arm")
    angles = [round(math.degrees(a.angle_rad)) for a in rig.actuators]
    assert angles == [90, 210, 330]  # thesis eqs 4.11-4.13
    sensors = [c for c in rig.channels if c.kind == "resistance"]
    assert [round(math.degrees(c.angle_rad)) for c in sensors] == [60, 180, 300]  # eq 4.16
    for c in sensors:  # 2 kOhm pull-down at 5 V on a 10-bit ADC (ch. 4)
        assert c.conversion == {"type": "divider", "r_fixed_ohm": 2000.0, "v_in_v": 5.0,
                                "adc_bits": 10, "sensor_position": "high"}


@pytest.mark.parametrize(("edit", "words"), [
    (lambda t: t.replace('title = "', 'titel = "', 1), ["unknown key 'titel'", "allowed here"]),
    (lambda t: t.replace("baudrate = 500000", 'baudrate = "fast"'),
     ["key 'serial.baudrate'", "expected an integer", "'fast'"]),
    (lambda t: t.replace('unit = "ohm"', 'unit = "ohms"', 1),
     ["key 'channels[0].unit'", "expected one of", "'ohms'"]),
    (lambda t: t.replace("[serial]\nbaudrate = 500000", "[serial]"),
     ["key 'serial.baudrate'", "required"]),
    (lambda t: t.replace("length_m = 0.200", "length = 0.200"),
     ["key 'geometry.length'", "ending in its unit"]),
    (lambda t: t.replace("r_fixed_ohm = 2000.0", "r_fixed_ohm = true", 1),
     ["channels[0].conversion.r_fixed_ohm", "a finite number"]),
    (lambda t: t.replace("speed_fraction = [-1.0, 1.0]", "speed_fraction = [1.0, -1.0]", 1),
     ["actuators[0].limits.speed_fraction", "min <= max"]),
    (lambda t: t + "\n[[channels]]\nname = \"stretch1\"\nkind = \"length\"\nunit = \"m\"\n",
     ["unique channel names", "stretch1"]),
    (lambda t: t.replace("[geometry]", "[geometry"), ["not valid TOML"]),
])
def test_malformed_rig_names_file_key_and_expectation(tmp_path, edit, words):
    path = tmp_path / "my-rig.toml"
    path.write_text(edit(SPERLING))
    with pytest.raises(RigError) as info:
        load_rig(path)
    message = str(info.value)
    assert str(path) in message
    for w in words:
        assert w in message, message
    assert "\n" not in message


def test_unknown_rig_lists_the_known_ones():
    with pytest.raises(RigError, match="unknown rig 'nope'.*sperling-arm"):
        load_rig("nope")


def test_a_users_rig_file_works_wherever_a_name_does(tmp_path, cli):
    path = tmp_path / "lab" / "arm.toml"
    path.parent.mkdir()
    path.write_text(SPERLING.replace('title = "Tendon-driven', 'title = "Our tendon-driven'))
    assert load_rig(path).title.startswith("Our")
    shown = cli("rigs", "show", path)
    assert shown.code == 0 and "Our tendon-driven" in shown.out
    # The simulated board of the same rig accepts the user's description of it.
    out = tmp_path / "run.h5"
    result = cli("record", "--device", "sim://sperling-arm?clock=virtual", "--rig", path,
                 "--duration", "0.5", "--rate", "50", "-o", out)
    assert result.code == 0, result


def test_cli_rigs_lists_and_shows(cli):
    listing = cli("rigs")
    assert listing.code == 0
    for name in builtin_rig_names():
        assert name in listing.out
    shown = cli("rigs", "show", "sperling-arm", "--json")
    assert shown.code == 0
    assert '"baudrate": 500000' in shown.out


def test_cli_bad_rig_is_one_line_exit_2(cli, tmp_path):
    assert_one_line_error(cli("rigs", "show", "no-such-rig"), 2, "unknown rig 'no-such-rig'")
    bad = tmp_path / "bad.toml"
    bad.write_text(SPERLING.replace("baudrate = 500000", "baudrate = 1.5"))
    assert_one_line_error(cli("rigs", "show", bad), 2, "serial.baudrate", "integer")
    assert_one_line_error(cli("record", "--rig", bad, "-o", tmp_path / "x.h5"), 2,
                          "serial.baudrate")


def test_parse_rejects_bad_rig_name():
    with pytest.raises(RigError, match="key 'name'"):
        parse_rig(SPERLING.replace('name = "sperling-arm"', 'name = "Sperling Arm"', 1), "x")


@pytest.mark.parametrize(("edit", "words"), [
    (lambda t: t.replace("length_m = 0.200", "length_m = -0.200", 1),
     ["key 'geometry.length_m'", "must be between 1e-06 and 1000 m", "-0.2"]),
    (lambda t: t.replace("spool_radius_m = 0.005", "spool_radius_m = 0.0", 1),
     ["spool_radius_m", "must be more than 0 m", "got 0"]),
    (lambda t: t.replace("adc_bits = 10", "adc_bits = 4000", 1),
     ["channels[0].conversion.adc_bits", "between 1 and 32 bits", "4000"]),
    (lambda t: t.replace("reply_timeout_s = 0.5", "reply_timeout_s = -0.5", 1),
     ["key 'serial.reply_timeout_s'", "in (0, 60] s", "-0.5"]),
    (lambda t: t.replace("baudrate = 500000", "baudrate = 0", 1),
     ["key 'serial.baudrate'", "between 300 and 4e+06 baud"]),
])
def test_out_of_range_rig_values_are_one_line_exit_2(tmp_path, cli, edit, words):
    path = tmp_path / "bad.toml"
    text = edit(SPERLING)
    assert text != SPERLING
    path.write_text(text)
    assert_one_line_error(cli("rigs", "show", path), 2, str(path), *words)
