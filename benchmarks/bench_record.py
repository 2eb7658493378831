"""Recording benchmarks (issue 2): virtual-time throughput, store overhead, a real-time pty run.

    python benchmarks/bench_record.py [--pty-seconds 60] [--samples 200000]

Prints, measured in the same run so that the ratios survive a noisy machine:
1. raw h5py batch writes of the recording's columns (the baseline),
2. the SessionWriter's appends of the same columns, and its ratio to (1),
3. the codec alone (encode + bulk decode of the same lines),
4. end-to-end ``record`` from ``sim://sperling-arm?clock=virtual`` at 1 kHz (simulator, codec,
   link, parser, store), against the target of 100,000 samples/s,
5. a real-time run over a pseudo-terminal streaming 1 kHz (targets: 0 lost, 0 corrupt, host CPU
   under 25 % of a core).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from softlab.device import open_device
from softlab.device.codec import decode_lines, encode_samples
from softlab.protocols.record import record
from softlab.store import ColumnSpec, SessionWriter

N_CHANNELS = 12  # the sperling-arm's 6 sensor + 6 truth channels
BATCH = 1000     # rows per append: 1 s at 1 kHz in virtual time


def _columns(n):
    rng = np.random.default_rng(0)
    cols = {name: rng.normal(size=n) for name in ("t", "board_time", "host_time")}
    cols["seq"] = np.arange(n)
    for i in range(N_CHANNELS):
        cols[f"c{i}"] = rng.normal(size=n)
    return cols


def bench_raw_h5py(path, cols, n):
    t0 = time.perf_counter()
    with h5py.File(path, "w") as f:
        g = f.create_group("samples")
        ds = {k: g.create_dataset(k, shape=(0,), maxshape=(None,), dtype=v.dtype,
                                  chunks=(4096,)) for k, v in cols.items()}
        for start in range(0, n, BATCH):
            for k, d in ds.items():
                d.resize((start + BATCH,))
                d[start:] = cols[k][start:start + BATCH]
            f.flush()
    return n / (time.perf_counter() - t0)


def bench_writer(path, cols, n):
    specs = [ColumnSpec(f"c{i}", "1") for i in range(N_CHANNELS)]
    t0 = time.perf_counter()
    w = SessionWriter(path, rig_text="", rig_name="bench", device_url="bench://",
                      device_info={}, protocol="bench", params={},
                      streams={"samples": specs}, force=True)
    for start in range(0, n, BATCH):
        w.append("samples", {k: v[start:start + BATCH] for k, v in cols.items()})
    w.close()
    return n / (time.perf_counter() - t0)


def bench_codec(n):
    rng = np.random.default_rng(1)
    values = np.column_stack([rng.uniform(2000, 4000, (n, 3)).round(1),
                              rng.integers(0, 700, (n, 3)), rng.normal(0, 0.1, (n, 6))])
    fmts = ["%.1f"] * 3 + ["%d"] * 3 + ["%.6f"] * 6
    t0 = time.perf_counter()
    lines = encode_samples(np.arange(n), np.arange(n) * 1000, values, fmts)
    t1 = time.perf_counter()
    decoded = decode_lines([line[:-1] for line in lines], N_CHANNELS, require_check=True)
    t2 = time.perf_counter()
    assert len(decoded.seq) == n and decoded.corrupt == 0
    return n / (t1 - t0), n / (t2 - t1)


def bench_record(path, n):
    duration = n / 1000.0
    with open_device("sim://sperling-arm?seed=1&clock=virtual") as dev:
        t0 = time.perf_counter()
        result = record(dev, path, duration, 1000.0, force=True)
        elapsed = time.perf_counter() - t0
    assert result.exit_status == "ok" and result.lost == 0 and result.corrupt == 0
    return result.samples / elapsed, result.samples


def bench_pty(path, seconds):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    server = subprocess.Popen([sys.executable, "-m", "softlab.cli", "sim", "serve",
                               "sperling-arm", "--duration", str(seconds + 30)],
                              stdout=subprocess.PIPE, text=True, env=env)
    try:
        pty = server.stdout.readline().strip()
        with open_device(pty) as dev:
            cpu0, wall0 = time.process_time(), time.perf_counter()
            result = record(dev, path, seconds, 1000.0, force=True)
            cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(10)
    return result, cpu / wall


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--samples", type=int, default=200_000)
    parser.add_argument("--pty-seconds", type=float, default=60.0)
    args = parser.parse_args()
    n = args.samples
    cols = _columns(n)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        raw = max(bench_raw_h5py(tmp / "raw.h5", cols, n) for _ in range(3))
        writer = max(bench_writer(tmp / "w.h5", cols, n) for _ in range(3))
        enc, dec = bench_codec(n)
        rec, samples = bench_record(tmp / "rec.h5", n)
        print(f"{'measure':48s} {'samples/s':>12s} {'ratio':>8s}")
        print(f"{'raw h5py batch writes (baseline)':48s} {raw:12,.0f} {1.0:8.2f}")
        print(f"{'SessionWriter appends':48s} {writer:12,.0f} {writer / raw:8.2f}")
        print(f"{'codec: encode (simulator side)':48s} {enc:12,.0f} {enc / raw:8.2f}")
        print(f"{'codec: check + bulk decode (host side)':48s} {dec:12,.0f} {dec / raw:8.2f}")
        ok = "met" if rec >= 100_000 else "NOT met"
        print(f"{'record, sim virtual time, 1 kHz, end to end':48s} {rec:12,.0f} "
              f"{rec / raw:8.2f}   target >= 100,000/s: {ok} ({samples:,} samples)")
        if args.pty_seconds > 0:
            result, cpu = bench_pty(tmp / "pty.h5", args.pty_seconds)
            verdict = "met" if (result.lost == 0 and result.corrupt == 0 and cpu < 0.25) \
                else "NOT met"
            print(f"pty, real time, 1 kHz for {args.pty_seconds:g} s: {result.samples:,} "
                  f"samples, {result.lost} lost, {result.corrupt} corrupt, host CPU "
                  f"{100 * cpu:.1f} % of a core   target 0/0/<25 %: {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
