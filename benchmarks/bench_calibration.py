"""Calibration accuracy and speed on the simulated rigs (issue 4's targets).

Run: ``python benchmarks/bench_calibration.py [--quick]``. Everything runs in virtual time,
seeded, so the figures are reproducible; ``--quick`` shortens the protocols (a smoke test).

1. **sperling-arm, fresh recording.** Calibrate with ``protocols/sperling-cycles.toml``
   (seed 11), then record a *fresh* run of the same physical unit with another seed (21): one
   conditioning cycle (a new simulated board starts with virgin sensors, so its first cycle is
   the Mullins cycle the thesis discards), then random counter targets, partly differential,
   each held 4 s. The calibrated lengths are compared with the true sensor lengths over the
   settled last second of every hold, and over every sample in range.

   The **noise floor** is the length noise of an ideal inversion of the noise-free sensor:
   the ADC noise (0.5 LSB rms) and quantization (1/sqrt(12) LSB) carried through the divider
   (eq 4.1) and the sensor's slope dL/dR, per sample, then rms. It is checked against the
   measured spread of the calibrated length within each settled hold.
   Target: settled RMSE <= 1.5 x the noise floor.
2. **Electrolycra, load/unload vs one curve.** Calibrate with
   ``protocols/electrolycra-load-unload.toml`` (seed 1), then a fresh run (seed 7, same
   specimens): full cycles at 350 mm/min (a speed between the calibrated ones), and random
   partial cycles. Length RMSE of the load/unload calibration against one 4th-order curve fitted
   to all the averaged data. Target: ratio >= 2.
3. **I-Support.** Patterns 1 and 2 and a short babbling with the strips calibrated from the
   tensile material curves (and from the rig's Table I); strip length RMSE; and Table II's
   figures (tip RMSE per axis, normalized RMSE %, Maselli et al. eq 2) from ``softlab.models.cc`` on
   the six calibrated strips, after the paper's output filter.
4. **Speed.** Fit time of a calibration from its session, and apply throughput.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from softlab.device import open_device
from softlab.models import cc
from softlab.numerics.calibration import Calibration, Curve, zero_phase_lowpass
from softlab.protocols import calibrate as pc
from softlab.protocols.runner import Runner, acquire, command, phase, stop_stream, stream
from softlab.protocols.session import create_session
from softlab.store import SessionReader

ADC_NOISE_LSB = 0.5


def mm(x: float) -> str:
    return f"{x * 1000:.3f} mm"


def calibrate(url: str, protocol: str, path: Path, overrides=None):
    proto = pc.load_protocol(protocol, overrides or {})
    with open_device(url) as dev:
        outcome = pc.run(dev, proto, path, force=True)
    if outcome.error is not None:
        raise outcome.error
    return proto, outcome


def record(url: str, path: Path, steps) -> dict[str, np.ndarray]:
    with open_device(url) as dev:
        session = create_session(dev, path, "bench", {}, force=True)
        result = Runner(dev, session).run(iter(steps))
    assert result.exit_status == "ok", result
    with SessionReader(path) as r:
        data = r.stream()
        data.update({k: v for k, v in r.stream("truth").items() if k not in data})
        data["events"] = r.events()
    return data


# --- 1. sperling-arm -----------------------------------------------------------------------------
def sperling(tmp: Path, quick: bool) -> bool:
    over = {"cycles": 3, "steps": 5} if quick else {}
    t0 = time.perf_counter()
    proto, outcome = calibrate("sim://sperling-arm?seed=11&clock=virtual&unit=0",
                               "sperling-cycles", tmp / "sperling-cal.h5", over)
    run_s = time.perf_counter() - t0
    cal = outcome.calibration
    fit_s = best(lambda: pc.analyse(tmp / "sperling-cal.h5", proto))
    p = proto.params
    rng = np.random.default_rng(5)
    down, up = pc.sperling_levels(p)
    steps = [stream(100.0), phase("condition")]
    for level in [*down, *up]:
        steps += [command("targets", *([round(level)] * 3)), acquire(2.0)]
    holds = []
    n_targets = 12 if quick else 40
    for k in range(n_targets):
        base = rng.uniform(0.0, p["c_max_counts"])
        spread = 15.0 if k % 2 else 0.0
        counts = np.clip(np.round(base + rng.uniform(-spread, spread, 3)), 0, p["c_max_counts"])
        steps += [phase("target", k=k), command("targets", *counts.tolist()), acquire(3.0),
                  phase("settled", k=k), acquire(1.0)]
    steps += [command("targets", 0, 0, 0), acquire(2.0), stop_stream()]
    data = record("sim://sperling-arm?seed=21&clock=virtual&unit=0", tmp / "sperling-fresh.h5",
                  steps)
    starts = [t for t, kind, info in data["events"]
              if kind == "phase" and info.get("name") == "settled"]
    holds = [(data["t"] >= t) & (data["t"] < t + 1.0) for t in starts]
    settled = np.any(holds, axis=0)
    conditioned = data["t"] >= min(t for t, kind, info in data["events"]
                                   if kind == "phase" and info.get("name") == "target")
    res = cal.apply(data)
    print("\n1. sperling-arm: calibration seed 11, fresh run seed 21 (same unit)")
    print(f"   protocol: {p['cycles']} cycles x {2 * p['steps'] + 1} steps, settle "
          f"{p['settle_s']:g} s, read {p['read_s']:g} s: {run_s:.1f} s wall "
          f"(virtual time); fit from the session {fit_s * 1000:.0f} ms")
    print(f"   {'sensor':9s} {'fit R2':>9s} {'fit RMSE':>10s} {'floor':>10s} "
          f"{'hold sd':>10s} {'settled':>10s} {'ratio':>6s} {'moving+settled':>15s} "
          f"{'in range':>8s}")
    ok = True
    floors, settled_rmses = [], []
    for s in cal.sensors:
        true = data[s.reference]
        est = res.lengths[s.sensor]
        inr = res.in_range[s.sensor]
        slope = np.abs(s.curve.polynomial.deriv()(np.clip(data[s.sensor], *s.curve.domain)))
        r = data[s.sensor]
        r_fixed = 2000.0
        dr_dadc = (r + r_fixed) ** 2 / (1023.0 * r_fixed)
        sigma_adc = np.sqrt(ADC_NOISE_LSB**2 + 1.0 / 12.0)
        sigma_l = sigma_adc * dr_dadc * slope
        use = settled & inr
        floor = float(np.sqrt(np.mean(sigma_l[use] ** 2)))
        spread = float(np.sqrt(np.mean([np.var(est[h & inr]) for h in holds
                                         if (h & inr).sum() > 10])))
        e_settled = float(np.sqrt(np.mean((est - true)[use] ** 2)))
        every = conditioned & inr
        e_all = float(np.sqrt(np.mean((est - true)[every] ** 2)))
        ratio = e_settled / floor
        ok &= ratio <= 1.5
        floors.append(floor)
        settled_rmses.append(e_settled)
        print(f"   {s.sensor:9s} {s.quality['r2']:9.6f} {mm(s.quality['residual_rmse_m']):>10s} "
              f"{mm(floor):>10s} {mm(spread):>10s} {mm(e_settled):>10s} {ratio:6.2f} "
              f"{mm(e_all):>15s} {inr[conditioned].mean() * 100:7.1f}%")
    print(f"   target settled RMSE <= 1.5 x floor: {'met' if ok else 'NOT met'} "
          f"(worst {max(e / f for e, f in zip(settled_rmses, floors, strict=True)):.2f} x)")
    decay = [r for r in outcome.report["cycles"] if r["sensor"] == "stretch1"]
    print("   resistance span per cycle, stretch1 (Fig. 6.1's decay): "
          + ", ".join(f"{r['r_span_ohm']:.0f} ohm" for r in decay))
    return ok


# --- 2. Electrolycra ------------------------------------------------------------------------------
def tensile_steps(rig, rng, kind: str):
    head = rig.actuators[0]
    v_max = head.parameter("max_speed_m_per_s")
    gauge = rig.geometry["gauge_length_m"]
    steps = [stream(100.0), acquire(2.0)]
    position = 0.0
    if kind == "cycles":
        targets = [0.5, 0.0] * 5
        speeds = [350 / 60000] * len(targets)
    else:
        targets = list(rng.uniform(0.0, 0.5, 40))
        speeds = list(rng.uniform(200, 500, 40) / 60000)
    for target, speed in zip(targets, speeds, strict=True):
        goal = target * gauge
        sign = 1.0 if goal > position else -1.0
        steps += [command("speeds", sign * speed / v_max), command("targets", round(goal * 1e6)),
                  acquire(abs(goal - position) / speed + 0.1)]
        position = goal
    return [*steps, stop_stream()]


def tensile(tmp: Path, quick: bool) -> tuple[bool, Path]:
    from softlab.formats.calibration import save_calibration

    over = {"cycles": 3, "speeds_m_per_s": [0.005, 0.008333]} if quick else {}
    path = tmp / "electrolycra.h5"
    proto, outcome = calibrate("sim://tensile?seed=1&clock=virtual", "electrolycra-load-unload",
                               tmp / "electrolycra-run.h5", over)
    cal = outcome.calibration
    save_calibration(cal, path, force=True)
    fit_s = best(lambda: pc.analyse(tmp / "electrolycra-run.h5", proto))
    m = outcome.report["material"]
    single = Curve.from_dict(cal.extras["material"]["single"])
    print("\n2. Electrolycra on the tensile tester: calibration seed 1, fresh runs seed 7")
    print(f"   load curve  (degree {cal.sensors[0].load.degree}): R2 {m['load']['r2']:.5f}; "
          f"unload (degree {cal.sensors[0].unload.degree}): R2 {m['unload']['r2']:.5f}; "
          f"one curve for all: R2 {m['single']['r2']:.4f}; fit {fit_s * 1000:.0f} ms")
    table1 = Curve.from_power(cal_rig_table1(cal), cal.sensors[0].load.domain)
    grid = np.linspace(*cal.sensors[0].load.domain, 200)
    print(f"   load curve vs Table I's over R/R0 {grid[0]:.3f}-{grid[-1]:.3f}: max |d strain| "
          f"{np.max(np.abs(cal.sensors[0].load(grid) - table1(grid))):.4f} "
          f"(the simulated material loads along Table I minus its 0.0093 offset at R0)")
    paper = dataclasses.replace(proto, params={**proto.params, "unload_degree": 1})
    linear, _ = pc.analyse(tmp / "electrolycra-run.h5", paper)
    rig = cal_rig(tmp / "electrolycra-run.h5")
    rng = np.random.default_rng(7)
    ok = True
    for kind in ("cycles", "random"):
        data = record("sim://tensile?seed=7&clock=virtual", tmp / f"tensile-{kind}.h5",
                      tensile_steps(rig, rng, kind))
        rows = []
        for label, c in (("load/unload", cal), ("Table I form (linear unload)", linear)):
            res = c.apply(data)
            rows.append((label, rms_all(res, data)))
        one = Calibration(rig=cal.rig, sensors=[dataclasses.replace(s, load=single, unload=None)
                                                for s in cal.sensors],
                          prefilter=cal.prefilter)
        e_one = rms_all(one.apply(data), data)
        ratio = e_one / rows[0][1]
        if kind == "cycles":
            ok &= ratio >= 2.0
        print(f"   {kind:7s}: one curve {mm(e_one)}; " + "; ".join(
            f"{label} {mm(e)} ({e_one / e:.2f}x better)" for label, e in rows))
    print(f"   target load/unload halves the one-curve RMSE on cycles: "
          f"{'met' if ok else 'NOT met'}")
    return ok, path


def rms_all(res, data) -> float:
    errs = []
    for s, ref in res.reference.items():
        ok = res.in_range[s]
        errs.append((res.lengths[s] - data[ref])[ok])
    e = np.concatenate(errs)
    return float(np.sqrt(np.mean(e**2)))


def cal_rig(path: Path):
    with SessionReader(path) as r:
        return r.rig()


def cal_rig_table1(cal) -> list[float]:
    return cal.extras["table1"]["load"]


# --- 3. I-Support ---------------------------------------------------------------------------------
def isupport(tmp: Path, quick: bool, material: Path) -> None:
    from softlab.formats.calibration import load_calibration

    single = Curve.from_dict(load_calibration(material).extras["material"]["single"])
    print("\n3. I-Support (seed 3): strips calibrated by transfer of the material curves (the "
          "tensile calibration of 2., or the rig's Table I) with R0 from a tare")
    print("   strip length RMSE over the pattern (all six strips; slack plain strips filled in "
          "from the taut ones); tip RMSE from cc on the six calibrated lengths, after the "
          "paper's output filter (50th-order FIR at 0.01) and, in [], without it")
    print(f"   {'experiment':10s} {'material':8s} {'strips':>9s} {'one curve':>10s} "
          f"{'RMSE x, y, z mm':>17s} {'[unfiltered]':>18s} {'RMSE x, y, z %':>17s}")
    for name, over in (("pattern1", {"repeats": 1 if quick else 3}),
                       ("pattern2", {"repeats": 1 if quick else 3}),
                       ("babbling", {"duration_s": 30.0 if quick else 300.0})):
        for source in ("tensile", "rig"):
            mat = str(material) if source == "tensile" else "rig"
            proto, outcome = calibrate("sim://isupport?seed=3&clock=virtual",
                                       f"isupport-{name}", tmp / f"isupport-{name}.h5",
                                       {**over, "material": mat})
            rec = pc.read_recording(tmp / f"isupport-{name}.h5")
            pattern = rec.phases("pattern")[0]
            mask = rec.window(pattern[0], pattern[1])
            cal = outcome.calibration
            strips = strip_rmse(cal, rec, mask)
            one = "—"
            if source == "tensile":
                one = mm(strip_rmse(single_curve(cal, single, rec.rig), rec, mask))
            rmse, raw, pct = table2(rec, cal, mask)
            print(f"   {name:10s} {source:8s} {mm(strips):>9s} {one:>10s} "
                  f"{', '.join(f'{v * 1000:4.1f}' for v in rmse):>17s} "
                  f"[{', '.join(f'{v * 1000:4.1f}' for v in raw)}]".ljust(18) + " "
                  f"{', '.join(f'{v:4.1f}' for v in pct):>17s}")
    print("   paper (Table II): pattern 1: 9.9, 6.7, 10.6 mm / 9.9, 6.9, 20.7 %; pattern 2: "
          "10.0, 11.4, 4.2 mm / 10.0, 11.7, 8.0 %; babbling: 8.6, 10.5, 5.6 mm / 8.6, 10.7, "
          "11.0 %")


def strip_rmse(cal, rec, mask) -> float:
    res = cal.apply(rec.columns)
    errs = [(res.lengths[s] - rec.columns[r])[mask & res.in_range[s]]
            for s, r in res.reference.items()]
    return float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))


def single_curve(cal, curve, rig):
    """The same strips calibrated with one curve for loading and unloading."""
    x_pre = float(curve.inverse(rig.geometry["prestretch_ratio"]))
    sensors = []
    for s in cal.sensors:
        tare = s.quality["tare_ohm"]
        r0 = tare / x_pre if s.sensor.startswith("pre") else tare
        sensors.append(dataclasses.replace(s, load=curve, unload=None, r0_ohm=r0))
    return dataclasses.replace(cal, sensors=sensors)


def table2(rec, cal, mask):
    """Tip RMSE per axis (filtered and not) and eq (2)'s normalized RMSE % from cc."""
    res = cal.apply(rec.columns)
    names = cal.sensor_names
    lengths = np.column_stack([res.lengths[n] for n in names])
    channels = [rec.rig.channel(n) for n in names]
    radius = np.array([c.radius_m for c in channels])
    angles = np.array([c.angle_rad for c in channels])
    kappa, phi, ell = cc.config_from_lengths(lengths, radius, angles)
    raw = cc.tip(kappa, phi, ell)
    # Step 3 of the paper's pipeline: a 50th-order low-pass at 0.01 of the estimate.
    tip = np.column_stack([zero_phase_lowpass(raw[:, i], 51, 0.01) for i in range(3)])
    true = np.column_stack([rec.columns[f"tip_{a}"] for a in "xyz"])
    rest = true[0]
    rmse = np.sqrt(np.mean((tip - true)[mask] ** 2, axis=0))
    rmse_raw = np.sqrt(np.mean((raw - true)[mask] ** 2, axis=0))
    disp = np.max(np.abs(true[mask] - rest), axis=0)
    return rmse, rmse_raw, 100 * rmse / disp


# --- 4. speed -------------------------------------------------------------------------------------
def best(function, repeats: int = 3) -> float:
    out = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        function()
        out = min(out, time.perf_counter() - t0)
    return out


def speed(tmp: Path) -> None:
    from softlab.formats.calibration import load_calibration

    print("\n4. speed (best of 3)")
    n = 1_000_000
    rng = np.random.default_rng(0)
    sper = load_calibration(tmp / "sperling-cal.h5")
    samples = {s: rng.uniform(*sper.sensor(s).curve.domain, n) for s in sper.sensor_names}
    t = best(lambda: sper.apply(samples))
    print(f"   poly apply, 3 sensors: {3 * n / t / 1e6:.1f} M readings/s")
    lu = load_calibration(tmp / "electrolycra.h5")
    x = 0.6 + 0.3 * np.sin(np.linspace(0, 400, n)) + rng.normal(0, 0.001, n)
    samples = {s: x * lu.sensor(s).r0_ohm for s in lu.sensor_names}
    t = best(lambda: lu.apply(samples))
    print(f"   load/unload apply (filter, branch detection), 2 sensors: "
          f"{2 * n / t / 1e6:.1f} M readings/s")
    xs = rng.uniform(2000, 4000, 200)
    from softlab.numerics.calibration import fit_curve

    t = best(lambda: fit_curve(xs, 1e-5 * xs, 3), repeats=20)
    print(f"   one 3rd-order fit (200 points): {t * 1e6:.0f} us")


def main(argv) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short protocols (smoke test)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        ok1 = sperling(tmp, args.quick)
        ok2, material = tensile(tmp, args.quick)
        isupport(tmp, args.quick, material)
        speed(tmp)
    print("\nall targets met" if ok1 and ok2 else "\nsome targets NOT met")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
