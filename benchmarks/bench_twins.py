"""The cost per sample of the twins' issue-21 physics, as ratios measured in the same run.

The sperling-arm plant with its capstan friction (two tension solves a batch: the widths from
the previous sample's tensions, then one chord step with the batch's own) against the same
plant with ``tube_friction_ratio = 0`` (one solve, no width to follow), for a 6 s run at 100 Hz
in batches of 1, 10 and 50 samples (one sample at a time is the emulated board's stepping; a
stream's batches are larger). Best of 3. Run: ``python benchmarks/bench_twins.py``.
"""

from __future__ import annotations

import re
import time

import numpy as np

from softlab.device.sim.sperling_arm import SperlingArm
from softlab.rigs import load_rig, parse_rig


def _per_sample(rig, batch: int) -> float:
    plant = SperlingArm(rig, np.random.default_rng(0), noise=1.0)
    plant.speeds([0.5, -0.2, 0.3])
    t, n = 0.0, 0
    start = time.process_time()
    for k in range(600 // batch):
        if k == 150 // batch:
            plant.speeds([-0.5, 0.4, -0.3])
        times = t + (np.arange(batch) + 1) / 100.0
        plant.outputs(times)
        t, n = float(times[-1]), n + batch
    return (time.process_time() - start) / n


def main() -> int:
    rig = load_rig("sperling-arm")
    plain = parse_rig(re.sub(r"tube_friction_ratio = [0-9.]+", "tube_friction_ratio = 0.0",
                             rig.text), source="sperling-arm without tube friction")
    print("batch | without friction (us/sample) | capstan (us/sample) | ratio")
    for batch in (1, 10, 50):
        a = min(_per_sample(plain, batch) for _ in range(3))
        b = min(_per_sample(rig, batch) for _ in range(3))
        print(f"{batch:5d} | {a * 1e6:28.0f} | {b * 1e6:19.0f} | {b / a:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
