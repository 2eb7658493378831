"""Every rejected line counted (samples + lost == what the board sent), the corrupt count right
from the start, retries sized to the link's observed loss, duplicates counted once."""

from __future__ import annotations

import numpy as np
import pytest

from softlab.device import open_device
from softlab.device.link import MAX_TRIES, tries_for
from softlab.protocols import record as rec
from softlab.store import SessionReader


def _record(tmp_path, query, seconds=20.0, rate=200.0):
    path = tmp_path / "r.h5"
    with open_device(f"sim://sperling-arm?clock=virtual&{query}") as dev:
        board = dev.link.transport.board
        result = rec.record(dev, path, seconds, rate)
        sent = board.seq  # samples the board streamed (one stream from seq 0)
        garbled = board.counts.garbled_lines
    return result, sent, garbled, path


@pytest.mark.parametrize("seed", range(8))
def test_under_heavy_loss_every_run_completes_and_every_sample_is_accounted_for(tmp_path,
                                                                                seed):
    result, sent, garbled, path = _record(tmp_path, f"seed={seed}&corrupt=0.2&drop=0.1",
                                          seconds=10)
    assert result.exit_status == "ok", result.reason
    # Whole dropped lines after the last good sample are invisible without the board's count:
    # at most a handful of samples.
    assert sent - 3 <= result.samples + result.lost <= sent
    with SessionReader(path) as r:
        s = r.summary()
    assert s["corrupt"] == result.corrupt > 0 and s["lost"] == result.lost


@pytest.mark.parametrize("seed", range(4))
def test_corrupt_first_and_last_samples_are_counted_as_lost(tmp_path, seed):
    result, sent, garbled, _ = _record(tmp_path, f"seed={seed}&corrupt=0.3", seconds=5)
    assert result.exit_status == "ok"
    assert result.samples + result.lost == sent  # exact: nothing dropped whole
    assert result.corrupt == garbled  # every garbled line counted once, replies included


def test_the_corrupt_count_is_right_before_the_first_batch(tmp_path):
    with open_device("sim://sperling-arm?clock=virtual&seed=1&corrupt=0.5") as dev:
        dev.start_stream(200)
        dev.link.pump(0.5)  # lines arrive; none decoded into a batch yet
        dev.stop_stream()
        assert dev.stats.corrupt == dev.link.corrupt
        dev.read_batch(0.1)
        assert dev.stats.corrupt == dev.link.transport.board.counts.garbled_lines > 0


def test_retries_grow_with_the_observed_loss():
    assert tries_for(0.0, 2) == 2
    assert tries_for(0.01, 2) == 4          # 1 - 0.99^2 = 0.02 per try: 0.02^4 < 1e-6
    assert 2 < tries_for(0.3, 2) <= MAX_TRIES
    assert tries_for(0.3, 2) > tries_for(0.1, 2)
    assert tries_for(0.99, 2) == MAX_TRIES


def test_duplicate_samples_stay_counted_after_the_next_batch():
    with open_device("sim://sperling-arm?clock=virtual&seed=1") as dev:
        dev.start_stream(100)
        dev.read_batch(0.2)
        last = dev._last_seq
        n_ch = dev.link.n_channels
        seq = np.array([last - 1, last])  # two samples seen before: duplicates
        dev._accept(seq, seq * 1000, np.zeros((2, n_ch)))
        assert dev.stats.corrupt == 2
        dev.read_batch(0.2)  # the next batch must not overwrite the count with the link's
        assert dev.stats.corrupt == 2 + dev.link.corrupt


# --- protocol 0: no line checks -----------------------------------------------------------------
def test_without_line_checks_implausible_values_are_rejected_and_the_file_says_so(tmp_path):
    from softlab.device.sim import board as sim_board

    garbled: list[tuple[bytes, bytes]] = []
    original = sim_board.SimBoard._garble

    def spy(self, line):
        out = original(self, line)
        garbled.append((line, out))
        return out

    sim_board.SimBoard._garble = spy
    try:
        result, _, _, path = _record(tmp_path, "seed=5&protocol=0&corrupt=0.2", seconds=10,
                                     rate=50)
    finally:
        sim_board.SimBoard._garble = original
    assert result.exit_status == "ok", result.reason
    with SessionReader(path) as r:
        s = r.stream()
        check = r.attr("link_check")
        summary = r.summary()
    assert check.startswith("none")
    names = ("stretch1", "stretch2", "stretch3", "count1", "count2", "count3")
    for name in names[:3]:  # a divider of 2 kohm read by a 10-bit ADC: 1.96 ohm .. 2.04 Mohm
        v = s[name][np.isfinite(s[name])]
        assert np.all((v > 1.9) & (v < 2.1e6)), name
    for name in names[3:]:
        np.testing.assert_array_equal(s[name], np.round(s[name]))
    replies = [(a, b) for a, b in garbled if a.startswith(b"R")]
    assert summary["corrupt"] >= 0.9 * len(replies) > 50
    assert summary["samples"] + summary["lost"] == 500  # every poll accounted for

    def values(line):
        try:
            return tuple(float(x) for x in line.strip()[1:].split(b","))
        except ValueError:
            return None

    rows = set(zip(*(s[n] for n in names), strict=True))
    admitted = {values(b) for a, b in replies if values(b) not in (None, values(a))} & rows
    # Only a garbled digit that keeps every value plausible gets through (~3 %).
    assert len(admitted) <= 0.06 * len(replies)
