"""The one parameter schema (softlab.params) and the atomic output helper."""

import math

import pytest

from softlab.errors import BadInput, OutputExists
from softlab.params import Param, parse_texts, validate
from softlab.store import atomic_output

RATE = Param(float, 100.0, unit="Hz", doc="sample rate", min=0, min_open=True, max=2000)
COUNT = Param(int, 3, min=2)


def test_ranges_are_judged_and_worded():
    assert RATE.coerce(2000, "x") == 2000.0
    for bad, words in ((0, "in (0, 2000] Hz"), (2000.5, "in (0, 2000] Hz"), (-1, "in (0")):
        with pytest.raises(BadInput, match=rf"x: must be {words}".replace("(", r"\(")
                           .replace("[", r"\[").replace("]", r"\]")):
            RATE.coerce(bad, "x")
    with pytest.raises(BadInput, match="at least 2"):
        COUNT.coerce(1, "x")
    assert COUNT.coerce(4.0, "x") == 4 and isinstance(COUNT.coerce(4.0, "x"), int)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, True, "3", None, [1.0]])
def test_non_numbers_are_refused(bad):
    with pytest.raises(BadInput, match="^x: expected"):
        RATE.coerce(bad, "x")


def test_text_values_parse_nan_and_inf_as_numbers_then_refuse_them():
    assert RATE.parse("0.5", "q") == 0.5
    for text in ("nan", "inf", "-inf", "Infinity", "abc"):
        with pytest.raises(BadInput, match="^q: expected"):
            RATE.parse(text, "q")
    assert parse_texts({"rate": "50"}, {"rate": RATE}, "url") == {"rate": 50.0}
    with pytest.raises(BadInput, match="unknown option 'rat' \\(options: rate\\)"):
        parse_texts({"rat": "50"}, {"rate": RATE}, "url")


def test_validate_fills_defaults_and_names_unknown_and_missing_keys():
    schema = {"rate": RATE, "n": Param(int), "mode": Param(("a", "b"), "a")}
    assert validate({"n": 2}, schema, "f.toml") == {"n": 2, "rate": 100.0, "mode": "a"}
    with pytest.raises(BadInput, match="f.toml: unknown key 'm' \\(allowed: rate, n, mode\\)"):
        validate({"n": 2, "m": 1}, schema, "f.toml")
    with pytest.raises(BadInput, match="f.toml: key 'n' is required"):
        validate({}, schema, "f.toml")
    with pytest.raises(BadInput, match="expected one of 'a', 'b', got 'c'"):
        validate({"n": 1, "mode": "c"}, schema, "f.toml")


def test_lists_check_each_item_and_their_length():
    p = Param("floats", [1.0], min=0, max_items=3)
    assert p.coerce(2, "x") == [2.0]
    with pytest.raises(BadInput, match=r"x\[1\]: must be 0 or more"):
        p.coerce([1, -1], "x")
    with pytest.raises(BadInput, match="at most 3 item"):
        p.coerce([1, 2, 3, 4], "x")


def test_atomic_output_renames_only_when_complete(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_output(target, force=True) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("crash")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]
    with atomic_output(target, force=True) as tmp:
        tmp.write_bytes(b"new")
        assert target.read_bytes() == b"old"
    assert target.read_bytes() == b"new"


def test_atomic_output_refuses_an_input_even_with_force(tmp_path):
    src = tmp_path / "in.h5"
    src.write_bytes(b"data")
    link = tmp_path / "alias.h5"
    link.hardlink_to(src)
    with pytest.raises(OutputExists, match="also an input"), \
            atomic_output(link, force=True, inputs=[src]):
        pass
    assert src.read_bytes() == b"data"


def test_absurd_counts_in_protocol_files_are_one_line_exit_2(tmp_path, cli):
    """Counts are bounded: nothing allocates a plan for 1e11 configurations or cycles."""
    from pathlib import Path

    from .conftest import assert_one_line_error

    root = Path(__file__).resolve().parent.parent / "protocols"
    big = tmp_path / "big.toml"
    big.write_text((root / "lvpcc-56.toml").read_text().replace(
        "configurations = 56", "configurations = 100000000000"))
    assert_one_line_error(cli("record-protocol", big, "-o", tmp_path / "x.h5", "--device",
                              "sim://lvpcc-joint?clock=virtual"), 2,
                          "key 'configurations'", "between 1 and 100000")
    cycles = tmp_path / "cycles.toml"
    cycles.write_text((root / "sperling-cycles.toml").read_text().replace(
        "cycles = 5 ", "cycles = 100000000000 "))
    assert_one_line_error(cli("calibrate", "-p", cycles, "-o", tmp_path / "c.h5", "-d",
                              "sim://sperling-arm?clock=virtual"), 2,
                          "parameter 'cycles'", "between 2 and 1000")
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "c.h5").exists()


def test_rows_are_lists_of_number_lists_with_a_bounded_count():
    rows = Param("rows", min_items=1, max_items=3)
    assert rows.coerce([[0, 0.19], [1.5, 0.18]], "x") == [[0.0, 0.19], [1.5, 0.18]]
    with pytest.raises(BadInput, match=r"x: expected at most 3 row\(s\), got 4"):
        rows.coerce([[0]] * 4, "x")
    with pytest.raises(BadInput, match=r"x\[1\]\[0\]: expected a list of rows of numbers, got .a."):
        rows.coerce([[0], ["a"]], "x")
    with pytest.raises(BadInput, match="x: expected a list of rows of numbers"):
        rows.coerce([1, 2], "x")
