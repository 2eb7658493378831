"""Contact localization on the simulated Squishy: a campaign of the paper's size, end to end.

Run: ``python benchmarks/bench_contact.py [--trials 10] [--seed 0]``. In virtual time it records
5 pressures x 12 labels x N trials (the paper: N = 10), and a free-space sweep; then prints

* the six classifiers' accuracy on held-out trials (grouped 5-fold) beside the paper's random
  80/20 split of the samples;
* the time to fit the saved random forest on the whole dataset, and of a whole train-contact
  (reading the file, both evaluations, the fit);
* the time of one live prediction (a single sample's predict_proba, as at an event);
* whether a saved model reloads to identical predictions;
* the discs estimator's mean error per disc on the sweep (the paper: 0.174, 0.227, 0.237 cm).

Targets: random forest held-out accuracy >= 96 %, fit < 5 s, prediction <= 5 ms, identical
reload. Exits 1 if one is missed. Single-threaded (n_jobs=1): the machine is shared.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from softlab.device import open_device
from softlab.estimators.discs import disc_errors, estimate
from softlab.numerics import contact
from softlab.protocols import contact as pc
from softlab.protocols.session import phase_windows
from softlab.store import SessionReader

PAPER_ERRORS_CM = {"disc2": 0.174, "disc3": 0.227, "disc4": 0.237}


def best_of(function, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def photocell_detection(path, params, radii):
    """Bounding spheres on the photocell-estimated tip: pushes seen, free-space false alarms."""
    with SessionReader(path) as reader:
        s = reader.stream("samples")
        events = reader.events()
        rig = reader.rig()
    tip = pc.tip_positions(rig, s, "estimate")
    phases = pc._phases(events)
    t, pressure = s["t"], s["chamber_pressure"]
    reference = np.zeros(len(t), bool)
    levels = []
    for start, end, info in phase_windows(events, "reference", info=True):
        reference |= (t >= start) & (t < end)
        levels.append(info["pressure_pa"])
    windows = pc.trial_windows(phases, "pusher")
    free = np.zeros(len(t), bool)
    for _k, start, end, _info in windows:  # released and settled: 0.8 s after the hold
        free |= (t >= start + params.hold_s + 0.8) & (t < end)
    out = {}
    for radius in radii:
        sphere = contact.BoundingSphere.from_reference(pressure[reference], tip[reference],
                                                       levels, radius)
        outside = sphere.outside(tip, pressure)
        seen = sum(bool(np.any(outside[(t >= a) & (t < a + params.hold_s)]))
                   for _k, a, _b, _i in windows)
        out[radius] = (seen, len(windows), int(np.count_nonzero(outside & free)),
                       int(np.count_nonzero(free)))
    return out


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    ok = True
    with tempfile.TemporaryDirectory(prefix="bench-contact-") as tmp:
        folder = Path(tmp)
        params = pc.load_protocol(trials=args.trials, seed=args.seed)
        campaign = folder / "campaign.h5"
        start = time.perf_counter()
        with open_device(f"sim://squishy?seed={args.seed}&clock=virtual") as dev:
            result = pc.record_contact(dev, campaign, replace(params, sweep=False))
        record_s = time.perf_counter() - start
        sweep = folder / "sweep.h5"
        with open_device(f"sim://squishy?seed={args.seed + 1}&clock=virtual") as dev:
            pc.record_contact(dev, sweep, params, sweep_only=True)
        print(f"campaign: {params.n_trials} trials, {result.samples:,} samples at "
              f"{params.rate_hz:g} Hz ({params.duration_s():.0f} s simulated) recorded in "
              f"{record_s:.1f} s")

        start = time.perf_counter()
        data = pc.load_campaign([campaign])
        load_s = time.perf_counter() - start
        print(f"labelled: {len(data.y):,} contact samples of {data.n_trials} trials "
              f"(tip from the {data.tip_source}; read in {load_s:.2f} s)\n")
        print(f"{'classifier':<26}{'held-out trials':>16}{'random 80/20':>14}{'fit s':>8}")
        evaluations = []
        for name in contact.CLASSIFIERS:
            e = contact.evaluate(name, data.X, data.y, data.groups, args.seed)
            evaluations.append(e)
            print(f"{name + ' (' + contact.CLASSIFIERS[name] + ')':<26}"
                  f"{100 * e.grouped_accuracy:>15.2f}%{100 * e.random_split_accuracy:>13.2f}%"
                  f"{e.fit_s:>8.2f}")
        rf = next(e for e in evaluations if e.classifier == "rf")
        labels = rf.labels
        print("\nrandom forest, held-out trials: confusion (rows true, columns predicted)")
        print("     " + " ".join(f"{x:>4}" for x in labels))
        for i, label in enumerate(labels):
            print(f"{label:>4} " + " ".join(f"{int(v):>4}" if v else "   ." for v in
                                            rf.confusion[i]))

        pipeline = contact.make_pipeline("rf", args.seed)
        fit_s = best_of(lambda: pipeline.fit(data.X, data.y), 3)
        start = time.perf_counter()
        trained = pc.train([campaign], "rf", args.seed)
        train_s = time.perf_counter() - start
        model_path = pc.save_model(trained.model, folder / "model.skops")
        loaded = pc.load_model(model_path)
        same = bool(np.array_equal(loaded["pipeline"].predict_proba(data.X),
                                   trained.model["pipeline"].predict_proba(data.X)))
        rows = np.random.default_rng(1).choice(len(data.X), 500, replace=False)
        model = loaded["pipeline"]
        model.predict_proba(data.X[:1])  # warm
        times = []
        for k in rows:
            start = time.perf_counter()
            model.predict_proba(data.X[k:k + 1])
            times.append(time.perf_counter() - start)
        ms = np.array(times) * 1000.0

        with SessionReader(sweep) as reader:
            samples = reader.stream("samples")
            truth = reader.stream("truth")
            rig = reader.rig()
        errors = disc_errors(estimate(rig, samples), truth)
        photocell_tip = photocell_detection(campaign, params, (0.008, 0.018, 0.020))

    checks = [
        ("random forest, held-out trials >= 96 %", f"{100 * rf.grouped_accuracy:.2f} %",
         rf.grouped_accuracy >= 0.96),
        ("  (the paper's random 80/20 split)", f"{100 * rf.random_split_accuracy:.2f} %", True),
        ("fit on the whole dataset < 5 s", f"{fit_s:.2f} s", fit_s < 5.0),
        ("  (whole train-contact: read, evaluate, fit)", f"{train_s:.2f} s", True),
        ("live prediction <= 5 ms (median)", f"{np.median(ms):.2f} ms", np.median(ms) <= 5.0),
        ("  (95th percentile, max)", f"{np.percentile(ms, 95):.2f}, {ms.max():.2f} ms", True),
        ("saved model reloads to identical predictions", "yes" if same else "NO", same),
    ]
    print()
    for name, value, passed in checks:
        ok &= passed
        print(f"{name:<48}{value:>16}  {'ok' if passed else 'MISSED'}")
    print("\nwithout a tracker (tip from the photocells): pushes seen / false alarms in free space")
    for radius, (seen, trials, false, free) in photocell_tip.items():
        print(f"  sphere {1000 * radius:4.0f} mm: {seen}/{trials} pushes "
              f"({100 * seen / trials:.1f} %), {false} of {free} free-space samples outside")
    print("\ndiscs estimator on the free-space sweep (mean error per disc, cm; paper in brackets):")
    print("  " + ", ".join(f"{k} {100 * v:.3f} ({PAPER_ERRORS_CM[k]})" for k, v in
                           errors.items()))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
