"""Why the paper's LVPCC errs at the joint's base: a sensitivity study on the lvpcc-joint twin.

Sorensen & Killpack's Fig. 7 has LVPCC at 2.43 mm at marker 0 (the proximal marker) where CC is
at 1.05 mm; the twin (with every sourced error in it) has LVPCC about 1.0 mm there. Near the base
the two estimates share the origin and the base heading (0) and differ only in their curvature:
CC's ``kappa = alpha / h``, LVPCC's first arc ``k1 = psi(s_lo) / s_lo`` with ``s_lo = (1 - P2) h``
(62.5 mm on this rig; M2's inner end, the heading there from M2 and the IMU). A marker at
``s = 25 mm`` sees a heading error ``d_psi`` at ``s_lo`` as ``d_psi s^2 / (2 s_lo) = 5 mm d_psi``
on LVPCC, and a tip-angle error ``d_alpha`` as ``d_alpha s^2 / (2 h) = 1.25 mm d_alpha`` on CC.

Each candidate effect is injected here only (monkeypatching the twin's ``LVPCCJoint`` or the
``lvpcc`` model for the run; nothing is committed to the twin) at a few sizes; each size is a
full recording of ``protocols/lvpcc-56.toml`` on ``sim://lvpcc-joint?clock=virtual&seed=56``
(the benchmark's own device) scored as ``benchmarks/papers/seed000.py`` scores Fig. 7 (each
configuration's window-averaged estimate; point to point, and the marker's distance to the
estimated centre line). The size that brings LVPCC at marker 0 to 2.43 mm is interpolated
(linearly, between the two scanned sizes around it) and the other rows are shown at the scanned
size nearest it. Run: ``python benchmarks/papers/sensitivity_seed000.py`` (about 40 recordings:
15-25 min on a loaded machine); ``--quick`` scans one size per effect, ``--only TEXT``
(repeatable) only the effects whose description contains TEXT.

``rows()`` returns no figure: this module is a diagnosis, not a row of ``bench_papers``.
"""

from __future__ import annotations

import contextlib
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import seed000  # noqa: E402  (the benchmark's device and protocol)

MM = 1e3
TARGET_M0 = 2.43      # Fig. 7 LVPCC at marker 0, mm
PAPER = {"lvpcc_m0": 2.43, "cc_m0": 1.05, "cc_m9": 33.69, "cc_mean": 17.05, "cc_median": 12.81,
         "lvpcc_m9": 2.6, "lvpcc_median": 2.28, "lvpcc_sec6": 2.35}
BAND = seed000.BAND


# --- one run ------------------------------------------------------------------------------------

def record(path: Path) -> None:
    from softlab.device import open_device
    from softlab.protocols import configurations as conf

    with open_device(seed000.DEVICE) as dev:
        result = conf.run(dev, conf.load_spec(seed000.PROTOCOL), path, force=True, wire=False)
    if result.exit_status != "ok":
        raise RuntimeError(f"recording lvpcc-56 failed: {result.reason}")


def score(path: Path) -> dict[str, float]:
    """The rows the diagnosis watches, in mm (window-averaged, as Fig. 7's rows)."""
    from softlab.protocols.estimate import configuration_errors

    curves = configuration_errors(path, models=("cc", "lvpcc"))
    m = {c.model: c for c in curves.models}
    cc, lv = m["cc"], m["lvpcc"]
    return {
        "lvpcc_m0": lv.point[:, 0].mean() * MM, "lvpcc_m0_line": lv.curve[:, 0].mean() * MM,
        "cc_m0": cc.point[:, 0].mean() * MM, "cc_m0_line": cc.curve[:, 0].mean() * MM,
        "cc_m9": cc.point[:, -1].mean() * MM,
        "cc_mean": np.nanmean(cc.point) * MM, "cc_median": np.nanmedian(cc.point) * MM,
        "lvpcc_m9": lv.point[:, -1].mean() * MM,
        "lvpcc_median": np.nanmedian(lv.point) * MM,
        "lvpcc_sec6": np.nanmean(np.nanmedian(lv.curve, axis=1)) * MM,
    }


def run(effect=None, size=None, recording: Path | None = None) -> dict[str, float]:
    """Record (unless ``recording`` is given: an estimator-side effect) and score, with
    ``effect(size)`` (a context manager) in force."""
    with tempfile.TemporaryDirectory() as tmp:
        path = recording or Path(tmp) / "lvpcc-56.h5"
        with effect(size) if effect else contextlib.nullcontext():
            if recording is None:
                record(path)
            return score(path)


# --- the twin's side: patches of LVPCCJoint for one run -----------------------------------------

@contextlib.contextmanager
def _patched(cls, name, new):
    old = getattr(cls, name)
    setattr(cls, name, new(old))
    try:
        yield
    finally:
        setattr(cls, name, old)


def _columns(plant):
    """(psi1, psi2, alpha) columns and each marker's (x column, y column) of shape_values."""
    xs, ys = {}, {}
    for j, (_, position, is_y) in enumerate(plant.truth_points):
        (ys if is_y else xs)[position] = 3 + j
    order = sorted(xs)
    return order, [xs[p] for p in order], [ys[p] for p in order]


def transform(markers=None, sensors=None):
    """A context manager patching shape_values: ``markers(plant, values, xc, yc, s)`` moves the
    tracked markers in place, ``sensors(plant, values)`` the (psi1, psi2, alpha) columns."""
    from softlab.device.sim.lvpcc_joint import LVPCCJoint

    def wrap(old):
        def shape_values(self, efforts):
            values = old(self, efforts).copy()
            s, xc, yc = _columns(self)
            if sensors is not None:
                sensors(self, values)
            if markers is not None:
                markers(self, values, np.array(xc), np.array(yc), np.array(s))
            return values
        return shape_values

    return _patched(LVPCCJoint, "shape_values", wrap)


def _rotate(values, xc, yc, angle):
    x, y = values[:, xc].copy(), values[:, yc].copy()
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    values[:, xc], values[:, yc] = c * x - s * y, s * x + c * y


def frame_rotation(deg):
    """The mocap frame (or the clamp) turned by a constant angle in the bending plane: every
    marker rotated about the base; the IMU (a change from the straight joint) unaffected."""
    a = np.radians(deg)
    return transform(markers=lambda p, v, xc, yc, s: _rotate(v, xc, yc, np.full(len(v), a)))


def compliant_clamp(ratio):
    """A compliant clamp: the base turns by ``beta = ratio * alpha`` with the bend (its moment
    grows with the load). The body (strings) bends as before; the tip IMU reads alpha + beta;
    the markers turn by beta about the base."""
    def sensors(p, v):
        beta = ratio * v[:, 2]
        v[:, 1] += beta          # M2's extension uses alpha - psi2: unchanged
        v[:, 2] += beta          # the IMU reads the lab's change of orientation
    def markers(p, v, xc, yc, s):
        # alpha here is already alpha + beta: beta = ratio / (1 + ratio) of it
        _rotate(v, xc, yc, v[:, 2] * ratio / (1.0 + ratio))
    return transform(markers=markers, sensors=sensors)


def frame_offset(mm, axis):
    """The mocap frame's origin off the joint's base by ``mm`` along x (0) or y (1)."""
    def markers(p, v, xc, yc, s):
        v[:, xc if axis == 0 else yc] += mm / MM
    return transform(markers=markers)


def marker0_offset(mm, axis):
    """Marker 0 alone off its place by ``mm`` along the joint (x, 0) or across it (y, 1); the
    same sign in every configuration (the worst case of a hand placement)."""
    def markers(p, v, xc, yc, s):
        v[:, (xc if axis == 0 else yc)[0]] += mm / MM
    return transform(markers=markers)


def imu_bias(deg):
    """The tip angle read off by a constant ``deg``."""
    def sensors(p, v):
        v[:, 1] += np.radians(deg)
        v[:, 2] += np.radians(deg)
    return transform(sensors=sensors)


def imu_scale(percent):
    """The tip angle read as ``(1 + k) alpha`` (an angle integrated by a gyro, or a tilt with a
    scale error)."""
    def sensors(p, v):
        d = percent / 100.0 * v[:, 2]
        v[:, 1] += d
        v[:, 2] += d
    return transform(sensors=sensors)


def plant_geometry(end1_mm=0.0, end2_mm=0.0, radius_percent=0.0):
    """The unit's string anchors (P1 h, P2 h's inner ends) or offset r off the rig's nominal
    values that LVPCC reads (the twin's ``unit_*`` errors, larger)."""
    from softlab.device.sim.lvpcc_joint import LVPCCJoint

    def wrap(old):
        def __init__(self, rig, rng, noise=1.0, unit=0):
            old(self, rig, rng, noise, unit)
            self.end1 += end1_mm / MM
            self.end2 += end2_mm / MM
            self.offset *= 1.0 + radius_percent / 100.0
            self.place_strings()
            self._cache.clear()
        return __init__

    return _patched(LVPCCJoint, "__init__", wrap)


# --- the estimator's side: the paper's printed equations (1)-(3) --------------------------------

def paper_equations(M1, M2, alpha, h, r, P1, P2):
    """Pt (fraction of h), alpha1, alpha2 by the paper's eqs (1)-(3) as printed, unclipped."""
    from softlab.models import lvpcc

    return lvpcc.paper_equations(M1, M2, alpha, h, r, P1, P2)


def check_paper_equations() -> dict[str, float]:
    """On exact two-arc data (transition inside the overlap): the largest error of each reading
    of the paper's P2 (rad for the angles, m for Pt)."""
    from softlab.models import lvpcc

    rng = np.random.default_rng(0)
    h, r, P1, P2 = 0.25, 0.1, 0.75, 0.75
    n = 200
    Pt = rng.uniform((1 - P2) * h + 0.01, P1 * h - 0.01, n)
    a1, a2 = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
    M1, M2, _ = lvpcc.sensor_lengths(Pt, a1, a2, h, r, P1, P2)
    out = {}
    for name, p2 in (("P2 as the sentence (M2's straight fraction)", P2),
                     ("P2 as M2's attachment from the base (1 - P2)", 1 - P2)):
        pt, b1, b2 = paper_equations(M1, M2, a1 + a2, h, r, P1, p2)
        out[name] = float(max(np.abs(pt * h - Pt).max(), np.abs(b1 - a1).max(),
                              np.abs(b2 - a2).max()))
    return out


def estimator(variant):
    """Patch ``softlab.models.lvpcc.estimate`` for one scoring of the baseline recording:
    ``unclipped``: softlab's factored form without the clip to the overlap; ``paper``: eqs
    (1)-(3) as printed with P2 as its sentence defines it; ``paper-1-P2``: the same with P2 read
    from the base. Pt outside [0, h] is drawn at the nearer end (the backbone's domain)."""
    from softlab.models import lvpcc

    def wrap(old):
        def estimate(M1, M2, alpha, h, r, P1, P2, **kw):
            if variant == "unclipped":
                s_lo, s_hi = (1 - P2) * h, P1 * h
                k1 = (alpha - (P2 * h - M2) / r) / s_lo
                psi_hi = (s_hi - M1) / r
                k2 = (alpha - psi_hi) / (h - s_hi)
                with np.errstate(divide="ignore", invalid="ignore"):
                    pt = s_lo + (psi_hi - k1 * s_lo - k2 * (s_hi - s_lo)) / (k1 - k2)
                a1 = k1 * pt
                a2 = alpha - a1
            else:
                p2 = P2 if variant == "paper" else 1 - P2
                frac, a1, a2 = paper_equations(M1, M2, alpha, h, r, P1, p2)
                pt = frac * h
            bad = ~(np.isfinite(pt) & np.isfinite(a1) & np.isfinite(a2))
            pt = np.clip(np.where(bad, 0.5 * h, pt), 0.0, h)
            a1 = np.where(bad, alpha * 0.5, a1)
            a2 = np.where(bad, alpha * 0.5, a2)
            flags = np.where(bad, lvpcc.INVALID, 0).astype(np.int64)
            return lvpcc.LVPCCEstimate(pt, a1, a2, flags)
        return estimate

    return _patched(lvpcc, "estimate", wrap)


# --- the study ----------------------------------------------------------------------------------

#: (effect, unit, sizes scanned, factory(size) -> context manager, side, plausible size and source)
EFFECTS = [
    ("mocap frame / clamp turned in the plane (constant)", "deg", (2.0, 5.0, 10.0),
     frame_rotation, "twin",
     "the paper defines no mocap frame; a clamp squared by eye: ~1 deg"),
    ("compliant clamp: base turns with the bend, beta = c alpha", "c", (0.05, 0.1, 0.2),
     compliant_clamp, "twin",
     "the paper names no clamp compliance (sec. IV-V); not described"),
    ("mocap origin off the base, across (y)", "mm", (1.0, 2.0, 4.0),
     lambda v: frame_offset(v, 1), "twin",
     "the paper defines no origin; within a marker's size (a few mm) if set from a base marker"),
    ("mocap origin off the base, along (x)", "mm", (2.0, 5.0, 10.0),
     lambda v: frame_offset(v, 0), "twin", "as above"),
    ("marker 0 off its place, across (y), same sign", "mm", (1.0, 2.0, 4.0),
     lambda v: marker0_offset(v, 1), "twin",
     "a dot stuck by hand: ~1 mm (sec. VI: markers may shift)"),
    ("marker 0 off its place, along (x), same sign", "mm", (2.0, 4.0, 8.0),
     lambda v: marker0_offset(v, 0), "twin", "as above"),
    ("tip IMU bias (constant)", "deg", (3.0, 10.0, 20.0, 40.0), imu_bias, "twin",
     "the twin has 0.17 deg rms + 1.5 deg tilt error (BNO080 class); the ZED Mini's not stated"),
    ("tip IMU scale error", "%", (5.0, 10.0, 20.0), imu_scale, "twin",
     "an accelerometer tilt: < 1 %; a gyro-integrated angle drifts, not a scale"),
    ("M2's inner anchor (1 - P2) h off (plant only)", "mm", (5.0, 10.0, 20.0),
     lambda v: plant_geometry(end2_mm=v), "twin",
     "the twin has +-1 mm (assumed); a string's anchor is a screw, measurable to ~1 mm"),
    ("M1's inner anchor P1 h off (plant only)", "mm", (5.0, 10.0, 20.0),
     lambda v: plant_geometry(end1_mm=v), "twin", "as above"),
    ("strings' offset r off the rig's (plant only)", "%", (5.0, 10.0, 20.0),
     lambda v: plant_geometry(radius_percent=v), "twin",
     "the twin has +-2 % (assumed); the paper gives no r"),
    ("strings' offset r off the rig's, smaller (plant only)", "%", (-5.0, -10.0, -20.0),
     lambda v: plant_geometry(radius_percent=v), "twin", "as above"),
]

ESTIMATORS = [
    ("unclipped", "softlab's LVPCC without the clip of Pt to the overlap (the paper describes "
     "no clip)"),
    ("paper", "the paper's printed eqs (1)-(3), P2 as its sentence defines it"),
    ("paper-1-P2", "the paper's printed eqs (1)-(3), P2 read from the base"),
]

COLUMNS = ("lvpcc_m0", "lvpcc_m0_line", "cc_m0", "cc_m0_line", "cc_m9", "cc_mean", "cc_median",
           "lvpcc_m9", "lvpcc_median", "lvpcc_sec6")
BANDED = ("cc_m0", "cc_m9", "cc_mean", "cc_median", "lvpcc_m9", "lvpcc_median", "lvpcc_sec6")


def _needed(sizes, values, target=TARGET_M0):
    """The size where the marker-0 LVPCC crosses ``target`` (linear between scanned sizes), or
    None when no scanned size reaches it."""
    for (s0, v0), (s1, v1) in zip(zip(sizes, values, strict=True),
                                  zip(sizes[1:], values[1:], strict=True), strict=False):
        if (v0 - target) * (v1 - target) <= 0 and v1 != v0:
            return s0 + (target - v0) * (s1 - s0) / (v1 - v0)
    return None


def _moves(base, row):
    out = []
    for k in BANDED:
        lo, hi = PAPER[k] * (1 - BAND), PAPER[k] * (1 + BAND)
        was, now = lo <= base[k] <= hi, lo <= row[k] <= hi
        if abs(row[k] - base[k]) > 0.1 * max(base[k], 0.5):
            out.append(f"{k} {base[k]:.3g}->{row[k]:.3g}{'' if now else ' OUT'}"
                       f"{' (was out)' if not was else ''}")
    return "; ".join(out) or "none beyond 10 %"


def main(argv: list[str]) -> int:
    quick = "--quick" in argv
    only = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == "--only"] or None
    print("paper's eqs (1)-(3) on exact two-arc data, largest error:")
    for name, err in check_paper_equations().items():
        print(f"  {name}: {err:.3g}")
    with tempfile.TemporaryDirectory() as tmp:
        baseline_file = Path(tmp) / "baseline.h5"
        record(baseline_file)
        base = score(baseline_file)
        print("\nbaseline (the twin as committed): "
              + ", ".join(f"{k} {base[k]:.3g}" for k in COLUMNS) + " mm")
        print("paper: " + ", ".join(f"{k} {v:.3g}" for k, v in PAPER.items()) + " mm")
        table = []
        for name, unit, sizes, factory, _, plausible in EFFECTS:
            if only is not None and not any(o in name for o in only):
                continue
            sizes = sizes[1:2] if quick else sizes
            results = [run(factory, s) for s in sizes]
            m0 = [base["lvpcc_m0"], *(r["lvpcc_m0"] for r in results)]
            need = _needed([0.0, *sizes], m0)
            pick = results[int(np.argmin([abs(r["lvpcc_m0"] - TARGET_M0) for r in results]))]
            scan = ", ".join(f"{s:g}: {r['lvpcc_m0']:.2f}/{r['cc_m0']:.2f}"
                             for s, r in zip(sizes, results, strict=True))
            table.append((name, f"{need:.3g} {unit}" if need is not None
                          else f"> {sizes[-1]:g} {unit} (not reached)", scan,
                          _moves(base, pick), plausible))
            print(f"  done: {name}: {scan}", flush=True)
        for variant, what in ESTIMATORS:
            if only is not None and not any(o in what for o in only):
                continue
            r = run(lambda _, v=variant: estimator(v), recording=baseline_file)
            table.append((what, "as printed", f"{r['lvpcc_m0']:.2f}/{r['cc_m0']:.2f}",
                          _moves(base, r), "the paper's own method"))
            print(f"  done: {variant}: {r['lvpcc_m0']:.2f}", flush=True)
        table.append(("the metric: marker to the estimated centre line (the paper's, Fig. 6) "
                      "instead of point to point", "as defined",
                      f"{base['lvpcc_m0_line']:.2f}/{base['cc_m0_line']:.2f}",
                      "every row: along-track error dropped", "the paper's own metric"))
    head = ("effect", "size for LVPCC m0 = 2.43 mm",
            "scan: size: LVPCC m0 / CC m0 (mm, point to point)",
            "rows moved at the scanned size nearest (10 %+, OUT = out of band)",
            "plausible size (source)")
    widths = [max(len(str(row[i])) for row in [head, *table]) for i in range(len(head))]
    fmt = " | ".join(f"{{:{w}}}" for w in widths)
    print()
    print(fmt.format(*head))
    print("-+-".join("-" * w for w in widths))
    for row in table:
        print(fmt.format(*row))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
