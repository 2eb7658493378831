"""Throughput of the shape models: vectorized calls vs a per-sample Python loop.

Run: ``python benchmarks/bench_models.py [--samples N]``. Prints a table of samples per second
(best of 5, time.perf_counter) and whether each target is met:

* cc.config_from_lengths + cc.tip: >= 10 M samples/s and >= 100x the loop;
* lvpcc.estimate + lvpcc.backbone at 10 markers: >= 2 M samples/s and >= 100x the loop;
* continuous.tip, n = 2 (Fresnel): >= 1 M samples/s.

The loop calls the same functions one sample at a time on a subset and is scaled to samples/s.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from softlab.models import cc, continuous, lvpcc

REPEATS = 5


def best_time(function, repeats=REPEATS):
    """Best wall time of ``function()`` over ``repeats`` runs, in seconds."""
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def cc_case(rng, samples):
    angles = np.radians([90.0, 210.0, 330.0])
    radius = 0.012
    ell = rng.uniform(0.1, 0.3, samples)
    kappa = rng.uniform(0.0, 1.5 * np.pi, samples) / ell
    phi = rng.uniform(-np.pi, np.pi, samples)
    lengths = cc.lengths_from_config(kappa, phi, ell, radius, angles)

    def vectorized(rows=lengths):
        return cc.tip(*cc.config_from_lengths(rows, radius, angles))

    def loop(rows):
        return [cc.tip(*cc.config_from_lengths(row, radius, angles)) for row in rows]

    return lengths, vectorized, loop


def lvpcc_case(rng, samples):
    h, r, p1, p2 = 0.25, 0.02, 0.7, 0.6
    fractions = np.linspace(0.1, 1.0, 10)
    pt = rng.uniform((1 - p2) * h, p1 * h, samples)
    alpha1 = rng.uniform(-1.5, 1.5, samples)
    alpha2 = rng.uniform(-1.5, 1.5, samples)
    measured = np.stack(lvpcc.sensor_lengths(pt, alpha1, alpha2, h, r, p1, p2), axis=-1)

    def run(rows):
        est = lvpcc.estimate(rows[..., 0], rows[..., 1], rows[..., 2], h, r, p1, p2)
        return lvpcc.backbone(est.Pt, est.alpha1, est.alpha2, h, fractions)

    def loop(rows):
        return [run(row) for row in rows]

    return measured, lambda rows=measured: run(rows), loop


def fresnel_case(rng, samples):
    length = rng.uniform(0.5, 1.2, samples)
    c = continuous.sharpness(2, rng.uniform(0.0, np.pi / 2, samples), length)
    data = np.stack([c, length], axis=-1)

    def run(rows):
        return continuous.tip(2, rows[..., 0], rows[..., 1])

    def loop(rows):
        return [run(row) for row in rows]

    return data, lambda rows=data: run(rows), loop


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--loop-samples", type=int, default=2_000)
    args = parser.parse_args()
    rng = np.random.default_rng(0)

    cases = [
        ("cc.config_from_lengths + cc.tip", cc_case, 10e6, 100.0),
        ("lvpcc.estimate + backbone(10)", lvpcc_case, 2e6, 100.0),
        ("continuous.tip n=2 (Fresnel)", fresnel_case, 1e6, None),
    ]
    header = f"{'model':34s} {'samples/s':>12s} {'loop/s':>10s} {'ratio':>8s}  target"
    print(f"{args.samples:,} samples, best of {REPEATS}; loop on {args.loop_samples:,} samples")
    print(header)
    print("-" * len(header))
    all_met = True
    for name, make, rate_target, ratio_target in cases:
        data, vectorized, loop = make(rng, args.samples)
        rate = args.samples / best_time(vectorized)
        subset = data[: args.loop_samples]
        loop_rate = subset.shape[0] / best_time(lambda s=subset, f=loop: f(s), repeats=3)
        ratio = rate / loop_rate
        met = rate >= rate_target and (ratio_target is None or ratio >= ratio_target)
        all_met &= met
        goal = f">= {rate_target / 1e6:g} M/s"
        if ratio_target is not None:
            goal += f", >= {ratio_target:g}x"
        verdict = "met" if met else "NOT met"
        print(f"{name:34s} {rate:12.3e} {loop_rate:10.3e} {ratio:7.0f}x  {goal}: {verdict}")
    print("all targets met" if all_met else "some targets NOT met")


if __name__ == "__main__":
    main()
