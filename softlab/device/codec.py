"""The wire codec: lines, integrity checks, commands and replies (``docs/protocol.md``).

Every line is ASCII, ``\\n``-terminated, and may end in ``*hhhh``: the CRC-16/CCITT-FALSE
(polynomial 0x1021, initial value 0xFFFF) of the bytes before the ``*``, as four upper-case hex
digits. Boards of protocol 1 check every line both ways; plain lines without a check still parse
(the thesis's firmware, protocol 0).

The command table below is the single description of what the host may send: letter, arguments,
their types and ranges. The simulated boards and the firmware implement the same table.
"""

from __future__ import annotations

import binascii
import itertools
import operator
import re
import warnings
from dataclasses import dataclass

import numpy as np

from softlab.errors import ProtocolError

PROTOCOL_VERSION = 1
CRC_INIT = 0xFFFF
#: The receive buffer of the Uno (bytes) and the longest command line the firmware takes.
RX_BUFFER_BYTES = 64
LINE_MAX = 96
_INTEGER = re.compile(rb"[+-]?[0-9]{1,12}")


def crc16(payload: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``payload`` (``crc16(b"123456789") == 0x29B1``)."""
    return binascii.crc_hqx(payload, CRC_INIT)


def encode_line(payload: str | bytes, check: bool = True) -> bytes:
    """One wire line: ``payload*hhhh\\n`` (or ``payload\\n`` without a check)."""
    data = payload.encode("ascii") if isinstance(payload, str) else payload
    if b"*" in data or b"\n" in data:
        raise ValueError(f"payload may not contain '*' or a newline: {data!r}")
    if not check:
        return data + b"\n"
    return b"%s*%04X\n" % (data, crc16(data))


class CorruptLine(ValueError):
    """A line failed its integrity check or is malformed."""


def decode_line(line: bytes, require_check: bool = False) -> bytes:
    """The payload of one line (without terminator); raises :class:`CorruptLine`.

    ``line`` may still end in ``\\r`` or ``\\n``. A line without ``*hhhh`` is accepted only when
    ``require_check`` is false.
    """
    line = line.rstrip(b"\r\n")
    star = line.rfind(b"*")
    if star < 0:
        if require_check or not _printable(line):
            raise CorruptLine("line without integrity check")
        return line
    payload, check = line[:star], line[star + 1 :]
    if check != b"%04X" % crc16(payload):  # exactly four upper-case hex digits
        raise CorruptLine("check mismatch")
    return payload


def _printable(data: bytes) -> bool:
    return all(32 <= b < 127 for b in data)


# --- host -> board commands -----------------------------------------------------------------
@dataclass(frozen=True)
class Command:
    """One command of the wire protocol.

    ``args``: "none", "int", "float-list" (one value per actuator) or "int-list".
    ``low``/``high``: the range every argument must lie in (inclusive), or None.
    ``reply``: the letter that starts the board's reply (``K`` = acknowledgement).
    """

    letter: str
    name: str
    args: str
    reply: str
    low: float | None = None
    high: float | None = None
    doc: str = ""


COMMANDS: dict[str, Command] = {c.letter: c for c in (
    Command("i", "identify", "none", "I", doc="identification line: board, firmware, channels"),
    Command("r", "read", "none", "R", doc="one reading of every channel"),
    Command("s", "speeds", "float-list", "K", -1.0, 1.0, "motor speeds / efforts in [-1, 1]"),
    Command("t", "targets", "int-list", "K", -(2**31), 2**31 - 1, "target counters"),
    Command("c", "calibrate-counters", "int", "K", -(2**31), 2**31 - 1,
            "pull every tendon to its stop, then set all counters to the value"),
    Command("a", "set-counters", "int", "K", -(2**31), 2**31 - 1, "set all counters"),
    Command("g", "stream", "int", "K", 0, 2000, "stream samples at N Hz; 0 stops streaming"),
    Command("w", "watchdog", "int", "K", 0, 60000,
            "stop the actuators after N ms without a command; 0 disables"),
    Command("x", "stop-all", "none", "K", doc="stop every actuator and streaming"),
    Command("k", "keepalive", "none", "K", doc="no-op that resets the watchdog"),
)}


def _fmt(value: float) -> str:
    text = f"{value:.4f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def encode_command(letter: str, *args: float, check: bool = True) -> bytes:
    """Validate ``args`` against the command table and encode the command line."""
    try:
        cmd = COMMANDS[letter]
    except KeyError:
        raise ValueError(f"unknown command {letter!r}") from None
    if cmd.args == "none":
        if args:
            raise ValueError(f"command {letter!r} takes no argument")
        text = letter
    else:
        if cmd.args in ("int", ) and len(args) != 1:
            raise ValueError(f"command {letter!r} takes one argument")
        if not args:
            raise ValueError(f"command {letter!r} needs arguments")
        for value in args:
            if not np.isfinite(value) or (cmd.low is not None and value < cmd.low) or (
                    cmd.high is not None and value > cmd.high):
                raise ValueError(f"command {letter!r}: argument {value} outside "
                                 f"[{cmd.low}, {cmd.high}]")
        if cmd.args in ("int", "int-list"):
            text = letter + ",".join(str(int(round(v))) for v in args)
        else:
            text = letter + ",".join(_fmt(float(v)) for v in args)
    return encode_line(text, check=check)


def parse_command(payload: bytes) -> tuple[Command, list[float]]:
    """Board side: the command and its arguments from a decoded payload; raises ValueError."""
    if not payload:
        raise ValueError("empty command")
    letter = chr(payload[0])
    cmd = COMMANDS.get(letter)
    if cmd is None:
        raise ValueError(f"unknown command '{letter}'")
    rest = payload[1:]
    if cmd.args == "none":
        if rest:
            raise ValueError(f"'{letter}' takes no argument")
        return cmd, []
    fields = rest.split(b",") if rest else []
    if cmd.args in ("int", "int-list") and not all(_INTEGER.fullmatch(x) for x in fields):
        raise ValueError(f"'{letter}': bad argument (whole numbers only)")
    try:
        values = [float(x) for x in fields]
    except ValueError:
        raise ValueError(f"'{letter}': bad argument") from None
    if not values or (cmd.args == "int" and len(values) != 1):
        raise ValueError(f"'{letter}': wrong number of arguments")
    for v in values:
        if not np.isfinite(v) or (cmd.low is not None and v < cmd.low) or (
                cmd.high is not None and v > cmd.high):
            raise ValueError(f"'{letter}': argument out of range")
    return cmd, values


# --- board -> host replies ------------------------------------------------------------------
@dataclass(frozen=True)
class Identification:
    """What an ``I`` line says: ``I<board>,<firmware>,<protocol>,<name>:<unit>,...``."""

    board: str
    firmware: str
    protocol: int
    channels: tuple[tuple[str, str], ...]

    def encode(self) -> str:
        chans = ",".join(f"{n}:{u}" for n, u in self.channels)
        return f"I{self.board},{self.firmware},{self.protocol},{chans}"

    @classmethod
    def decode(cls, payload: bytes) -> Identification:
        try:
            text = payload.decode("ascii")
            if not text.startswith("I"):
                raise ValueError
            board, firmware, protocol, *chans = text[1:].split(",")
            channels = tuple(tuple(c.split(":", 1)) for c in chans)
            if any(len(c) != 2 or not c[0] for c in channels):
                raise ValueError
            return cls(board, firmware, int(protocol), channels)  # type: ignore[arg-type]
        except ValueError:
            raise ProtocolError(f"malformed identification line {payload[:80]!r}") from None


def encode_error(code: int, message: str) -> str:
    return f"E{code},{message}"


ERROR_CODES = {
    1: "unknown command",
    2: "bad argument",
    3: "out of range",
    4: "check mismatch",
    5: "watchdog: actuators stopped",
    6: "receive buffer overrun",
}


@dataclass
class DecodedStream:
    """Sample lines decoded in bulk. ``values`` has shape (n, n_channels)."""

    seq: np.ndarray
    board_us: np.ndarray
    values: np.ndarray
    corrupt: int
    others: list[bytes]
    #: Rejected sample lines before the first good sample / after the last good one (all of
    #: them when there is no good sample): sequence gaps cannot see these.
    lead_bad: int = 0
    tail_bad: int = 0


def decode_lines(lines: list[bytes], n_channels: int, require_check: bool) -> DecodedStream:
    """Check and split raw lines: ``D`` samples parsed in bulk, other payloads returned as is.

    A line that fails its check, a sample with the wrong number of fields, a non-numeric field,
    an infinite or absurd value (:data:`ABSURD`) or a sequence number or board time outside
    0 .. 2**32 - 1 is counted in ``corrupt`` and dropped: no value of it reaches the caller.
    """
    n_fields = n_channels + 2
    n_commas = n_fields - 1
    samples: list[bytes] = []
    others: list[bytes] = []
    corrupt = 0
    crc = binascii.crc_hqx
    bad_at: list[int] = []  # for each rejected sample line, how many good samples preceded it
    for line in lines:
        if corrupt > len(bad_at):
            bad_at.append(len(samples))
        if line.endswith(b"\r"):
            line = line[:-1]
        star = len(line) - 5
        if star >= 0 and line[star : star + 1] == b"*":
            payload = line[:star]
            if line[star + 1 :] != b"%04X" % crc(payload, CRC_INIT):
                corrupt += 1
                continue
        elif require_check or b"*" in line or not _printable(line):
            corrupt += 1
            continue
        else:
            payload = line
        if payload[:1] == b"D":
            if payload.count(b",") != n_commas:
                corrupt += 1
                continue
            samples.append(payload[1:])
        elif payload:
            others.append(payload)
    if corrupt > len(bad_at):
        bad_at.append(len(samples))
    return _tabulate(samples, n_fields, corrupt, others, bad_at)


def _tabulate(samples: list[bytes], n_fields: int, corrupt: int, others: list[bytes],
              bad_at, parsed: np.ndarray | None = None) -> DecodedStream:
    """The checked sample payloads (without their ``D``) as a :class:`DecodedStream`;
    ``bad_at``: for each line rejected so far, how many samples preceded it; ``parsed``: their
    numbers when already parsed (``(n, n_fields)``), else parsed here."""
    n_channels = n_fields - 2
    if not samples:
        empty = np.empty(0)
        return DecodedStream(empty.astype(np.int64), empty, np.empty((0, n_channels)),
                             corrupt, others, 0, corrupt)
    if parsed is not None:  # the block decoder's table (plain decimals): checked per row
        st = parsed[:, :2]
        kept = ~(np.any(st < 0, axis=1) | np.any(st != np.floor(st), axis=1)
                 | np.any(st >= COUNTER_WRAP, axis=1)) & np.all(plausible_values(parsed[:, 2:]),
                                                                 axis=1)
        table = parsed if kept.all() else parsed[kept]
        corrupt += int(np.count_nonzero(~kept))
    else:
        table, kept, corrupt = _parse_table(samples, n_fields, corrupt)
    # Where each rejected line lies relative to the good samples (a malformed number is a
    # rejected line at its own position).
    positions = np.concatenate([np.asarray(bad_at, float), np.flatnonzero(~kept) + 0.5])
    index = np.flatnonzero(kept)
    if len(index):
        lead = int(np.count_nonzero(positions <= index[0]))
        tail = int(np.count_nonzero(positions > index[-1]))
    else:
        lead, tail = 0, len(positions)
    return DecodedStream(table[:, 0].astype(np.int64), table[:, 1], table[:, 2:], corrupt, others,
                         lead, tail)



def _parse_table(samples: list[bytes], n_fields: int, corrupt: int):
    """The reference parse: all samples in one call, else one by one (a malformed one is
    counted in ``corrupt`` and left out); returns (table, kept, corrupt)."""
    try:
        return _parse_numbers(samples, n_fields), np.ones(len(samples), bool), corrupt
    except ValueError:
        pass
    good = []
    kept = np.zeros(len(samples), bool)
    for i, s in enumerate(samples):
        try:
            good.append(_parse_numbers([s], n_fields)[0])
            kept[i] = True
        except ValueError:
            corrupt += 1
    return np.array(good).reshape(-1, n_fields), kept, corrupt


def _parse_numbers(samples: list[bytes], n_fields: int) -> np.ndarray:
    """Parse comma-separated sample payloads into an (n, n_fields) table, in one C call."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numpy warns (and stops) at a malformed number
        table = np.fromstring(b",".join(samples), dtype=np.float64, sep=",")
    if table.size != len(samples) * n_fields:
        raise ValueError("malformed number in a sample")
    table = table.reshape(-1, n_fields)
    seq_and_time = table[:, :2]
    if np.any(seq_and_time < 0) or np.any(seq_and_time != np.floor(seq_and_time)) or \
            np.any(seq_and_time >= COUNTER_WRAP):
        raise ValueError("sequence and time must be integers from 0 to 2**32 - 1")
    if not np.all(plausible_values(table[:, 2:])):
        raise ValueError("a value is infinite or absurdly large")
    return table


#: The board's sequence number and microsecond clock wrap at 2**32 (docs/protocol.md).
COUNTER_WRAP = 2**32
#: No channel of any rig comes near this in SI units (counters are 32-bit, resistances are
#: below 1e10 ohm): a larger value, or an infinity, is a corrupt line whatever its check says.
ABSURD = 1e12


def plausible_values(values: np.ndarray) -> np.ndarray:
    """Per value: finite and within :data:`ABSURD` (NaN, the board's "no reading", passes)."""
    values = np.asarray(values, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.isnan(values) | (np.abs(values) <= ABSURD)


def encode_samples(seq: np.ndarray, board_us: np.ndarray, values: np.ndarray,
                   formats: list[str], check: bool = True) -> list[bytes]:
    """Board side: the ``D`` lines of many samples at once (used by the simulators).

    ``formats`` gives one printf-style format per channel (``"%.1f"``, ``"%d"``).
    """
    fmt = "D%d,%d," + ",".join(formats)
    rows = np.column_stack([seq, board_us, values]).tolist()
    crc = binascii.crc_hqx
    out = []
    for row in rows:
        payload = (fmt % tuple(row)).encode("ascii")
        out.append(b"%s*%04X\n" % (payload, crc(payload, CRC_INIT)) if check else payload + b"\n")
    return out


# --- the block decoder ----------------------------------------------------------------------
#: Byte classes: 0-15 the value of an upper-case hex digit, else -1.
_HEX_VALUE = np.full(256, -1, np.int64)
_HEX_VALUE[np.frombuffer(b"0123456789ABCDEF", np.uint8)] = np.arange(16)
#: The printable bytes but '*': an unchecked line with any other byte is bad.
_PRINTABLE_NOT_STAR = bytes(b for b in range(32, 127) if b != ord("*"))
#: Exact powers of ten (each a float equal to the integer).
_POW10 = np.array([float(10**k) for k in range(23)])
#: At most this many digits in a field parsed by the block decoder (< 2**53: exact integers).
_MAX_DIGITS = 15


def decode_block(lines: list[bytes], n_channels: int, require_check: bool) -> DecodedStream:
    """:func:`decode_lines` for a whole block at once: the same result for every input.

    The lines are joined into one buffer and classified with array operations (a trailing
    ``\\r``, the ``*hhhh`` check against the lines' CRCs, computed by ``binascii`` in one
    ``map``, the unchecked lines' characters, the field counts from the commas of the joined
    samples); the numbers are parsed from the joined fields at once when every field is a
    plain decimal (:func:`_parse_plain_decimals`), else by :func:`decode_lines`'s own parse.
    :func:`decode_lines` stays the reference (tested against it on valid, corrupted and
    random streams).
    """
    n = len(lines)
    n_fields = n_channels + 2
    lens = np.fromiter(map(len, lines), np.int64, n)
    if n == 0 or not lens.any():
        return decode_lines(lines, n_channels, require_check)
    buf = np.frombuffer(b"".join(lines), np.uint8)
    ends = np.cumsum(lens)
    starts = ends - lens
    has_cr = (lens > 0) & (buf[np.maximum(ends - 1, 0)] == 13)
    length = lens - has_cr                                   # without the trailing '\r'
    star = starts + length - 5
    checked = (length >= 5) & (buf[np.maximum(star, 0)] == 42)
    plen = np.where(checked, length - 5, length)             # the payload's length
    ok = np.ones(n, bool)
    if checked.any():
        pick = np.flatnonzero(checked)
        chosen = lines if len(pick) == n else [lines[i] for i in pick.tolist()]
        payloads = map(operator.getitem, chosen, map(slice, plen[pick].tolist()))
        crcs = np.fromiter(map(binascii.crc_hqx, payloads, itertools.repeat(CRC_INIT)),
                           np.int64, len(pick))
        nibbles = _HEX_VALUE[buf[(star[pick] + 1)[:, None] + np.arange(4)]]
        ok[pick] = (nibbles >= 0).all(axis=1) & (nibbles @ (4096, 256, 16, 1) == crcs)
    if not checked.all():
        plain = ~checked
        if require_check:
            ok[plain] = False
        else:
            pick = np.flatnonzero(plain)
            chosen = lines if len(pick) == n else [lines[i] for i in pick.tolist()]
            left = map(operator.methodcaller("translate", None, _PRINTABLE_NOT_STAR), chosen)
            # what is left is the bad bytes and a trailing '\r' (stripped before the check)
            ok[pick] = np.fromiter(map(len, left), np.int64, len(pick)) == has_cr[pick]
    first = buf[np.minimum(starts, len(buf) - 1)]
    is_d = ok & (plen > 0) & (first == ord("D"))
    samples = _payloads(lines, is_d, plen, n)
    text = b",".join(samples)
    commas = np.flatnonzero(np.frombuffer(text, np.uint8) == 44)
    if not _fields_as_expected(commas, samples, n_fields):
        # a sample with another number of fields (rare): count every line's commas
        counts = np.fromiter(map(operator.methodcaller("count", b","), lines), np.int64, n)
        ok &= ~is_d | (counts == n_fields - 1)
        samples = _payloads(lines, is_d & ok, plen, n)
        text = b",".join(samples)
        commas = np.flatnonzero(np.frombuffer(text, np.uint8) == 44)
    sample = is_d & ok
    rejected = ~ok
    other = ok & ~is_d & (plen > 0)
    others = [lines[i][:p] for i, p in zip(np.flatnonzero(other).tolist(),
                                            plen[other].tolist(), strict=True)]
    before = np.cumsum(sample) - sample                      # samples before each line
    bad_at = before[rejected]
    corrupt = int(np.count_nonzero(rejected))
    parsed = _parse_plain_decimals(text, commas, len(samples) * n_fields) if samples else None
    if parsed is not None:
        parsed = parsed.reshape(-1, n_fields)
    return _tabulate(samples, n_fields, corrupt, others, bad_at, parsed)


def _payloads(lines, which: np.ndarray, plen: np.ndarray, n: int) -> list:
    """The payloads without their ``D`` of the lines ``which``."""
    chosen = lines if which.all() else [lines[i] for i in np.flatnonzero(which).tolist()]
    return list(map(operator.getitem, chosen, map(slice, itertools.repeat(1),
                                                  plen[which].tolist())))


def _fields_as_expected(commas: np.ndarray, samples: list, n_fields: int) -> bool:
    """Whether each of the ``samples`` (joined by commas at ``commas``) has ``n_fields``
    fields: as many commas in all, and the joining ones where they fall."""
    k = len(samples)
    if len(commas) != max(k * n_fields - 1, 0):
        return False
    if k < 2:
        return True
    joins = np.cumsum(np.fromiter(map(len, samples), np.int64, k) + 1)[:-1] - 1
    return bool((commas[n_fields - 1::n_fields] == joins).all())


def _parse_plain_decimals(text: bytes, commas: np.ndarray, count: int) -> np.ndarray | None:
    """The ``count`` comma-separated fields of ``text`` (its commas at ``commas``) as floats
    when every one is a plain decimal ``-?[0-9]+(.[0-9]+)?`` of at most :data:`_MAX_DIGITS`
    digits; else None.

    The digits without the point are parsed as integers (one numpy call), then divided by
    ``10**places``: two exact floats, so the quotient is the correctly rounded decimal."""
    if len(commas) != count - 1 or text.translate(None, b"0123456789.,-") or \
            text[:1] in b",." or text[-1:] in b",.-":
        return None                  # a byte no plain decimal holds, or one at an end
    u = np.frombuffer(text, np.uint8)
    other = u < 48                   # ',' '-' '.' (44, 45, 46); the digits are 48-57
    pairs = np.flatnonzero(other[:-1] & other[1:])
    if not ((u[pairs] == 44).all() and (u[pairs + 1] == 45).all()) or \
            np.count_nonzero(u == 45) != len(pairs) + (u[0] == 45):
        return None                  # two of them side by side (but ",-"), a '-' inside
    # Now every field is -?D(.D)* with D a run of digits: one point at most, and few digits.
    fe = np.append(commas, len(u))                           # one past each field's last byte
    width = fe - np.concatenate([[0], commas + 1])
    digits = text.replace(b".", b"")
    places = np.zeros(count, np.int64)
    if len(digits) < len(text):
        # each field's points: its width less its width without them (one at most)
        bare = np.flatnonzero(np.frombuffer(digits, np.uint8) == 44)
        dotted = width - np.diff(bare, prepend=-1, append=len(digits)) + 1
        if dotted.max() > 1:
            return None
        field = np.flatnonzero(dotted)
        places[field] = fe[field] - np.flatnonzero(u == 46) - 1
        width -= dotted
    if width.max() > _MAX_DIGITS:                            # (a '-' counted: stricter)
        return None
    whole = np.fromstring(digits, dtype=np.int64, sep=",")
    if whole.size != count:
        return None
    value = whole / _POW10[places]      # exact over exact, rounded once; -x/y == -(x/y)
    zero = whole == 0
    if b"-0" in text and zero.any():    # "-0.00": -0.0, as strtod reads it
        fs = np.concatenate([[0], commas + 1])
        value[zero & (u[fs] == 45)] = -0.0
    return value
