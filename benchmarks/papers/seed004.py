"""The growing-robot paper (continuous-curvature growing robot) on its twin: Table I.

The paper's method: at each of Table I's lengths, the body is steered from straight to about
90 deg (the count found through the device, steering up until the tracker reads 90 deg) in
twenty static poses (the steering counter stepped, each pose held and read from the
120 Hz tracker, with its noise), and ``softlab.models.continuous.fit`` (orders 1-3 as in Table I;
the tip angle as ground truth, linear least squares in L0 and K) picks the order with the lowest
RMS tip error / L0. "Best" is the same fit searching orders 1-5 (the paper's search range).
Run: ``python benchmarks/papers/seed004.py``.
"""

from __future__ import annotations

import math

import numpy as np

from softlab.device import open_device
from softlab.models import continuous
from softlab.rigs import load_rig

PAPER_BEST = {0.526: 1, 0.792: 2, 0.987: 2, 1.23: 2}
PAPER_ERROR = {0.526: 2.88, 0.792: 5.00, 0.987: 1.42, 1.23: 3.42}   # % of L0, best order
POSES = 20
SEED = 1               # the twin's noise seed


def _poses(length0: float, seed: int) -> np.ndarray:
    rig = load_rig("growing-robot")
    g, grow = rig.geometry, rig.actuator("length").parameters
    steer = rig.actuator("steering").parameters
    per_count = 2 * math.pi / grow["counts_per_rev"] * grow["spool_radius_m"] * grow[
        "growth_per_payout_ratio"]
    length_count = round((length0 - g["length_at_zero_count_m"]) / per_count)
    url = f"sim://growing-robot?seed={seed}&clock=virtual"
    limit = rig.actuator("steering").limits["motor_angle_rad"][1] * steer["counts_per_rev"] / (
        2 * math.pi)
    with open_device(url) as dev:
        dev.start_stream(120)
        dev.set_targets([0, length_count])          # grow to L0 first (0.06 m/s at most)
        for _ in range(100):
            dev.read_batch(0.2)
            dev.keepalive()
        top = _count_for_tip_angle(dev, length_count, limit, math.pi / 2)
        counts = np.linspace(0, top, POSES)
        rows = []
        for c in counts:
            dev.set_targets([int(round(c)), length_count])
            values = None
            for _ in range(10):                     # 2 s to settle, then one tracker frame
                batch = dev.read_batch(0.2)
                dev.keepalive()
                values = batch.values[-1]
            names = dev.channel_names
            rows.append([values[names.index(k)] for k in ("tip_x", "tip_y", "tip_theta")])
        dev.stop_all()
    return np.array(rows)


def _settled_tip_angle(dev, targets) -> float:
    """Steer to ``targets``, wait 1.6 s, and read the tracker's tip angle (its last frames)."""
    dev.set_targets(targets)
    for _ in range(8):
        batch = dev.read_batch(0.2)
        dev.keepalive()
    theta = batch.values[-12:, dev.channel_names.index("tip_theta")]
    return float(np.nanmean(theta))


def _count_for_tip_angle(dev, length_count: int, limit_counts: float, angle: float) -> float:
    """The steering count that reaches ``angle`` at this length, found as an operator would,
    through the device only: step the steering up until the tracker reads the angle,
    interpolate between the last two steps, then release the cable."""
    previous = (0.0, _settled_tip_angle(dev, [0, length_count]))
    top = limit_counts
    for c in np.linspace(0.0, limit_counts, 25)[1:]:
        theta = _settled_tip_angle(dev, [int(round(c)), length_count])
        if theta >= angle:
            c0, t0 = previous
            top = c0 + (c - c0) * (angle - t0) / (theta - t0)
            break
        previous = (c, theta)
    _settled_tip_angle(dev, [0, length_count])
    return top


def rows() -> list[dict]:
    return table_rows(SEED)


def table_rows(seed: int) -> list[dict]:
    """bench_papers.py's rows: figure, paper, unit, method, twin, best_method, best, band, note."""
    table = []
    for length0, paper_order in PAPER_BEST.items():
        data = _poses(length0, seed)
        fit = continuous.fit(data, orders=(1, 2, 3))
        wide = continuous.fit(data, orders=range(1, 6))
        by_order = ", ".join(f"n={n} {100 * v / fit.length0:.2f} %"
                             for n, v in fit.rms_by_order.items())
        table.append({
            "figure": f"the growing-robot paper Table I: best order n at L0 = {length0} m",
            "paper": paper_order, "unit": "", "method": "continuous.fit n=1-3",
            "twin": fit.order, "best_method": "continuous.fit n=1-5", "best": wide.order,
            "band": (paper_order, paper_order), "note": f"tip error / L0 by order: {by_order}",
            "kind": "tuned", "tuned": "membrane_stiffness_n_per_m, bench_friction_n_per_m, "
                                      "base_stiffening_*",
        })
        table.append({
            "figure": f"the growing-robot paper Table I: best order's tip error / L0 "
                      f"at L0 = {length0} m",
            "paper": PAPER_ERROR[length0], "unit": "%", "method": "continuous.fit n=1-3",
            "twin": round(100 * fit.relative_error, 2), "best_method": "continuous.fit n=1-5",
            "best": round(100 * wide.relative_error, 2), "band": (1.0, 10.0),
            "kind": "predicted",
            "miss": "the parameters were set for the best order, not its error",
        })
    return table


if __name__ == "__main__":
    for row in rows():
        print(row)
