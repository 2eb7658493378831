"""The firmware on the emulated ATmega328P (``avr://sperling-arm``): link integrity and cost.

Run: ``python benchmarks/bench_firmware.py [--duration S]`` (60 s per part by default; builds
the firmware with make first). Two parts, each on a freshly started emulated board:

1. **Streaming** at 500 Hz for the duration through ``WireDevice.read_batch`` (what
   ``softlab record`` does): samples, lost (sequence gaps), corrupt (failed checks), the
   board's sample period, and CPU: the host process (minus the plant thread), the plant
   thread, the harness process — each as a share of one core. Target: 0 lost, 0 corrupt.
2. **Polling** at 100 Hz for the duration with ``r`` round trips (``read_now``): requests,
   unanswered, corrupt, and the round-trip latency percentiles. Target: 0 unanswered,
   0 corrupt.

The emulator runs in real time, so each part takes its duration in wall time. Prints a table
and exits 1 if a target is missed (or 0 with a note when the toolchain is missing).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
URL = "avr://sperling-arm?seed=7"


def cpu_s() -> float:
    return time.process_time()


def stream_part(duration_s: float, rate_hz: float) -> dict:
    from softlab.device import open_device

    with open_device(URL) as dev:
        emu = dev.emulator
        harness0, host0, plant0 = emu.cpu_seconds(), cpu_s(), emu.plant.cpu_s
        wall0 = time.monotonic()
        dev.start_stream(rate_hz)
        board_t = []
        while time.monotonic() - wall0 < duration_s:
            batch = dev.read_batch(0.1)
            board_t.append(batch.board_time)
        dev.stop_stream()
        wall = time.monotonic() - wall0
        plant = emu.plant.cpu_s - plant0
        host = cpu_s() - host0 - plant
        harness = emu.cpu_seconds() - harness0
        steps = np.diff(np.concatenate(board_t))
        state = emu.plant.state
        return {
            "samples": dev.stats.samples, "lost": dev.stats.lost, "corrupt": dev.stats.corrupt,
            "wall_s": wall, "rate_hz": dev.stats.samples / wall,
            "period_ms": (1e3 * np.median(steps), 1e3 * steps.min(), 1e3 * steps.max()),
            "cpu": {"host": host / wall, "plant": plant / wall, "harness": harness / wall},
            "emulated_per_wall": state.emulated_s / state.wall_s if state.wall_s else 0.0,
            "dropped_bytes": state.bytes_dropped,
            "plant_wait_s": state.plant_wait_s, "slip_s": state.slip_s,
        }


def poll_part(duration_s: float, rate_hz: float) -> dict:
    from softlab.device import open_device
    from softlab.errors import DeviceLost, ProtocolError

    latencies, unanswered, corrupt = [], 0, 0
    with open_device(URL) as dev:
        emu = dev.emulator
        harness0, wall0 = emu.cpu_seconds(), time.monotonic()
        n = int(duration_s * rate_hz)
        for k in range(n):
            time.sleep(max(0.0, wall0 + k / rate_hz - time.monotonic()))
            t = time.perf_counter()
            try:
                dev.read_now()
            except DeviceLost:
                unanswered += 1
                continue
            except ProtocolError:
                corrupt += 1
                continue
            latencies.append(time.perf_counter() - t)
        wall = time.monotonic() - wall0
        corrupt += dev.stats.corrupt + dev.link.corrupt
        harness = emu.cpu_seconds() - harness0
    lat = np.array(latencies) * 1e3
    return {"requests": n, "unanswered": unanswered, "corrupt": corrupt, "wall_s": wall,
            "rate_hz": n / wall, "latency_ms": dict(zip(
                ("p50", "p90", "p99", "p99.9", "max"),
                np.percentile(lat, [50, 90, 99, 99.9, 100]).tolist(), strict=True)),
            "harness_cpu": harness / wall}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds per part")
    parser.add_argument("--stream-rate", type=float, default=500.0)
    parser.add_argument("--poll-rate", type=float, default=100.0)
    args = parser.parse_args(argv)

    sys.path.insert(0, str(ROOT))
    from softlab.device.avr import missing_toolchain

    missing = missing_toolchain()
    if missing:
        print(f"skipped: firmware toolchain missing ({', '.join(missing)}; "
              "run `make toolchain` as root)")
        return 0
    build = subprocess.run(["make", "-s", "-C", str(ROOT / "firmware"), "all"],
                           capture_output=True, text=True)
    if build.returncode:
        print(build.stdout + build.stderr)
        return 1
    print(build.stdout.strip())

    s = stream_part(args.duration, args.stream_rate)
    p = poll_part(args.duration, args.poll_rate)
    ok_stream = s["lost"] == 0 and s["corrupt"] == 0 and s["dropped_bytes"] == 0
    ok_poll = p["unanswered"] == 0 and p["corrupt"] == 0
    med, lo, hi = s["period_ms"]
    cpu = s["cpu"]
    lat = p["latency_ms"]
    print(f"\nstreaming {args.stream_rate:g} Hz for {s['wall_s']:.1f} s "
          f"(emulated/wall time {s['emulated_per_wall']:.3f}; the harness waited "
          f"{s['plant_wait_s']:.2f} s for the plant, gave up {s['slip_s']:.2f} s of real time)")
    print(f"  samples {s['samples']:>8,}   {s['rate_hz']:.1f} Hz   lost {s['lost']}   "
          f"corrupt {s['corrupt']}   bytes dropped {s['dropped_bytes']}   "
          f"{'ok' if ok_stream else 'MISSED'}")
    print(f"  board sample period: median {med:.3f} ms, min {lo:.3f}, max {hi:.3f}")
    print(f"  CPU (share of one core): host {cpu['host']:.1%}   plant thread "
          f"{cpu['plant']:.1%}   harness {cpu['harness']:.1%}")
    print(f"\npolling {args.poll_rate:g} Hz ('r' round trips) for {p['wall_s']:.1f} s")
    print(f"  requests {p['requests']:>7,}   {p['rate_hz']:.1f} Hz   unanswered "
          f"{p['unanswered']}   corrupt {p['corrupt']}   {'ok' if ok_poll else 'MISSED'}")
    print("  round trip ms: " + "   ".join(f"{k} {v:.2f}" for k, v in lat.items()))
    print(f"  harness CPU {p['harness_cpu']:.1%} of one core")
    return 0 if ok_stream and ok_poll else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
