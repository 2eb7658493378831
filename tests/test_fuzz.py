"""Property-based tests (Hypothesis): any generated input ends in a result or a one-line
SoftlabError (exit 2 or 3), never another exception, a hang, a traceback, a numpy warning on
stderr, or a changed file that was not an output.

Deterministic (``derandomize=True``) and small (``max_examples``) so the suite stays fast.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import io
import re
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from softlab.cli import main
from softlab.device import REPLAY_OPTIONS, SIM_OPTIONS, _options, open_device
from softlab.device.codec import (
    COMMANDS,
    CorruptLine,
    Identification,
    decode_line,
    decode_lines,
    encode_command,
    encode_line,
    parse_command,
)
from softlab.device.sim import SimTransport, make_board
from softlab.errors import ProtocolError, SoftlabError
from softlab.rigs import RIGS_DIR, load_rig, parse_rig

from .conftest import REPLAYS, ROOT

FUZZ = settings(deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def fuzz(n: int) -> settings:
    """Deterministic settings with ``n`` examples."""
    return settings(FUZZ, max_examples=n)

#: Numbers as a hostile user types them: NaN, infinities, negatives, zeros, tiny, huge, junk.
NASTY_NUMBERS = ["nan", "-nan", "inf", "-inf", "Infinity", "-1", "0", "-0", "1e-300", "1e300",
                 "0.5", "1.5", "2", "4000", "-2147483649", "4294967296", "1e11", "0x10", "1_0",
                 "", " ", "true", "[1, 2]", "abc", "1,2", "'1'", "\"x\""]
number_text = st.one_of(st.sampled_from(NASTY_NUMBERS),
                        st.floats(allow_nan=True, allow_infinity=True).map(repr),
                        st.integers(-(2**40), 2**40).map(str),
                        st.text(alphabet=st.characters(codec="ascii"), max_size=8))


def _ends_well(call):
    """Run ``call``; a result or a one-line SoftlabError is fine, anything else fails."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # numpy warnings are bugs here
        try:
            return call()
        except SoftlabError as exc:
            assert "\n" not in str(exc), str(exc)
            assert exc.exit_code in (2, 3)
            return exc


# --- device URLs --------------------------------------------------------------------------------
@fuzz(100)
@given(st.dictionaries(st.sampled_from([*SIM_OPTIONS, "colour", "Seed", ""]), number_text,
                       max_size=4))
def test_sim_url_options_are_judged_by_their_ranges(opts):
    query = "&".join(f"{k}={v}" for k, v in opts.items())
    result = _ends_well(lambda: _options("sim://x", query, SIM_OPTIONS))
    if isinstance(result, dict):
        for key, value in result.items():
            assert SIM_OPTIONS[key].coerce(value, key) == value  # within the declared range


@fuzz(100)
@given(st.dictionaries(st.sampled_from([*REPLAY_OPTIONS, "x"]), number_text, max_size=3))
def test_replay_url_options_are_judged_by_their_ranges(opts):
    query = "&".join(f"{k}={v}" for k, v in opts.items())
    result = _ends_well(lambda: _options("replay://x.h5", query, REPLAY_OPTIONS))
    if isinstance(result, dict) and "speed" in result:
        assert 1e-3 <= result["speed"] <= 1e6


@fuzz(25)
@given(st.sampled_from(["sim://", "replay://", "avr://", "ftp://", "sim:", "", "sim:///"]),
       st.text(alphabet=st.characters(codec="ascii", exclude_categories=["Cc"]), max_size=20),
       st.sampled_from(["", "?clock=virtual", "?seed=-1", "?speed=nan", "?clock=virtual&seed=1",
                        "?protocol=0&clock=virtual", "?%", "?&&", "?seed=1&seed=x"]))
def test_device_urls_open_or_fail_in_one_line(scheme, body, query):
    if scheme == "" and not body:
        return  # the default device
    url = scheme + body + query
    if scheme == "" and ("/" in body or body.startswith(".")):
        return  # a serial port path: not this test's business
    dev = _ends_well(lambda: open_device(url))
    if not isinstance(dev, SoftlabError) and dev is not None:
        dev.close()


# --- rig files ----------------------------------------------------------------------------------
RIG_TEXTS = {p.stem: p.read_text() for p in sorted(RIGS_DIR.glob("*.toml"))}
_NUMBER = re.compile(r"(?<=[=\[,]\s)-?\d+(\.\d+)?([eE][-+]?\d+)?")


def _mutate(text: str, picks: list[tuple[int, str]]) -> str:
    """Replace some numeric literals of a TOML text by generated ones."""
    spans = [m.span() for m in _NUMBER.finditer(text)]
    if not spans:
        return text
    out = text
    for index, new in sorted({(i % len(spans), v) for i, v in picks}, reverse=True):
        a, b = spans[index]
        out = out[:a] + new + out[b:]
        spans = [m.span() for m in _NUMBER.finditer(out)] or spans
    return out


toml_value = st.sampled_from(["-1", "0", "-0.0", "nan", "inf", "-inf", "1e300", "4000",
                              "1e-300", "\"x\"", "true", "[]", "[1, 2]", "-2147483649", "2.5"])


@fuzz(80)
@given(st.sampled_from(sorted(RIG_TEXTS)), st.lists(st.tuples(st.integers(0, 400), toml_value),
                                                    min_size=1, max_size=3))
def test_rig_files_with_generated_values_load_or_fail_in_one_line(name, picks):
    from softlab.device.base import _plausibility_limits

    rig = _ends_well(lambda: parse_rig(_mutate(RIG_TEXTS[name], picks), source="fuzz.toml"))
    if not isinstance(rig, SoftlabError):  # what the host derives from a loaded rig never fails
        lo, hi, _, _ = _plausibility_limits(rig, rig.channel_names)
        assert not np.any(np.isnan(lo)) and not np.any(np.isnan(hi))


# --- protocol files -----------------------------------------------------------------------------
def _protocol_loaders():
    from softlab.protocols import calibrate, configurations, contact, control, move

    return {
        "sperling-cycles": calibrate.load_protocol, "electrolycra-load-unload":
        calibrate.load_protocol, "lvpcc-56": configurations.load_spec,
        "squishy-contact": contact.load_protocol, "pi-step": control.load_protocol,
        "circle": move.load_trajectory,
    }


PROTOCOL_TEXTS = {n: (ROOT / "protocols" / f"{n}.toml").read_text()
                  for n in _protocol_loaders()}


@fuzz(80)
@given(st.sampled_from(sorted(PROTOCOL_TEXTS)),
       st.lists(st.tuples(st.integers(0, 400), toml_value), min_size=1, max_size=3))
def test_protocol_files_with_generated_values_load_or_fail_in_one_line(name, picks):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{name}.toml"
        path.write_text(_mutate(PROTOCOL_TEXTS[name], picks))
        _ends_well(lambda: _protocol_loaders()[name](path))


# --- the wire codec -----------------------------------------------------------------------------
line_bytes = st.one_of(st.binary(max_size=80),
                       st.builds(lambda p: encode_line(p, check=True),
                                 st.text(alphabet="DRKEI0123456789,.-:abc", max_size=60)))


@fuzz(300)
@given(line_bytes, st.booleans())
def test_decode_line_returns_a_payload_or_corrupt_line(line, require):
    try:
        payload = decode_line(line, require)
    except CorruptLine:
        return
    assert b"\n" not in payload


@fuzz(200)
@given(st.lists(line_bytes, max_size=30), st.integers(0, 12), st.booleans())
def test_decode_lines_never_lets_a_bad_line_through(lines, n_channels, require):
    lines = [b"D" + line for line in lines]
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        out = decode_lines(lines, n_channels, require)
    n = len(out.seq)
    assert out.values.shape == (n, n_channels)
    assert n + out.corrupt + len(out.others) <= len(lines)
    assert out.lead_bad + out.tail_bad <= out.corrupt
    assert np.all(out.seq >= 0) and np.all(out.board_us >= 0)


@fuzz(300)
@given(st.binary(max_size=40))
def test_parse_command_answers_or_refuses(payload):
    try:
        cmd, values = parse_command(payload)
    except ValueError:
        return
    assert all(np.isfinite(values))
    if cmd.args in ("int", "int-list"):
        assert all(v == int(v) for v in values)


@fuzz(200)
@given(st.sampled_from(sorted(COMMANDS)),
       st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=4))
def test_encode_command_round_trips_through_the_board_parser(letter, args):
    try:
        line = encode_command(letter, *args)
    except ValueError:
        return
    cmd, values = parse_command(decode_line(line, require_check=True))
    assert cmd.letter == letter and len(values) == len(args)


@fuzz(200)
@given(st.binary(max_size=60))
def test_identification_decodes_or_is_a_protocol_error(payload):
    try:
        info = Identification.decode(b"I" + payload)
    except ProtocolError:
        return
    assert isinstance(info.protocol, int)


@fuzz(50)
@given(st.lists(st.binary(min_size=1, max_size=70), max_size=8))
def test_the_simulated_board_answers_any_bytes_with_protocol_lines(chunks):
    board = make_board(load_rig("sperling-arm"), seed=0)
    SimTransport(board, clock="virtual")
    board.advance_to(1.0)
    for chunk in chunks:
        board.receive(chunk)
    board.advance_to(1.5)
    for line in bytes(board.outbox).split(b"\n")[1:]:
        if line:
            assert decode_line(line, require_check=True)[:1] in b"IKEDR#"


# --- the command line ---------------------------------------------------------------------------
VSIM = "sim://sperling-arm?seed=1&clock=virtual"
small_duration = st.one_of(st.sampled_from(["0.05", "0.2", "nan", "inf", "-1", "0", "1e-300",
                                            "abc", "1e300", ""]),
                           st.floats(0.01, 0.3).map(lambda x: f"{x:.3f}"))
rate = st.sampled_from(["0.5", "1", "50", "100.5", "2000", "2001", "nan", "-inf", "0", "x"])


def _cli(*args):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
            warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        code = main([str(a) for a in args])
    return code, err.getvalue()


def _check_cli(code, err):
    assert code in (0, 2, 3), (code, err)
    assert "Traceback" not in err and "internal error" not in err, err
    assert "Warning" not in err, err


@fuzz(12)
@given(small_duration, rate, st.sampled_from(["", "&corrupt=0.2", "&seed=-3", "&noise=inf",
                                              "&protocol=0", "&drop=0.5&corrupt=0.6"]))
def test_record_options_end_in_exit_0_2_or_3(duration, hz, query):
    with tempfile.TemporaryDirectory() as tmp:
        source = Path(tmp) / "source.h5"
        shutil.copyfile(REPLAYS / "sperling-arm-idle.h5", source)
        before = source.read_bytes()
        code, err = _cli("record", "--device", VSIM + query, "--duration", duration,
                         "--rate", hz, "-o", Path(tmp) / "out.h5")
        _check_cli(code, err)
        if code == 2:
            assert not (Path(tmp) / "out.h5").exists()  # bad input: nothing written
        code, err = _cli("record", "--device", f"replay://{source}?clock=virtual&speed={hz}",
                         "--duration", duration, "-o", source, "--force")
        _check_cli(code, err)
        assert source.read_bytes() == before  # an input is never changed


@fuzz(10)
@given(st.sampled_from(["--kp", "--ki", "--step", "--duration", "--rate"]),
       st.sampled_from(["nan", "inf", "-inf", "-1", "0", "1e300", "x", "0.5"]))
def test_control_options_end_in_exit_0_2_or_3(option, value):
    args = {"--step": "-0.01", "--duration": "0.3"}
    args[option] = value
    with tempfile.TemporaryDirectory() as tmp:
        code, err = _cli("control", "--device", VSIM, "--tendon", "1",
                         *[x for kv in args.items() for x in kv], "-o", Path(tmp) / "c.h5")
        written = (Path(tmp) / "c.h5").exists()
    _check_cli(code, err)
    if value in ("nan", "inf", "-inf", "x"):  # never a gain, a step, a time or a rate
        assert code == 2 and not written, (option, value, code, err)
    if _refused_by_declaration(option, value):  # -1 for a gain, 0 s, 1e300 Hz: out of range
        assert code == 2 and not written and f"'{option}'" in err, (option, value, code, err)


def _refused_by_declaration(option: str, value: str) -> bool:
    """Whether the control protocol's declaration of ``option`` refuses ``value``."""
    from softlab.errors import BadInput
    from softlab.params.control import GAINS, TARGET

    param = {"--kp": GAINS["kp_per_m"], "--ki": GAINS["ki_per_m_s"], "--rate": GAINS["rate_hz"],
             "--step": TARGET["step_m"], "--duration": TARGET["duration_s"]}[option]
    try:
        param.parse(value, option)
    except BadInput:
        return True
    return False


# --- crashed files: whatever inspect reads, replay:// replays -----------------------------------
@fuzz(8)
@given(st.dictionaries(st.sampled_from(["samples/t", "samples/seq", "samples/stretch2",
                                        "truth/tip_x", "truth/t", "events/t", "wire/rx_end"]),
                       st.integers(0, 120), max_size=4),
       st.integers(0, 3))
def test_every_file_inspect_reads_also_replays(cut, drop_attrs):
    import h5py

    with tempfile.TemporaryDirectory() as tmp:
        crashed = Path(tmp) / "crashed.h5"
        shutil.copyfile(_crash_source(), crashed)
        with h5py.File(crashed, "r+") as f:  # a writer that died at an unlucky moment
            for name, rows in cut.items():
                f[name].resize((min(rows, f[name].shape[0]),))
            for key in ("exit_status", "stop_reason", "samples", "closed_utc")[:drop_attrs]:
                f.attrs.pop(key, None)
        code, err = _cli("inspect", crashed, "--json")
        _check_cli(code, err)
        if code == 0:
            code, err = _cli("record", "--device", f"replay://{crashed}?clock=virtual",
                             "--duration", "2", "-o", Path(tmp) / "again.h5")
            _check_cli(code, err)
            assert code == 0 or "no samples" in err, err


@functools.cache
def _crash_source() -> Path:
    """One short recording (made once, removed at exit) for the crashed-file variations."""
    folder = tempfile.mkdtemp(prefix="softlab-fuzz-")
    atexit.register(shutil.rmtree, folder, True)
    path = Path(folder) / "source.h5"
    code, err = _cli("record", "--device", VSIM, "--duration", "1", "--rate", "100", "-o", path)
    assert code == 0, err
    return path
