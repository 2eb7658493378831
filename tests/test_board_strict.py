"""The simulated board is as strict as docs/protocol.md: integer arguments where the protocol
says integer, E6 on a receive-buffer overrun (64 bytes), ranges, checks."""

from __future__ import annotations

import numpy as np
import pytest

from softlab.device.codec import encode_line
from softlab.device.sim import SimTransport, make_board
from softlab.rigs import load_rig


@pytest.fixture
def board():
    b = make_board(load_rig("sperling-arm"), seed=0)
    SimTransport(b, clock="virtual")
    b.advance_to(1.0)  # booted
    b.outbox.clear()
    return b


def _say(board, text: str, check: bool = True) -> list[bytes]:
    board.outbox.clear()
    board.receive(encode_line(text, check=check))
    lines = [line for line in bytes(board.outbox).split(b"\n") if line]
    return [line.split(b"*")[0] for line in lines]


@pytest.mark.parametrize("command", ["g0.5", "g1e2", "g 10", "g10,", "w1000.0", "a1.5", "c-",
                                     "t1,2,3.5", "t1,,2", "g0x10"])
def test_integer_arguments_must_be_whole_numbers(board, command):
    assert _say(board, command)[0][:2] == b"E2"
    assert board.stream_hz == 0 and board.watchdog_s == 1.0


@pytest.mark.parametrize("command, code", [("g2001", b"E3"), ("g-1", b"E3"), ("w60001", b"E3"),
                                           ("s2,0,0", b"E3"), ("snan,0,0", b"E3"),
                                           ("sinf,0,0", b"E3"), ("q", b"E1"), ("x1", b"E2"),
                                           ("g", b"E2")])
def test_out_of_range_and_malformed_commands(board, command, code):
    assert _say(board, command)[0][:2] == code


def test_valid_commands_are_accepted(board):
    assert _say(board, "g100") == [b"Kg"]
    assert _say(board, "w1000") == [b"Kw"]
    assert _say(board, "s0.5,-0.25,0") == [b"Ks"]
    assert _say(board, "x") == [b"Kx"]


def test_a_bad_check_is_e4(board):
    board.outbox.clear()
    board.receive(b"g100*0000\n")
    assert bytes(board.outbox).startswith(b"E4")
    assert board.stream_hz == 0


def test_pipelined_commands_overrun_the_receive_buffer(board):
    board.outbox.clear()
    burst = b"".join(encode_line(c) for c in ["k"] * 4 + ["g100"] * 4)  # 80 bytes at once
    assert len(burst) > 64
    board.receive(burst)
    replies = [line.split(b"*")[0] for line in bytes(board.outbox).split(b"\n") if line]
    # As the firmware: the buffer was full, so the next line is answered E6 and the bytes
    # beyond the buffer are gone (fewer than 8 answers for 8 commands).
    assert replies[0] == b"E6,receive buffer overrun"
    assert len(replies) < 8
    # A line longer than the firmware's 96-byte line buffer is refused too.
    board.outbox.clear()
    for i in range(0, 120, 30):
        board.receive(b"s" + b"0" * 29 if i == 0 else b"0" * 30)
    board.receive(b"\n")
    assert bytes(board.outbox).startswith(b"E6")
    assert _say(board, "k") == [b"Kk"]  # and the board reads the next line normally
    assert np.isfinite(board.t)


@pytest.mark.parametrize("rate", [0.5, 0.0, -1.0, 100.5, 2001.0, float("nan"), float("inf")])
def test_the_host_never_sends_a_stream_rate_the_board_cannot_run(rate):
    from softlab.device import open_device
    from softlab.errors import BadInput

    with open_device("sim://sperling-arm?clock=virtual") as dev:
        sent_before = len(dev.wire.tx)
        with pytest.raises(BadInput, match="whole number of Hz"):
            dev.start_stream(rate)  # 0.5 Hz used to go out as g0: stop, record nothing, "ok"
        assert len(dev.wire.tx) == sent_before  # nothing sent
