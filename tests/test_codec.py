"""The wire codec: checks, commands, replies, bulk sample decoding."""

from __future__ import annotations

import numpy as np
import pytest

from softlab.device.codec import (
    COMMANDS,
    CorruptLine,
    Identification,
    crc16,
    decode_line,
    decode_lines,
    encode_command,
    encode_line,
    encode_samples,
    parse_command,
)
from softlab.errors import ProtocolError


def test_crc_is_ccitt_false():
    assert crc16(b"123456789") == 0x29B1  # the standard check value of CRC-16/CCITT-FALSE


def test_line_round_trip_and_legacy_lines():
    line = encode_line("R1234.5,987.0,1000.0,500,200,1234")
    assert line.endswith(b"\n") and b"*" in line
    assert decode_line(line) == b"R1234.5,987.0,1000.0,500,200,1234"
    # The thesis's firmware sends plain lines: accepted unless checks are required.
    plain = b"R1234.5,987.0,1000.0,500,200,1234"
    assert decode_line(plain + b"\r\n") == plain
    with pytest.raises(CorruptLine):
        decode_line(b"R1234.5,987.0\n", require_check=True)


def test_every_single_byte_substitution_is_rejected():
    line = encode_line("D41,1234567,3127.8,3166.7,3328.1,0,0,0")[:-1]
    rejected = 0
    for i in range(len(line)):
        for value in range(32, 127):
            if value == line[i]:
                continue
            garbled = line[:i] + bytes([value]) + line[i + 1 :]
            with pytest.raises(CorruptLine):
                decode_line(garbled, require_check=True)
            rejected += 1
    assert rejected == len(line) * 94


def test_commands_follow_the_table():
    # Speeds go out with four decimals (the PWM has 8 bits): 0.99999 -> 1.
    assert encode_command("s", 0.99999, 0.04, -1) == encode_line("s1,0.04,-1")
    assert encode_command("t", 100, 200, 0) == encode_line("t100,200,0")
    assert encode_command("x", check=False) == b"x\n"
    with pytest.raises(ValueError, match="outside"):
        encode_command("s", 1.5, 0, 0)
    with pytest.raises(ValueError, match="unknown"):
        encode_command("q")
    cmd, values = parse_command(b"g500")
    assert cmd is COMMANDS["g"] and values == [500.0]
    for bad, word in [(b"q", "unknown"), (b"s1,x", "bad argument"), (b"g5000", "range"),
                      (b"x1", "no argument"), (b"c1,2", "number of arguments")]:
        with pytest.raises(ValueError, match=word):
            parse_command(bad)


def test_identification_round_trip():
    ident = Identification("sperling-arm", "1.0.0", 1, (("stretch1", "ohm"), ("count1", "count")))
    assert Identification.decode(ident.encode().encode()) == ident
    with pytest.raises(ProtocolError, match="malformed identification"):
        Identification.decode(b"Isperling-arm,1.0")
    with pytest.raises(ProtocolError):
        Identification.decode(b"Iboard,fw,1,nounit")


def test_bulk_decoding_matches_the_encoder_and_rejects_bad_lines():
    rng = np.random.default_rng(0)
    seq = np.arange(100, 150)
    us = seq * 1000
    values = np.column_stack([rng.uniform(2000, 4000, (50, 3)).round(1),
                              rng.integers(0, 700, (50, 3))])
    lines = encode_samples(seq, us, values, ["%.1f"] * 3 + ["%d"] * 3)
    lines = [line[:-1] for line in lines]
    lines[3] = lines[3].replace(b",", b";", 1)          # garbled: check fails
    lines[7] = encode_line("D107,107000,1,2,3")[:-1]      # valid check, wrong field count
    lines.insert(10, encode_line("Kg")[:-1])             # a reply in the stream
    decoded = decode_lines(lines, 6, require_check=True)
    keep = np.ones(50, bool)
    keep[[3, 7]] = False
    np.testing.assert_array_equal(decoded.seq, seq[keep])
    np.testing.assert_array_equal(decoded.board_us, us[keep])
    np.testing.assert_array_equal(decoded.values, values[keep])
    assert decoded.corrupt == 2
    assert decoded.others == [b"Kg"]


def test_bulk_decoding_of_a_non_numeric_field_counts_it_corrupt():
    good = encode_line("D1,1000,1.5")[:-1]
    bad = encode_line("D2,2000,abc")[:-1]
    decoded = decode_lines([good, bad], 1, require_check=True)
    assert decoded.seq.tolist() == [1] and decoded.corrupt == 1
