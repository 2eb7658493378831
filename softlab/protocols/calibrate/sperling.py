"""``sperling-cycles`` (Sperling 2018, Algorithm 2) and ``sperling-workspace``: the tendon arm's
stretch sensors stepped through cycles (every motor together, or groups of tendons), the
slack reads left out, a polynomial length(resistance) per sensor.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from softlab.errors import BadInput
from softlab.numerics.calibration import (
    Calibration,
    CalibrationError,
    SensorCalibration,
    channel_fingerprint,
    fit_curve,
    holdout_rmse,
    quality,
)
from softlab.protocols.calibrate.base import (
    Recording,
    _reference,
    _sensors,
    _tendons,
    tracker_reference_lengths,
)
from softlab.protocols.runner import (
    Msg,
    acquire,
    command,
    phase,
    stop_stream,
    stream,
)
from softlab.rigs import Rig


def sperling_levels(p: Mapping[str, Any]) -> tuple[list[float], list[float]]:
    """Counter levels of one cycle: down from c_max to 0, then back up to c_max."""
    down = [p["c_max_counts"] * (1 - k / p["steps"]) for k in range(p["steps"] + 1)]
    return down, down[::-1][1:]


def sperling_plan(p: Mapping[str, Any], rig: Rig) -> Iterator[Msg]:
    n = len(_tendons(rig))
    down, up = sperling_levels(p)
    yield phase("calibrate", protocol="sperling-cycles", cycles=p["cycles"], steps=p["steps"])
    yield stream(p["rate_hz"])
    for cycle in range(p["cycles"]):
        yield phase("cycle", cycle=cycle)
        for direction, levels in (("release", down), ("pull", up)):
            for step, level in enumerate(levels):
                counts = int(round(level))
                yield command("targets", *([counts] * n))
                yield acquire(p["settle_s"])
                yield phase("read", cycle=cycle, step=step, counter=counts, direction=direction)
                yield acquire(p["read_s"])
    if p["release_at_end"]:
        yield phase("release")
        yield command("targets", *([0] * n))
        yield acquire(p["settle_s"])
    yield stop_stream()


DEFAULT_GROUPS = ["1", "2", "3", "1+2", "2+3", "1+3"]


def parse_groups(groups: Sequence[str], tendons: int) -> list[list[int]]:
    """``["1", "2+3"]`` -> ``[[0], [1, 2]]`` (0-based), checked against the tendon count."""
    out = []
    for g in groups:
        try:
            members = [int(v) - 1 for v in str(g).split("+")]
        except ValueError:
            raise BadInput(f"groups: '{g}' is not tendon numbers joined by + (e.g. 1, 2+3)"
                           ) from None
        if not members or any(m < 0 or m >= tendons for m in members) or len(set(members)) != \
                len(members):
            raise BadInput(f"groups: '{g}' names tendons outside 1..{tendons} (or twice)")
        out.append(members)
    if not out:
        raise BadInput("groups: no tendon group to step")
    return out


def workspace_levels(p: Mapping[str, Any]) -> tuple[list[float], list[float]]:
    """Counter levels of one group: up from 0 to c_max, then back down to 0."""
    up = [p["c_max_counts"] * k / p["steps"] for k in range(p["steps"] + 1)]
    return up, up[::-1][1:]


def workspace_plan(p: Mapping[str, Any], rig, tendons: int) -> Iterator:
    groups = parse_groups(p.get("groups") or DEFAULT_GROUPS, tendons)
    up, down = workspace_levels(p)
    yield phase("calibrate", protocol="sperling-workspace", cycles=p["cycles"],
                steps=p["steps"], groups=list(p.get("groups") or DEFAULT_GROUPS))
    yield stream(p["rate_hz"])
    for cycle in range(p["cycles"]):
        yield phase("cycle", cycle=cycle)
        step = 0
        for members in groups:
            label = "+".join(str(m + 1) for m in members)
            for direction, levels in (("pull", up), ("release", down)):
                for level in levels:
                    counts = [0] * tendons
                    for m in members:
                        counts[m] = int(round(level))
                    yield command("targets", *counts)
                    yield acquire(p["settle_s"])
                    yield phase("read", cycle=cycle, step=step, counter=int(round(level)),
                                direction=direction, group=label)
                    yield acquire(p["read_s"])
                    step += 1
    if p["release_at_end"]:
        yield phase("release")
        yield command("targets", *([0] * tendons))
        yield acquire(p["settle_s"])
    yield stop_stream()


#: A sensor this close to its rest length may already be slack (the rig's value is assumed).
SLACK_MARGIN_M = 0.0005


def taut_reads(lengths, slack_length_m: float, rig) -> Any:
    """Which reads (reference lengths, m) a sensor was taut for: longer than ``slack_length_m``,
    or, when that is 0, than the rig's ``sensor_rest_length_m`` + 0.5 mm (all, without one).

    A slack sensor reads the same resistance at any length: its reads would bend the fit.
    """
    lengths = np.asarray(lengths, dtype=float)
    limit = float(slack_length_m)
    if limit <= 0:
        rest = rig.geometry.get("sensor_rest_length_m")
        if rest is None:
            return np.ones(lengths.shape, bool)
        limit = float(rest) + SLACK_MARGIN_M
    return lengths > limit


def analyse_sperling(rec: Recording, p: Mapping[str, Any]) -> tuple[Calibration, dict]:
    rig = rec.rig
    sensors = _sensors(rig, p)
    refs = _reference(rig, sensors, p, rec)
    if not p.get("reference"):  # the thesis's way: the EM tracker's tip through the kinematics
        refs.update(tracker_reference_lengths(rec, sensors))
    missing = [s for s, r in refs.items() if r is None]
    if missing:
        raise CalibrationError(f"sensor(s) {', '.join(missing)} have no reference length: "
                               "the session has no tracked tip (truth tip_x, tip_y, tip_z: "
                               "record with --tracker) and the protocol's 'reference' table "
                               "names none")
    reads = rec.phases("read")
    if not reads:
        raise CalibrationError("the recording has no 'read' phases: was it made by the "
                               "sperling-cycles protocol?")
    rows = []
    for start, _end, info in reads:
        mask = rec.window(start, start + p["read_s"])
        rows.append((info, mask))
    n_cycles = max(int(info.get("cycle", 0)) for info, _ in rows) + 1
    cycle = np.array([int(info.get("cycle", 0)) for info, _ in rows])
    direction = np.array([1 if info.get("direction") == "release" else -1 for info, _ in rows])
    used = cycle >= p["discard_cycles"]
    if not used.any():
        raise CalibrationError(f"all {n_cycles} cycles are discarded (discard_cycles = "
                               f"{p['discard_cycles']}): run more cycles")
    sens: list[SensorCalibration] = []
    points: dict[str, dict[str, np.ndarray]] = {}
    cycles_report = []
    warnings: list[str] = []
    all_used_windows = np.zeros(len(rec.t), dtype=bool)
    for (_info, mask), u in zip(rows, used, strict=True):
        if u:
            all_used_windows |= mask
    for s in sensors:
        r = rec.columns[s]
        ref = rec.columns[refs[s]]
        r_mean = np.array([np.nanmean(r[m]) if m.any() else np.nan for _, m in rows])
        r_std = np.array([np.nanstd(r[m]) if m.sum() > 1 else np.nan for _, m in rows])
        l_mean = np.array([np.nanmean(ref[m]) if m.any() else np.nan for _, m in rows])
        points[s] = {"resistance_ohm": r_mean, "length_m": l_mean, "cycle": cycle,
                     "direction": direction, "used": used.astype(np.int8)}
        for c in range(n_cycles):
            sel = (cycle == c) & np.isfinite(r_mean)
            if sel.any():
                cycles_report.append({"sensor": s, "cycle": c, "used": bool(c >= p[
                    "discard_cycles"]), "r_min_ohm": float(np.min(r_mean[sel])),
                    "r_max_ohm": float(np.max(r_mean[sel])),
                    "r_span_ohm": float(np.ptp(r_mean[sel]))})
        keep = used
        if p.get("slack_length_m") is not None:  # sperling-workspace: drop slack-sensor reads
            keep = used & taut_reads(l_mean, p["slack_length_m"], rig)
        x, y = r_mean[keep], l_mean[keep]
        ok = np.isfinite(x) & np.isfinite(y)
        noise = float(np.nanmedian(r_std[used])) if np.isfinite(r_std[used]).any() else 0.0
        span_l = float(np.ptp(y[ok])) if ok.any() else 0.0
        span_r = float(np.ptp(x[ok])) if ok.any() else 0.0
        if span_l < p["min_span_m"]:
            raise CalibrationError(f"sensor '{s}': its reference length spans only "
                                   f"{span_l * 1000:.2f} mm (less than min_span_m = "
                                   f"{p['min_span_m'] * 1000:g} mm): the arm did not move; "
                                   "raise c_max_counts")
        if span_r <= max(3.0 * noise / math.sqrt(max(1.0, p["read_s"] * p["rate_hz"])), 0.0):
            raise CalibrationError(f"sensor '{s}' never moved: its readings span "
                                   f"{span_r:.3g} ohm while its length spans "
                                   f"{span_l * 1000:.1f} mm: is it connected?")
        curve, q = fit_curve(x, y, p["degree"], what=f"sensor '{s}'")
        back = curve.monotonic_violation()
        if back > p["monotonic_tolerance_m"]:
            raise CalibrationError(f"sensor '{s}': the degree-{p['degree']} fit is not "
                                   f"monotonic over its range (it runs back "
                                   f"{back * 1000:.2f} mm): lower the degree or add steps")
        if back > 0:
            warnings.append(f"sensor '{s}': the fit runs back {back * 1e6:.1f} um near an end "
                            "of its range (within tolerance)")
        sample_q = quality(curve.clipped(r[all_used_windows]), ref[all_used_windows])
        heldout = holdout_rmse(x, y, cycle[keep], p["degree"])  # each cycle left out in turn
        lo_l, hi_l = curve.range_of_values()
        sens.append(SensorCalibration(
            sensor=s, kind="poly", reference=refs[s], curve=curve,
            range_tolerance=2.0 * noise,
            quality={**q.to_dict("_m"), "sample_rmse_m": sample_q.rmse,
                     "heldout_rmse_m": heldout, "noise_ohm": noise,
                     "monotonic_backrun_m": back},
            range={"resistance_ohm": list(curve.domain), "length_m": [lo_l, hi_l]}))
    first = {r["sensor"]: r["r_span_ohm"] for r in cycles_report if r["cycle"] == 0}
    for row in cycles_report:
        base = first.get(row["sensor"]) or math.nan
        row["span_ratio"] = row["r_span_ohm"] / base if base else math.nan
    cal = Calibration(rig=rig.name, sensors=sens,
                      channels={s: channel_fingerprint(rig, s) for s in sensors},
                      points=points, extras={"cycles": cycles_report})
    report = {"cycles": cycles_report, "warnings": warnings, "n_cycles": n_cycles,
              "points_used": int(used.sum())}
    return cal, report

