"""The link: lines split across reads, stale input, routing of samples and replies."""

from __future__ import annotations

import numpy as np

from softlab.device.codec import encode_line, encode_samples
from softlab.device.link import Link


class ChunkedTransport:
    """Delivers a fixed byte string in small, irregular pieces; records writes."""

    class _Clock:
        virtual = True
        t = 0.0

        def now(self):
            return self.t

        def sleep(self, s):
            self.t += s

    def __init__(self, data: bytes, sizes):
        self.data, self.sizes, self.pos, self.k = data, list(sizes), 0, 0
        self.clock = self._Clock()
        self.written = b""

    def read(self, timeout):
        self.clock.t += 0.001
        n = self.sizes[self.k % len(self.sizes)]
        self.k += 1
        chunk = self.data[self.pos : self.pos + n]
        self.pos += n
        return chunk

    def write(self, data):
        self.written += data

    def discard_input(self):
        pass

    def close(self):
        pass


def _stream_bytes(n):
    seq = np.arange(n)
    values = np.column_stack([seq * 0.5, seq % 7])
    lines = encode_samples(seq, seq * 10_000, values, ["%.1f", "%d"])
    return b"".join(lines), values


def test_lines_split_across_reads_decode_identically():
    data, values = _stream_bytes(300)
    stale = b"17,2.5*0F0F\n"  # the tail of a line from before we listened
    for sizes in ([1], [3, 7, 1, 64], [4096]):
        link = Link(ChunkedTransport(stale + data, sizes))
        link.n_channels = 2
        link.require_check = True
        while link.pump(0.01):
            pass
        decoded = link.take_samples()
        np.testing.assert_array_equal(decoded.seq, np.arange(300))
        np.testing.assert_array_equal(decoded.values, values)
        assert decoded.corrupt == 0 and link.corrupt == 0


def test_a_clean_first_line_is_kept():
    data = encode_line("Isperling-arm,1.0,1,a:m")
    link = Link(ChunkedTransport(data, [5]))
    assert link.wait_reply((b"I",), 0.1) == b"Isperling-arm,1.0,1,a:m"


def test_replies_are_routed_while_streaming():
    data, _ = _stream_bytes(20)
    lines = data.split(b"\n")
    mixed = b"\n".join(lines[:10] + [encode_line("Ks")[:-1]] + lines[10:])
    link = Link(ChunkedTransport(b"\n" + mixed, [13]))
    link.n_channels = 2
    link.require_check = True
    assert link.request("s", 0.5, 0, 0, timeout=1.0) == b"Ks"
    assert link.transport.written == encode_line("s0.5,0,0")
    while link.pump(0.01):
        pass
    assert len(link.take_samples().seq) == 20


def test_garbage_and_overruns_never_reach_the_samples():
    """Random bytes, lost byte ranges (receive-buffer overruns), no newline for a while."""
    data, values = _stream_bytes(2000)
    rng = np.random.default_rng(11)
    damaged = bytearray()
    pos = 0
    while pos < len(data):
        step = int(rng.integers(50, 400))
        chunk = data[pos : pos + step]
        pos += step
        roll = rng.random()
        if roll < 0.05:
            chunk = chunk[: len(chunk) // 3]  # an overrun: the rest of the chunk is lost
        elif roll < 0.10:
            chunk += bytes(rng.integers(0, 256, 40, dtype=np.uint8))  # line noise
        damaged += chunk
    link = Link(ChunkedTransport(bytes(damaged), [4096]))
    link.n_channels = 2
    link.require_check = True
    while link.pump(0.01):
        pass
    decoded = link.take_samples()
    assert 1500 < len(decoded.seq) < 2000 and link.corrupt > 0
    # Every sample that got through is exactly the one the board sent with that number.
    np.testing.assert_array_equal(decoded.values, values[decoded.seq])
