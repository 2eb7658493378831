"""Corrupt values admitted into the file under 20 % line corruption, with and without checks.

    .venv/bin/python benchmarks/corruption_admitted.py

Records the simulated arm (virtual time) with ``corrupt=0.2``; a spy on the simulated board
keeps every line it garbled. A stored row whose values are those of a garbled line (and not of
the line the board meant to send) is a corrupt value admitted. Protocol 1 (CRC-checked lines,
8 seeds x 20 s at 200 Hz) and protocol 0 (no checks: only the rig's plausibility limits,
8 seeds x 20 s polled at 50 Hz).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from softlab.device import open_device
from softlab.device.sim import board as sim_board
from softlab.protocols import record as rec
from softlab.store import SessionReader

NAMES = ("stretch1", "stretch2", "stretch3", "count1", "count2", "count3")


def _values(line: bytes, skip: int):
    try:
        fields = line.strip().split(b"*")[0][1:].split(b",")
        return tuple(float(x) for x in fields[skip:skip + len(NAMES)])
    except ValueError:
        return None


def measure(protocol: int, seeds: int = 8) -> tuple[int, int, int, int]:
    garbled: list[tuple[bytes, bytes]] = []
    original = sim_board.SimBoard._garble

    def spy(self, line):
        out = original(self, line)
        garbled.append((line, out))
        return out

    sim_board.SimBoard._garble = spy
    lines = admitted = rows_total = failed = 0
    head, skip, rate = (b"D", 2, 200) if protocol else (b"R", 0, 50)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for seed in range(seeds):
                garbled.clear()
                path = Path(tmp) / f"p{protocol}-{seed}.h5"
                url = f"sim://sperling-arm?clock=virtual&seed={seed}&corrupt=0.2&protocol={protocol}"
                with open_device(url) as dev:
                    result = rec.record(dev, path, 20.0, rate)
                failed += result.exit_status != "ok"
                with SessionReader(path) as r:
                    s = r.stream()
                rows = set(zip(*(s[n] for n in NAMES), strict=True))
                rows_total += len(s["t"])
                ours = [(a, b) for a, b in garbled if a.startswith(head)]
                lines += len(ours)
                bad = {_values(b, skip) for a, b in ours} - {None}
                bad -= {_values(a, skip) for a, b in ours}
                admitted += len(bad & rows)
    finally:
        sim_board.SimBoard._garble = original
    return lines, admitted, rows_total, failed


def main() -> None:
    for protocol in (1, 0):
        lines, admitted, rows, failed = measure(protocol)
        print(f"protocol {protocol}: {lines} garbled sample lines, at most {admitted} admitted "
              f"into {rows} stored rows; {failed} of 8 runs failed")


if __name__ == "__main__":
    sys.exit(main())
