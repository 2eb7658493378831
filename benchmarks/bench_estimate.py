"""Shape estimation on the simulated LVPCC joint: accuracy of cc / lvpcc / poly, and speed.

Run: ``python benchmarks/bench_estimate.py [--samples N] [--skip-speed]`` (``make bench``).

1. **Accuracy, Sorensen & Killpack's experiment.** ``protocols/lvpcc-56.toml`` is recorded through
   the simulated board (virtual time) with exact sensors (``noise=0``) and with realistic noise
   (string pots 0.5 mm, IMU 1 deg), then ``softlab estimate --model all``. Two readings of
   "mean marker error": per sample (every marker of every held sample) and Sorensen & Killpack's
   procedure (each configuration's estimates averaged over its 2 s hold first). Targets: LVPCC <=
   2.5 mm and >= 7x below CC.
2. **Sensor placement.** The same 56 loads on joints with other sensor fractions P1, P2 (the
   rod solved directly, 200 noisy samples per configuration): where the quadratic-curvature
   estimator (``poly``, not in the papers) beats LVPCC, and where it loses.
3. **Where two arcs are right.** A joint whose base half is 4x stiffer, loaded by a tip moment:
   its true shape *is* two arcs; LVPCC against poly.
4. **Speed.** A 1,000,000-sample lvpcc-joint session file (written here, not kept) through
   ``softlab estimate`` end to end in a child process (target < 5 s), and the estimators against
   a per-sample Python loop in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from softlab.device import open_device
from softlab.device.sim.lvpcc_joint import LVPCCJoint, rod_grid, solve_rod
from softlab.estimators import get
from softlab.models import lvpcc
from softlab.models import rod as rod_model
from softlab.numerics import metrics
from softlab.protocols import configurations as conf
from softlab.protocols.estimate import BLOCK_ROWS, estimate_session
from softlab.rigs import load_rig, parse_rig
from softlab.store import ColumnSpec, SessionWriter

ROOT = Path(__file__).resolve().parent.parent
PROTOCOL = ROOT / "protocols" / "lvpcc-56.toml"
MM = 1e3
MODELS = ("cc", "lvpcc", "poly", "rod")


def mark(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


# --- 1. accuracy through the board ----------------------------------------------------------
def mean_error(m: dict, windowed: bool) -> float:
    """Mean marker error per sample, or of the window-averaged estimates (Sorensen & Killpack)."""
    return m["configurations"]["window_marker_error_mean_m"] if windowed else m[
        "marker_error_mean_m"]


def record(url: str, path: Path) -> None:
    spec = conf.load_spec(PROTOCOL)
    with open_device(url) as dev:
        result = conf.run(dev, spec, path, force=True, wire=False)
    if result.exit_status != "ok":
        raise SystemExit(f"recording failed: {result.reason}")


def accuracy(folder: Path) -> dict:
    print("\n1. Sorensen & Killpack's experiment: 56 random loaded configurations, 2 s each at "
          "100 Hz")
    print("   (protocols/lvpcc-56.toml on sim://lvpcc-joint, virtual time; errors in mm)\n")
    rows = {}
    for label, query in (("exact", "noise=0"), ("noisy", "noise=1")):
        path = folder / f"lvpcc-56-{label}.h5"
        start = time.perf_counter()
        record(f"sim://lvpcc-joint?clock=virtual&seed=56&{query}", path)
        took = time.perf_counter() - start
        report = estimate_session(path, "all")
        rows[label] = {r.model: r.metrics for r in report.results if r.skipped is None}
        print(f"   {label}: recorded {report.samples:,} samples in {took:.1f} s "
              f"(softlab estimate {path.name} --model all)")
    header = (f"   {'sensors':8} {'model':11} {'mean':>7} {'median':>7} {'win mean':>9} "
              f"{'win median':>10} {'cfg median':>10} {'marker0':>8} {'marker9':>8}")
    print("\n" + header)
    for label, models in rows.items():
        for name in ("cc", "lvpcc", "poly", "rod", "continuous"):
            if name not in models:
                continue
            m = models[name]
            c = m["configurations"]
            per = m["marker_error_per_marker_m"]
            print(f"   {label:8} {name:11} {m['marker_error_mean_m'] * MM:7.2f} "
                  f"{m['marker_error_median_m'] * MM:7.2f} "
                  f"{c['window_marker_error_mean_m'] * MM:9.2f} "
                  f"{c['window_marker_error_median_m'] * MM:10.2f} "
                  f"{c['config_median_mean_m'] * MM:10.2f} {per['marker0'] * MM:8.2f} "
                  f"{per['marker9'] * MM:8.2f}")
    print("   (mean, median: per sample; win: each configuration's estimates averaged over its "
          "hold first, as Sorensen & Killpack;\n    cfg median: Sorensen & Killpack's 'average "
          "median error'; they report 2.35 (LVPCC) vs 16.61 mm (CC))\n")
    print("   targets: LVPCC mean marker error <= 2.5 mm and >= 7x below CC")
    for label, models in rows.items():
        for reading, windowed in (("per sample", False),
                                  ("Sorensen & Killpack window-averaged", True)):
            a, b, c, d = (mean_error(models[k], windowed) for k in ("lvpcc", "cc", "poly", "rod"))
            print(f"   {label:6} {reading:25} LVPCC {a * MM:5.2f} mm [{mark(a <= 2.5e-3)}]  "
                  f"CC/LVPCC {b / a:5.1f}x [{mark(b / a >= 7)}]   poly {c * MM:5.2f} mm   "
                  f"rod {d * MM:5.2f} mm [{mark(d <= 0.5 * min(a, c))}: <= half of both]")
    return rows


# --- 2. sensor placement ---------------------------------------------------------------------
def joint_rig(p1: float, p2: float):
    text = load_rig("lvpcc-joint").text
    text = text.replace("sensor1_fraction_ratio = 0.75", f"sensor1_fraction_ratio = {p1}")
    text = text.replace("sensor2_fraction_ratio = 0.75", f"sensor2_fraction_ratio = {p2}")
    return parse_rig(text, source=f"lvpcc-joint P1={p1} P2={p2}")


def synthetic(rig, exact_rows: np.ndarray, repeats: int, noise: float, seed: int = 1):
    """Samples and truth (n, 10, 3) of configurations held for ``repeats`` samples each."""
    plant = LVPCCJoint(rig, np.random.default_rng(seed), noise=noise)
    g = rig.geometry
    h, r = g["length_m"], g["sensor_offset_m"]
    p1, p2 = g["sensor1_fraction_ratio"], g["sensor2_fraction_ratio"]
    psi1, psi2, alpha = (np.repeat(exact_rows[:, k], repeats) for k in range(3))
    n = len(psi1)
    rng = np.random.default_rng(seed)
    samples = {"t": np.arange(n) * 0.01,
               "string_length1": p1 * h - r * psi1, "string_length2": p2 * h - r * (alpha - psi2),
               "tip_angle": alpha}
    if noise:
        for c in rig.channels:
            samples[c.name] = samples[c.name] + rng.normal(0, c.noise * noise, n)
    truth = np.zeros((n, 10, 3))
    truth[..., :2] = np.repeat(exact_rows[:, 3:].reshape(-1, 10, 2), repeats, axis=0)
    labels = np.repeat(np.arange(len(exact_rows)), repeats)
    del plant
    return samples, truth, labels


def score(rig, samples, truth, labels):
    out = {}
    for name in MODELS:
        est = get(name)(rig, samples)
        err = metrics.point_errors(est.points, truth)
        per = metrics.per_configuration(est.points, truth, labels)
        out[name] = (float(np.nanmean(err)), float(np.nanmean(per.marker_errors)))
    return out


def placement() -> None:
    print("\n2. Sensor placement: the same 56 loads, other P1, P2 (mean marker error, mm; "
          "noisy: 200 samples per configuration)\n")
    base = load_rig("lvpcc-joint")
    spec = conf.load_spec(PROTOCOL)
    efforts = conf.draw_efforts(spec, base)
    print(f"   {'P1':>5} {'P2':>5} | {'exact: cc':>9} {'lvpcc':>7} {'poly':>7} {'rod':>7} | "
          f"{'noisy: lvpcc':>12} {'poly':>7} {'rod':>7} | {'win: lvpcc':>10} {'poly':>7} "
          f"{'rod':>7} | best (noisy)")
    for p1, p2 in ((0.75, 0.75), (0.65, 0.65), (0.6, 0.6), (0.85, 0.85), (0.55, 0.55),
                   (0.52, 0.52), (0.6, 0.8), (0.8, 0.6), (0.4, 0.9), (0.9, 0.4), (0.3, 0.3),
                   (0.95, 0.95)):
        rig = joint_rig(p1, p2)
        plant = LVPCCJoint(rig, np.random.default_rng(0), noise=0)
        rows = plant.shape_values(efforts)
        exact = score(rig, *synthetic(rig, rows, 1, 0.0))
        noisy = score(rig, *synthetic(rig, rows, 200, 1.0))
        best = min(("lvpcc", "poly", "rod"), key=lambda k: noisy[k][0])
        print(f"   {p1:5.2f} {p2:5.2f} | {exact['cc'][0] * MM:9.2f} "
              f"{exact['lvpcc'][0] * MM:7.2f} {exact['poly'][0] * MM:7.2f} "
              f"{exact['rod'][0] * MM:7.2f} | "
              f"{noisy['lvpcc'][0] * MM:12.2f} {noisy['poly'][0] * MM:7.2f} "
              f"{noisy['rod'][0] * MM:7.2f} | "
              f"{noisy['lvpcc'][1] * MM:10.2f} {noisy['poly'][1] * MM:7.2f} "
              f"{noisy['rod'][1] * MM:7.2f} | {best}")
    print("   (P1 + P2 < 1: the sensors do not overlap and LVPCC's transition must lie in the "
          "gap between them;\n    P1 + P2 near 1: the sensors' inner ends meet and the cubic "
          "is ill-conditioned)")


# --- 3. a joint that really is two arcs --------------------------------------------------------
def two_zone() -> None:
    print("\n3. A joint whose base 40 % is 4x stiffer, loaded by a tip moment (and a small "
          "force):\n   its true shape is two arcs (exactly, without the force)\n")
    rig = load_rig("lvpcc-joint")
    g = rig.geometry
    h, split = g["length_m"], 0.4 * g["length_m"]
    rng = np.random.default_rng(3)
    k = 56
    grid = rod_grid(h, [split, *g["marker_positions_m"], h * (1 - g["sensor2_fraction_ratio"]),
                        h * g["sensor1_fraction_ratio"]])
    node = {round(v, 12): int(np.argmin(np.abs(grid - v))) for v in grid}

    def at(v):
        return node[round(min(node, key=lambda q: abs(q - v)), 12)]

    print(f"   {'tip force':>10} | {'exact: cc':>9} {'lvpcc':>7} {'poly':>7} {'rod':>7} | "
          f"{'noisy: lvpcc':>12} {'poly':>7} {'rod':>7}   (rod assumes the rig's uniform EI "
          "with its ripple)")
    for force in (0.0, 2.0, 6.0):
        moment = rng.uniform(-2, 2, k)
        sol = solve_rod(0.0, force * rng.uniform(0, 1, k), moment, 0.5, h, grid,
                        profile=lambda s: np.where(s < split, 4.0, 1.0))
        s1, s2 = h * g["sensor1_fraction_ratio"], h * (1 - g["sensor2_fraction_ratio"])
        rows = np.column_stack([sol.heading[:, at(s1)], sol.heading[:, at(s2)],
                                sol.heading[:, -1]] + [
            (sol.y if axis else sol.x)[:, at(p)] for p in g["marker_positions_m"]
            for axis in (0, 1)])
        exact = score(rig, *synthetic(rig, rows, 1, 0.0))
        noisy = score(rig, *synthetic(rig, rows, 200, 1.0))
        print(f"   {force:8.1f} N | {exact['cc'][0] * MM:9.2f} {exact['lvpcc'][0] * MM:7.2f} "
              f"{exact['poly'][0] * MM:7.2f} {exact['rod'][0] * MM:7.2f} | "
              f"{noisy['lvpcc'][0] * MM:12.2f} {noisy['poly'][0] * MM:7.2f} "
              f"{noisy['rod'][0] * MM:7.2f}")


# --- 5. held out: elastica from an independent integrator -------------------------------------
HELD_OUT_EI = 0.5          # N m^2: the rig's EI at 60 kPa
HELD_OUT_MASS = 0.4        # kg/m: a real joint's order of magnitude (the simulator has none)


def elastica_bvp(force, moment, q, h, points):
    """A clamped planar elastica by scipy's collocation (solve_bvp), written here apart from
    softlab: state (psi, kappa, x, y) in s, kappa' = n_x sin psi - n_y cos psi with
    n(s) = F/EI + q (h - s); psi(0) = x(0) = y(0) = 0, kappa(h) = M/EI. Continuation in the
    load from straight. Returns heading at ``points`` and (x, y) there, or None."""
    from scipy.integrate import solve_bvp

    def solve(lam, guess_s, guess_y):
        f, mu, qq = lam * np.asarray(force), lam * moment, lam * np.asarray(q)

        def rhs(s, y):
            nx = f[0] + qq[0] * (h - s)
            ny = f[1] + qq[1] * (h - s)
            return np.vstack([y[1], nx * np.sin(y[0]) - ny * np.cos(y[0]), np.cos(y[0]),
                              np.sin(y[0])])

        def bc(a, b):
            return np.array([a[0], b[1] - mu, a[2], a[3]])

        return solve_bvp(rhs, bc, guess_s, guess_y, tol=1e-9, max_nodes=200000)

    s = np.linspace(0, h, 81)
    y = np.vstack([np.zeros_like(s), np.zeros_like(s), s, np.zeros_like(s)])
    sol = None
    for lam in np.linspace(0.25, 1.0, 4):
        sol = solve(lam, s, y)
        if not sol.success:
            return None
        s, y = sol.x, sol.y
    values = sol.sol(np.asarray(points))
    return values[0], values[2:4].T


def held_out_set(k: int, seed: int = 2026):
    """k loaded joints in three families of k / 3: any tip force (up to 16 N, any direction)
    and moment (+-2 N m); a strong force lateral and back toward the base with a moment the
    same way (1.5-3 N m: C-shapes, many past 90 degrees); a lateral force with a moment against it
    (S-shapes). Gravity upright or
    sideways at random. Returns F / EI (k, 2), M / EI (k,), gravity angle (k,)."""
    rng = np.random.default_rng(seed)
    family = np.arange(k) % 3
    side = np.where(rng.random(k) < 0.5, 1.0, -1.0)
    magnitude = np.where(family == 0, rng.uniform(0, 16, k), rng.uniform(6, 16, k))
    # C: lateral and back toward the base (a cable pulled over), so the tip turns past 90 deg.
    direction = np.where(family == 0, rng.uniform(-np.pi, np.pi, k),
                         side * np.where(family == 1, rng.uniform(0.5 * np.pi, 0.85 * np.pi, k),
                                         rng.uniform(np.pi / 3, 2 * np.pi / 3, k)))
    force = np.stack([magnitude * np.cos(direction), magnitude * np.sin(direction)], -1)
    moment = np.where(family == 0, rng.uniform(-2, 2, k),
                      np.where(family == 1, side * rng.uniform(1.5, 3, k),
                               -side * rng.uniform(0.8, 2, k)))
    gravity = np.where(rng.random(k) < 0.5, np.pi, -np.pi / 2)   # upright or lying sideways
    return force / HELD_OUT_EI, moment / HELD_OUT_EI, gravity


def held_out_rig(p: float, gravity_angle: float, noise: bool):
    text = joint_rig(p, p).text
    text = text.replace("stiffness_ripple_ratio = 0.1 ", "stiffness_ripple_ratio = 0.0 ")
    text = re.sub(r"rod_mass_per_length_kg_per_m = [0-9.]+",
                  f"rod_mass_per_length_kg_per_m = {HELD_OUT_MASS}", text)
    text = text.replace("rod_gravity_angle_rad = 3.141592653589793 ",
                        f"rod_gravity_angle_rad = {gravity_angle!r} ")
    if not noise:   # a rig without noise figures: the rod fits every sample alone
        text = text.replace("noise = 0.0005 ", "noise = 0.0 ").replace(
            "noise = 0.017453292519943295 ", "noise = 0.0 ")
    return parse_rig(text, source=f"held-out lvpcc-joint P={p}")


def held_out(k: int = 120, repeats: int = 200) -> None:
    print(f"\n5. Held out: {k} loaded elastica from scipy's solve_bvp (collocation, written in "
          "this benchmark,\n   not softlab's rod code): tip force up to 16 N in any direction, "
          f"tip moment up to 3 N m,\n   EI {HELD_OUT_EI} N m^2, own weight {HELD_OUT_MASS} kg/m "
          "upright or sideways, uniform stiffness (the rig's ripple set to 0).\n"
          f"   Mean marker error, mm; noisy: {repeats} samples per joint with the rig's noise "
          "(0.5 mm, 1 deg);\n   rod* = rod without its regularization (no smoothing, no load "
          "prior); poly+s = poly fed the rod's\n   smoothed readings (the same averaging over the "
          "previous samples, for a fair comparison)\n")
    f, mu, gravity = held_out_set(k)
    w_over_ei = HELD_OUT_MASS * 9.80665 / HELD_OUT_EI
    print(f"   {'P':>5} | {'sensors':7} | {'lvpcc':>7} {'poly':>7} {'rod':>7} {'rod*':>7} "
          f"{'poly+s':>7} | "
          f"{'win: lvpcc':>10} {'poly':>7} {'rod':>7} | target: rod <= half of lvpcc and poly")
    for p in (0.75, 0.6):
        h = 0.25
        points = np.r_[p * h, (1 - p) * h, h, np.arange(1, 11) * h / 10]
        rows, kinds = [], []
        for i in range(k):
            q = w_over_ei * np.array([np.cos(gravity[i]), np.sin(gravity[i])])
            out = elastica_bvp(f[i], mu[i], q, h, points)
            if out is None:
                continue
            heading, xy = out
            kappa_sign = np.sign(np.diff(heading[3:]))
            kinds.append(("S" if (kappa_sign > 0).any() and (kappa_sign < 0).any() else "C",
                          abs(heading[2]) > np.pi / 2))
            rows.append((i, heading[:3], xy[3:]))
        n_s = sum(1 for kind, _ in kinds if kind == "S")
        n_90 = sum(1 for _, past in kinds if past)
        print(f"   (P = {p}: {len(rows)} of {k} solved: {n_s} S-shapes, {len(rows) - n_s} "
              f"C-shapes, {n_90} with the tip past 90 degrees)")
        for label, noise in (("exact", False), ("noisy", True)):
            results = {name: [] for name in ("lvpcc", "poly", "rod", "rod*", "poly+s")}
            for angle in (np.pi, -np.pi / 2):
                chosen = [row for row in rows if gravity[row[0]] == angle]
                if not chosen:
                    continue
                headings = np.array([row[1] for row in chosen])
                truth_xy = np.array([row[2] for row in chosen])
                table = np.column_stack([headings, truth_xy.reshape(len(chosen), -1)])
                reps = repeats if noise else 1
                rig = held_out_rig(p, float(angle), True)   # the estimator knows the noise
                samples, truth, labels = synthetic(rig, table, reps, 1.0 if noise else 0.0)
                plain = held_out_rig(p, float(angle), False)
                smoothed = dict(samples)
                cov = rod_model.reading_covariance(5e-4, 5e-4, np.radians(1.0), 0.1)
                (smoothed["string_length1"], smoothed["string_length2"],
                 smoothed["tip_angle"], _) = rod_model.smooth_readings(
                    samples["string_length1"], samples["string_length2"], samples["tip_angle"],
                    h, 0.1, p, p, covariance=cov)
                for name, use_rig, model, data in (
                        ("lvpcc", rig, "lvpcc", samples), ("poly", rig, "poly", samples),
                        ("rod", rig, "rod", samples), ("rod*", plain, "rod", samples),
                        ("poly+s", rig, "poly", smoothed)):
                    est = get(model)(use_rig, data)
                    err = metrics.point_errors(est.points, truth)
                    per = metrics.per_configuration(est.points, truth, labels)
                    results[name].append((np.nansum(err), np.isfinite(err).sum(),
                                          np.nansum(per.marker_errors),
                                          np.isfinite(per.marker_errors).sum()))
            mean = {name: sum(v[0] for v in vals) / sum(v[1] for v in vals)
                    for name, vals in results.items()}
            win = {name: sum(v[2] for v in vals) / sum(v[3] for v in vals)
                   for name, vals in results.items()}
            ok = mean["rod"] <= 0.5 * min(mean["lvpcc"], mean["poly"])
            ok_win = win["rod"] <= 0.5 * min(win["lvpcc"], win["poly"])
            print(f"   {p:5.2f} | {label:7} | {mean['lvpcc'] * MM:7.3f} {mean['poly'] * MM:7.3f} "
                  f"{mean['rod'] * MM:7.3f} {mean['rod*'] * MM:7.3f} {mean['poly+s'] * MM:7.3f} | "
                  f"{win['lvpcc'] * MM:10.3f} {win['poly'] * MM:7.3f} {win['rod'] * MM:7.3f} | "
                  f"per sample [{mark(ok)}], window-averaged [{mark(ok_win)}]")


def rod_speed(configurations: int = 56, per: int = 200) -> None:
    """Batched rod.estimate + 10-marker backbone over one session's worth of samples, against
    a per-sample loop of the same code."""
    from softlab.models import rod

    print(f"\n6. Rod speed: rod.estimate + rod.backbone (10 markers) over {configurations} x {per} "
          "noisy samples (Sorensen & Killpack's session), batched, against a per-sample loop\n")
    rig = load_rig("lvpcc-joint")
    plant = LVPCCJoint(rig, np.random.default_rng(0), noise=0)
    spec = conf.load_spec(PROTOCOL)
    rows = plant.shape_values(conf.draw_efforts(spec, rig))
    data, _, _ = synthetic(rig, rows, per, 1.0)
    g = rig.geometry
    h, r, p1, p2 = (g[k] for k in ("length_m", "sensor_offset_m", "sensor1_fraction_ratio",
                                   "sensor2_fraction_ratio"))
    fractions = np.array(g["marker_positions_m"]) / h
    m1, m2, al = data["string_length1"], data["string_length2"], data["tip_angle"]
    best = np.inf
    for _ in range(3):
        start = time.perf_counter()
        e = rod.estimate(m1, m2, al, h, r, p1, p2)
        rod.backbone(e, h, fractions)
        best = min(best, time.perf_counter() - start)
    rate = len(m1) / best
    loop_n = 200
    start = time.perf_counter()
    for i in range(0, len(m1), len(m1) // loop_n):
        e1 = rod.estimate(m1[i], m2[i], al[i], h, r, p1, p2)
        rod.backbone(e1, h, fractions)
    loop_rate = loop_n / (time.perf_counter() - start)
    func = get("rod")
    start = time.perf_counter()
    func(rig, data)
    est_rate = len(m1) / (time.perf_counter() - start)
    print(f"   batched: {len(m1):,} samples in {best:.3f} s = {rate:,.0f} samples/s "
          f"[{mark(rate >= 20000)}: >= 20,000/s]; mean LM iterations {e.iterations.mean():.1f}")
    print(f"   per-sample loop: {loop_rate:,.0f} samples/s; batched / loop = "
          f"{rate / loop_rate:,.0f}x [{mark(rate / loop_rate >= 100)}: >= 100x]")
    print(f"   estimators.rod (smoothing, ripple profile, 10 markers + tip): {est_rate:,.0f} "
          "samples/s")


# --- 4. speed --------------------------------------------------------------------------------
def big_file(path: Path, samples: int, configurations: int = 5000) -> None:
    rig = load_rig("lvpcc-joint")
    spec = conf.load_spec(PROTOCOL).replace(configurations=configurations, seed=7)
    efforts = conf.draw_efforts(spec, rig)
    plant = LVPCCJoint(rig, np.random.default_rng(0), noise=0)
    rows = plant.shape_values(efforts)
    repeats = -(-samples // configurations)
    data, truth, _ = synthetic(rig, rows, repeats, 1.0)
    data = {k: v[:samples] for k, v in data.items()}
    n = samples
    t = np.arange(n) / 100.0
    index = {"t": t, "seq": np.arange(n), "board_time": t, "host_time": t}
    streams = {"samples": [ColumnSpec(c.name, c.unit, c.kind) for c in rig.channels],
               "truth": [ColumnSpec(c.name, c.unit, c.kind) for c in rig.truth]}
    with SessionWriter(path, rig_text=rig.text, rig_name=rig.name, device_url="benchmark",
                       device_info={"kind": "benchmark"}, protocol="configurations",
                       params={}, streams=streams, force=True, wire=False,
                       chunk_rows=65536) as w:
        w.append("samples", {**index, **{c.name: data[c.name] for c in rig.channels}})
        flat = truth[:n, :, :2].reshape(n, 20)
        w.append("truth", {**index, **{c.name: flat[:, j] for j, c in enumerate(rig.truth)}})
        for k in range(0, n, repeats):  # one configuration phase per held configuration
            w.event(float(t[k]), "phase", name="configuration", index=k // repeats)


def cli_time(args: list[str]) -> tuple[float, dict | None]:
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "softlab.cli", "estimate", *args],
                          capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, "COLUMNS": "120"})
    took = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"softlab estimate failed: {done.stderr.strip()}")
    return took, json.loads(done.stdout) if "--json" in args else None


def speed(folder: Path, samples: int) -> None:
    print(f"\n4. Speed: softlab estimate over a {samples:,}-sample lvpcc-joint file, end to end "
          "(a child process: start-up, read, estimate, metrics, print)\n")
    path = folder / "big.h5"
    start = time.perf_counter()
    big_file(path, samples)
    print(f"   wrote {path.name}: {path.stat().st_size / 1e6:.0f} MB in "
          f"{time.perf_counter() - start:.1f} s")
    for args in (["--model", "lvpcc", "--json"], ["--model", "poly", "--json"],
                 ["--model", "lvpcc", "-o", str(folder / "out.h5"), "--force", "--json"],
                 ["--model", "all", "--json"]):
        took, report = cli_time([str(path), *args])
        ok = took < 5.0
        what = " ".join(a for a in args if a != "--json" and not a.endswith("out.h5"))
        print(f"   softlab estimate big.h5 {what:28} {took:6.2f} s  "
              f"[{mark(ok) if args[1] == 'lvpcc' else 'info'}: target < 5 s]")
    # Estimators against a per-sample Python loop (the same functions, one sample at a time).
    rig = load_rig("lvpcc-joint")
    plant = LVPCCJoint(rig, np.random.default_rng(0), noise=0)
    spec = conf.load_spec(PROTOCOL).replace(configurations=1000, seed=9)
    rows = plant.shape_values(conf.draw_efforts(spec, rig))
    data, _, _ = synthetic(rig, rows, samples // 1000, 1.0)
    g = rig.geometry
    h, r, p1, p2 = (g[k] for k in ("length_m", "sensor_offset_m", "sensor1_fraction_ratio",
                                   "sensor2_fraction_ratio"))
    fractions = np.array(g["marker_positions_m"]) / h
    m1, m2, al = data["string_length1"], data["string_length2"], data["tip_angle"]
    loop_n = 2000
    start = time.perf_counter()
    for i in range(loop_n):
        e = lvpcc.estimate(m1[i], m2[i], al[i], h, r, p1, p2)
        lvpcc.backbone(e.Pt, e.alpha1, e.alpha2, h, fractions)
    loop_rate = loop_n / (time.perf_counter() - start)
    print(f"\n   {'estimator':28} {'samples/s':>12} {'x loop':>8}   (blocks of {BLOCK_ROWS:,} "
          "samples, as softlab estimate calls them)")
    print(f"   {'per-sample Python loop':28} {loop_rate:12,.0f} {1.0:8.1f}   "
          "(lvpcc.estimate + backbone, one sample per call)")
    for name in ("lvpcc", "poly", "cc", "continuous"):   # rod: section 6 (25x slower)
        func = get(name)
        start = time.perf_counter()
        for lo in range(0, len(m1), BLOCK_ROWS):
            func(rig, {k: v[lo:lo + BLOCK_ROWS] for k, v in data.items()})
        rate = len(m1) / (time.perf_counter() - start)
        print(f"   {'estimators.' + name:28} {rate:12,.0f} {rate / loop_rate:8.0f}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--skip-speed", action="store_true")
    parser.add_argument("--only", default="", help="comma-separated sections to run: "
                        "board,placement,two-zone,held-out,rod-speed,speed (default: all)")
    args = parser.parse_args(argv)
    only = {x.strip() for x in args.only.split(",") if x.strip()}

    def want(name):
        return not only or name in only

    with tempfile.TemporaryDirectory(prefix="bench-estimate-") as tmp:
        folder = Path(tmp)
        if want("board"):
            accuracy(folder)
        if want("placement"):
            placement()
        if want("two-zone"):
            two_zone()
        if want("held-out"):
            held_out()
        if want("rod-speed") and not args.skip_speed:
            rod_speed()
        if want("speed") and not args.skip_speed:
            speed(folder, args.samples)
    return 0


if __name__ == "__main__":
    sys.exit(main())
