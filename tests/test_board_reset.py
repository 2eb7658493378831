"""A board that resets mid-run, host-time gaps, absurd values (issue 20, items 10 and 11)."""

from __future__ import annotations

import numpy as np
import pytest

from softlab.device import open_device
from softlab.device.codec import decode_lines, encode_line
from softlab.errors import DeviceError
from softlab.store import SessionReader

V = "sim://sperling-arm?clock=virtual&seed=3"


@pytest.mark.parametrize("kind, said", [("banner", "banner again"),
                                        ("sequence", "sequence number 0 after")])
def test_a_board_reset_ends_the_run_with_exit_3_keeping_the_samples_before_it(cli, tmp_path,
                                                                              kind, said):
    path = tmp_path / "r.h5"
    result = cli("record", "-d", f"{V}&reset_after=1.5&reset={kind}", "--duration", "3",
                 "--rate", "100", "-o", path)
    assert result.code == 3, result
    assert said in result.err and "ok" not in result.err.split(":")[0]
    with SessionReader(path) as r:
        s = r.summary()
        seq = r.stream(columns=["seq"])["seq"]
        board_time = r.stream(columns=["board_time"])["board_time"]
        alerts = [d["message"] for _, k, d in r.events() if k == "alert"]
    assert s["exit_status"] == "failed" and "reset" in s["stop_reason"]
    assert any(a.startswith("reset:") for a in alerts), alerts
    # Every sample the board sent before its reset, and none after: the stream started at
    # board time t0, so the samples of [t0, 1.5 s) at 100 Hz.
    np.testing.assert_array_equal(seq, np.arange(len(seq)))
    expected = int(np.ceil((1.5 - board_time[0]) * 100 - 1e-9))
    assert len(seq) == expected and board_time[-1] < 1.5


def test_a_sequence_jump_beyond_what_the_link_can_lose_is_a_reset_not_a_loss():
    with open_device(V) as dev:
        dev.start_stream(100)
        dev.read_batch(0.5)
        last, n_ch = dev._last_seq, dev.link.n_channels
        us = dev._last_us
        lost = dev.stats.lost
        # 2**32 - 55: the jump, counted as 4,294,967,241 samples lost.
        seq = np.array([last + 1, last + 2, 2**32 - 1])
        kept = dev._accept(seq, np.array([us + 10_000, us + 20_000, us + 30_000]),
                           np.zeros((3, n_ch)))
        assert len(kept) == 2 and dev.stats.lost == lost
        with pytest.raises(DeviceError, match="jumped"):
            dev.read_batch(0.1)


def test_a_small_gap_is_still_counted_as_lost():
    with open_device(V) as dev:
        dev.start_stream(100)
        dev.read_batch(0.5)
        last, n_ch, us = dev._last_seq, dev.link.n_channels, dev._last_us
        lost = dev.stats.lost
        dev._accept(np.array([last + 1, last + 9]), np.array([us + 10_000, us + 90_000]),
                    np.zeros((2, n_ch)))
        assert dev.stats.lost == lost + 7 and dev._reset is None


class _Stalling:
    """The device's clock as a real one, with the host stopped for ``gap`` s when asked."""

    virtual = False

    def __init__(self, inner):
        self.inner, self.offset = inner, 0.0

    def now(self):
        return self.inner.now() + self.offset

    def sleep(self, s):
        self.inner.sleep(s)


def test_a_host_gap_is_recorded_as_an_alert():
    with open_device(V) as dev:
        dev.start_stream(100)
        clock = dev.clock = dev.link.clock = _Stalling(dev.clock)
        dev.link.watch_gaps(True)  # as for a real clock
        dev.read_batch(0.1)
        dev.read_batch(0.1)
        assert not dev.stats.alerts
        clock.offset += 3.0  # SIGSTOP for 3 s between two reads
        dev.read_batch(0.1)
        alerts = [text for _, text in dev.stats.alerts]
        assert len(alerts) == 1 and alerts[0].startswith("gap:") and "3.0" in alerts[0]
        dev.stop_stream()
        clock.offset += 3.0  # no stream, nothing to lose: no gap
        dev.start_stream(100)
        dev.read_batch(0.1)
        assert len(dev.stats.alerts) == 1


def test_a_host_gap_is_reported_after_the_run(tmp_path, capsys):
    from softlab.commands.ui import print_result
    from softlab.protocols.runner import RunResult
    from softlab.store import SessionWriter

    path = tmp_path / "g.h5"
    with SessionWriter(path, rig_text="", rig_name="x", device_url="sim://x", device_info={},
                       protocol="record", params={}, streams={}) as w:
        w.event(1.0, "alert", message="gap: the host did not read the link for 3.02 s (...)")
    print_result(RunResult("ok", "completed", 10, 0, 0), path)
    err = " ".join(capsys.readouterr().err.split())
    assert "warning: the host stopped reading the link 1 time(s), the longest 3.02 s" in err


def test_infinite_and_absurd_values_are_corrupt_whatever_their_check():
    lines = [encode_line(p).rstrip(b"\n") for p in (
        "D1,10,1.5,2", "D2,20,inf,2", "D3,30,1e300,2", "D4,40,nan,2", "D5,50,-inf,2",
        "D6,60,2.5,-1e13", "D7,70,3.5,2", "D8,1e300,1,2", "D4294967296,90,1,2")]
    decoded = decode_lines(lines, 2, require_check=True)
    np.testing.assert_array_equal(decoded.seq, [1, 4, 7])
    assert decoded.corrupt == 6
    assert np.isnan(decoded.values[1, 0])  # NaN: the board's "no reading", kept


def test_an_absurd_polled_reading_is_rejected():
    with open_device(V) as dev:
        assert not dev._plausible(np.array([1.0, np.inf] + [0.0] * (dev.link.n_channels - 2)))
        assert not dev._plausible(np.array([1e300] + [0.0] * (dev.link.n_channels - 1)))
        assert dev._plausible(np.array([1.0] * dev.link.n_channels))


def test_an_identification_asked_for_is_an_answer_not_a_reset():
    with open_device(V) as dev:
        dev.start_stream(100)
        dev.read_batch(0.2)
        assert dev.link.request("i", reply=b"I").startswith(b"Isperling-arm")
        assert len(dev.read_batch(0.2)) and not dev.link.resets
