"""The wire codec: checks, commands, replies, bulk sample decoding."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from softlab.device.codec import (
    COMMANDS,
    CorruptLine,
    Identification,
    crc16,
    decode_block,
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


# --- the block decoder against the per-line reference ---------------------------------------
def _same_decode(lines, n_channels, require_check):
    """decode_block's result is decode_lines's, to the bit (NaN payloads and -0.0 included)."""
    ref = decode_lines(lines, n_channels, require_check)
    got = decode_block(lines, n_channels, require_check)
    assert (got.corrupt, got.lead_bad, got.tail_bad) == (ref.corrupt, ref.lead_bad, ref.tail_bad)
    assert got.others == ref.others and [type(x) for x in got.others] == \
        [type(x) for x in ref.others]
    for a, b in ((got.seq, ref.seq), (got.board_us, ref.board_us), (got.values, ref.values)):
        assert a.shape == b.shape and a.dtype == b.dtype
        assert a.tobytes() == b.tobytes()
    return ref


def _stream(n, seed, formats=("%.7f", "%.7f", "%.1f", "%d")):
    rng = np.random.default_rng(seed)
    seq = np.arange(n) + 2**32 - n          # up to the last sequence number
    us = seq * 7 % 2**32
    values = np.column_stack([rng.normal(0, 10.0 ** rng.integers(-9, 8), n) for _ in formats])
    values[rng.random(values.shape) < 0.05] = 0.0
    values[rng.random(values.shape) < 0.02] = -0.0
    return encode_samples(seq, us, values, list(formats)), seq, values


def test_block_decoder_equals_the_reference_on_a_valid_stream():
    lines, seq, values = _stream(400, 1)
    for split in (bytes, bytearray):  # the link's lines are bytearrays (a buffer's split)
        raw = split(b"".join(lines)).split(b"\n")[:-1]
        for check in (True, False):
            ref = _same_decode(raw, 4, check)
            assert ref.corrupt == 0 and len(ref.seq) == 400
            np.testing.assert_array_equal(ref.values[:, 3], np.trunc(values[:, 3]))
    # the numbers as a person reads them: one independent parse per field
    raw = [line[1:-6] for line in lines]
    expected = np.array([[float(x) for x in r.split(b",")] for r in raw])
    got = decode_block([line[:-1] for line in lines], 4, True)
    assert got.values.tobytes() == expected[:, 2:].tobytes()


def test_block_decoder_equals_the_reference_on_damaged_streams():
    lines, _, _ = _stream(60, 2)
    body = [line[:-1] for line in lines]
    crafted = [
        *body[:5],
        body[5][:40],                                    # cut short: check fails
        b"", b"\r", b"hello", b"Kg", encode_line("Kg")[:-1] + b"\r",
        encode_line("D1,2,3")[:-1],                      # valid check, wrong field count
        encode_line("D1,2,3,4,5,6,7")[:-1],              # one field too many
        encode_line("D1,2,1e3,4,5,6")[:-1],              # valid, an exponent (reference parse)
        encode_line("D1,2,nan,4,5,6")[:-1],              # NaN: the board's "no reading"
        encode_line("D1,2,inf,4,5,6")[:-1],              # infinite: rejected
        encode_line("D-1,2,3,4,5,6")[:-1],               # negative sequence number
        encode_line("D1,2.5,3,4,5,6")[:-1],              # fractional board time
        encode_line("D1,2,-0.000,4,-0,6")[:-1],          # negative zeros
        encode_line("D1,2,1.2.3,4,5,6")[:-1],            # two points
        encode_line("D1,2,-,4,5,6")[:-1], encode_line("D1,2,.5,4,5,6")[:-1],
        encode_line("D1,2,5.,4,5,6")[:-1], encode_line("D1,2,5-3,4,5,6")[:-1],
        encode_line("D1,2,,4,5,6")[:-1], encode_line("D1,2,--5,4,5,6")[:-1],
        encode_line("D1,2,1234567890123456,4,5,6")[:-1],  # 16 digits
        encode_line("D1,2,2e12,4,5,6")[:-1], encode_line("D1,2,+5,4,5,6")[:-1],
        encode_line("D1,2, 5,4,5,6")[:-1],
        body[6][:-4] + body[6][-4:].lower(),             # lower-case check digits
        body[7] + b"\r", body[8].replace(b"*", b"#"),
        b"D1,2,3,4,5,6", b"D1,2,3,4,5,6\r", b"D1,2,3,4,5\x07,6", b"D1*2,3,4,5,6",
        *body[9:],
    ]
    for check in (True, False):
        _same_decode(crafted, 4, check)
        _same_decode(crafted[5:-51], 4, check)           # no good sample at all
        _same_decode(crafted[:1] + crafted[5:-51], 4, check)
        for i in range(0, len(crafted), 7):              # alone, and in every block split
            _same_decode(crafted[i:i + 7], 4, check)
            _same_decode([crafted[i]], 4, check)
    _same_decode([], 4, True)
    _same_decode([b"", b""], 4, False)


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 40), flips=st.integers(0, 6),
       check=st.booleans(), tail=st.integers(0, 80))
def test_block_decoder_equals_the_reference_on_random_damage(seed, n, flips, check, tail):
    """A stream with random bytes replaced, inserted or deleted, split into lines at its
    newlines, the last line partial: both decoders agree on every line."""
    lines, _, _ = _stream(n, seed)
    data = bytearray(b"".join(lines))
    rng = np.random.default_rng(seed)
    alphabet = b"0123456789.,-*D\r\n ABCDEFaef+"
    for _ in range(flips):
        at = int(rng.integers(0, len(data)))
        kind = rng.integers(0, 3)
        byte = alphabet[rng.integers(0, len(alphabet))] if rng.random() < 0.8 else \
            int(rng.integers(0, 256))
        if kind == 0:
            data[at] = byte
        elif kind == 1:
            data.insert(at, byte)
        else:
            del data[at]
    data = data[:len(data) - tail] if tail < len(data) else data
    _same_decode(bytes(data).split(b"\n"), 4, check)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(fields=st.lists(st.lists(st.one_of(
    st.from_regex(rb"\A-?[0-9]{1,16}(\.[0-9]{1,16})?\Z"),
    st.binary(max_size=6),
    st.sampled_from([b"nan", b"-0", b"1e5", b"inf", b" 7", b"0x1f"])),
    min_size=3, max_size=3), min_size=1, max_size=8), check=st.booleans())
def test_block_decoder_equals_the_reference_on_random_fields(fields, check):
    """Sample lines of arbitrary fields (plain decimals up to 16 digits, any bytes), each with
    a valid check or none: both decoders agree."""
    lines = []
    for row in fields:
        payload = b"D" + b",".join(row)
        if b"\n" in payload:
            continue
        lines.append(b"%s*%04X" % (payload, crc16(payload)) if check else payload)
    _same_decode(lines, 1, check)
