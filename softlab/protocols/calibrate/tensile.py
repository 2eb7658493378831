"""``electrolycra-load-unload`` (Maselli et al. sec. II.B, III.A, Table I): cyclic tensile ramps,
the zero-phase FIR, load and unload branches averaged over cycles, speeds and specimens, and the
branch fits of Table I.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from softlab.numerics.calibration import (
    Calibration,
    CalibrationError,
    Curve,
    SensorCalibration,
    channel_fingerprint,
    fit_curve,
    monotonic_span,
    quality,
    zero_phase_lowpass,
)
from softlab.protocols.calibrate.base import (
    Recording,
    _reference,
    _sensors,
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


def tensile_plan(p: Mapping[str, Any], rig: Rig) -> Iterator[Msg]:
    head = rig.actuators[0]
    v_max = float(head.parameter("max_speed_m_per_s"))
    count = float(head.parameter("count_length_m"))
    gauge = float(rig.geometry_value("gauge_length_m"))
    top = gauge * p["max_strain_ratio"]
    top_counts = int(round(top / count))
    yield phase("calibrate", protocol="electrolycra-load-unload")
    yield stream(p["rate_hz"])
    yield phase("rest")
    yield acquire(p["rest_s"])
    for speed in p["speeds_m_per_s"]:
        ramp_s = top / speed + 0.05
        for cycle in range(p["cycles"]):
            yield phase("ramp", speed_m_per_s=speed, cycle=cycle, direction="load")
            yield command("speeds", speed / v_max)
            yield command("targets", top_counts)
            yield acquire(ramp_s)
            yield phase("ramp", speed_m_per_s=speed, cycle=cycle, direction="unload")
            yield command("speeds", -speed / v_max)
            yield command("targets", 0)
            yield acquire(ramp_s)
    yield phase("end")
    yield stop_stream()


# --- tensile -------------------------------------------------------------------------------------
@dataclass
class BranchCurves:
    """Averaged branch data on a strain grid, and the fitted curves of strain(x)."""

    grid: np.ndarray
    load_x: np.ndarray
    unload_x: np.ndarray
    load: Curve
    unload: Curve
    load_quality: dict
    unload_quality: dict
    load_span: slice
    unload_span: slice


def analyse_tensile(rec: Recording, p: Mapping[str, Any]) -> tuple[Calibration, dict]:
    rig = rec.rig
    sensors = _sensors(rig, p)
    refs = _reference(rig, sensors, p, rec)
    gauge = float(rig.geometry_value("gauge_length_m"))
    source = p["length_source"]
    if source not in rec.columns:
        raise CalibrationError(f"length_source '{source}' is not a channel of the recording")
    travel = rec.columns[source]
    if rig.channel(source).kind == "length":
        travel = travel - gauge
    strain = travel / gauge
    rest = rec.phases("rest")
    ramps = rec.phases("ramp")
    if not rest or not ramps:
        raise CalibrationError("the recording has no 'rest' and 'ramp' phases: was it made by "
                               "the electrolycra-load-unload protocol?")
    rest_mask = rec.window(rest[0][0], rest[0][1])
    grid = np.linspace(0.0, p["max_strain_ratio"], p["grid_points_count"])
    speeds = sorted({float(info["speed_m_per_s"]) for _, _, info in ramps})
    per_sensor: dict[str, dict[str, np.ndarray]] = {}
    r0: dict[str, float] = {}
    noise: dict[str, float] = {}
    warnings: list[str] = []
    points: dict[str, dict[str, np.ndarray]] = {}
    for s in sensors:
        r = rec.columns[s]
        if not np.isfinite(r[rest_mask]).any():
            raise CalibrationError(f"sensor '{s}': no reading during the rest phase (R0)")
        r0[s] = float(np.nanmean(r[rest_mask]))
        x = zero_phase_lowpass(r / r0[s], p["filter_numtaps"], p["filter_cutoff_ratio"])
        noise[s] = float(np.nanstd(x[rest_mask]))
        curves = {"load": [], "unload": []}
        for start, end, info in ramps:
            if int(info["cycle"]) < p["discard_cycles"]:
                continue
            m = rec.window(start, end)
            e, xs = strain[m], x[m]
            ok = np.isfinite(e) & np.isfinite(xs)
            e, xs = e[ok], xs[ok]
            if len(e) < 3 or np.ptp(e) < 0.5 * p["max_strain_ratio"]:
                continue
            order = np.argsort(e, kind="stable")
            e, xs = e[order], xs[order]
            e, first = np.unique(e, return_index=True)
            xs = np.add.reduceat(xs, first) / np.diff(np.r_[first, len(order)])
            inside = (grid >= e[0]) & (grid <= e[-1])
            row = np.full(len(grid), np.nan)
            row[inside] = np.interp(grid[inside], e, xs)
            curves[info["direction"]].append((float(info["speed_m_per_s"]), row))
        if not curves["load"] or not curves["unload"]:
            raise CalibrationError(f"sensor '{s}': no complete load and unload ramps after "
                                   "the discarded cycles")
        per_sensor[s] = {}
        for branch, rows in curves.items():
            by_speed = [np.nanmean(np.array([row for v, row in rows if v == speed]), axis=0)
                        for speed in speeds if any(v == speed for v, _ in rows)]
            per_sensor[s][branch] = np.nanmean(np.array(by_speed), axis=0)
        xr = x[np.isfinite(x)]
        if np.ptp(xr) < 10 * max(noise[s], 1e-6):
            raise CalibrationError(f"sensor '{s}' never moved: R/R0 spans only "
                                   f"{np.ptp(xr):.3g}: is the specimen connected?")
        points[s] = {"strain": grid, "load_x_ratio": per_sensor[s]["load"],
                     "unload_x_ratio": per_sensor[s]["unload"]}
    load_x = np.nanmean(np.array([per_sensor[s]["load"] for s in sensors]), axis=0)
    unload_x = np.nanmean(np.array([per_sensor[s]["unload"] for s in sensors]), axis=0)
    curves = fit_branches(grid, load_x, unload_x, p)
    single, single_q = _fit_single(grid, load_x, unload_x, p["load_degree"])
    for name, curve in (("load", curves.load), ("unload", curves.unload)):
        back = curve.monotonic_violation()
        if back > p["monotonic_tolerance_ratio"]:
            raise CalibrationError(f"the {name} curve is not monotonic over its range (it runs "
                                   f"back {back:.4f} in strain): lower its degree")
        if back > 0:
            warnings.append(f"the {name} curve runs back {back:.2e} in strain near an end of "
                            "its range (within tolerance)")
    if curves.unload.degree == 1 and curves.unload_quality["r2"] < 0.98:
        warnings.append(f"the linear unload curve fits poorly (R² "
                        f"{curves.unload_quality['r2']:.3f}): the unload branch is curved here; "
                        "try --set unload_degree=0 (auto) or 4")
    elif curves.unload.degree != 1:
        warnings.append(f"the unload curve needed degree {curves.unload.degree} (R² "
                        f"{curves.unload_quality['r2']:.4f}); Table I's linear form reaches "
                        f"only R² {_linear_r2(curves):.3f} on these data")
    sens = []
    dead = float(p["dead_band_ratio"])
    measured = max(noise.values()) if noise else 0.0
    if dead < 4 * measured:
        warnings.append(f"the dead band {dead:g} is under 4x the filtered noise of R/R0 "
                        f"({measured:.2g}): reversals may flicker; raise dead_band_ratio")
    for s in sensors:
        q = {"r2": curves.load_quality["r2"], "residual_rmse_m":
             _combined_rmse(curves) * gauge,
             "load_r2": curves.load_quality["r2"], "unload_r2": curves.unload_quality["r2"],
             "load_residual_rmse_ratio": curves.load_quality["residual_rmse"],
             "unload_residual_rmse_ratio": curves.unload_quality["residual_rmse"],
             "single_curve_r2": single_q.r2, "noise_ratio": noise[s]}
        lo_x = min(curves.load.domain[0], curves.unload.domain[0])
        hi_x = max(curves.load.domain[1], curves.unload.domain[1])
        lo_e, hi_e = curves.load.range_of_values()
        sens.append(SensorCalibration(
            sensor=s, kind="load-unload", reference=refs[s], load=curves.load,
            unload=curves.unload, r0_ohm=r0[s], rest_length_m=gauge, dead_band_ratio=dead,
            range_tolerance=max(dead, 3 * noise[s]), quality=q,
            range={"resistance_ohm": [lo_x * r0[s], hi_x * r0[s]],
                   "length_m": [gauge * (1 + lo_e), gauge * (1 + hi_e)]}))
    table1 = _table1(rig)
    extras = {"material": {"load": curves.load.to_dict(), "unload": curves.unload.to_dict(),
                           "single": single.to_dict(), "single_quality": single_q.to_dict(),
                           "grid_strain": grid.tolist(), "load_x_ratio": load_x.tolist(),
                           "unload_x_ratio": unload_x.tolist(),
                           "load_span": [curves.load_span.start, curves.load_span.stop],
                           "unload_span": [curves.unload_span.start, curves.unload_span.stop]},
              "r0_ohm": r0, "speeds_m_per_s": speeds}
    if table1:
        extras["table1"] = table1
    cal = Calibration(rig=rig.name, sensors=sens,
                      channels={s: channel_fingerprint(rig, s) for s in sensors},
                      points=points, extras=extras,
                      prefilter={"numtaps": p["filter_numtaps"],
                                 "cutoff": p["filter_cutoff_ratio"]})
    used = np.zeros(len(rec.t), dtype=bool)
    for start, end, info in ramps:
        if int(info["cycle"]) >= p["discard_cycles"]:
            used |= rec.window(start, end)
    applied = cal.apply(rec.columns)
    for sc in sens:
        if sc.reference is not None:
            ok = used & applied.in_range[sc.sensor]
            sc.quality["sample_rmse_m"] = quality(applied.lengths[sc.sensor][ok],
                                                  rec.columns[sc.reference][ok]).rmse
    report = {"warnings": warnings, "material": {
        "load": {"coefficients": curves.load.power_coefficients(), **curves.load_quality,
                 "range_x_ratio": list(curves.load.domain)},
        "unload": {"coefficients": curves.unload.power_coefficients(), **curves.unload_quality,
                   "range_x_ratio": list(curves.unload.domain)},
        "single": {"coefficients": single.power_coefficients(), **single_q.to_dict()},
        "table1": table1}, "r0_ohm": r0, "speeds_m_per_s": speeds}
    return cal, report


def fit_branches(grid, load_x, unload_x, p: Mapping[str, Any]) -> BranchCurves:
    """Fit strain(x) to the averaged branches, each over its monotonic stretch (Table I form).

    ``unload_degree = 0`` takes the lowest degree from 1 to 4 whose fit reaches
    ``unload_min_r2`` and is monotonic (the highest tried otherwise).
    """
    curves = {}
    for name, xs, degree in (("load", load_x, p["load_degree"]),
                             ("unload", unload_x, p["unload_degree"])):
        ok = np.isfinite(xs)
        g = grid[ok]
        v = xs[ok]
        span = monotonic_span(g, v, p["min_slope_ratio"])
        trial = [degree] if degree else [1, 2, 3, 4]
        if span.stop - span.start < trial[0] + 2:
            raise CalibrationError(f"the averaged {name} curve is monotonic over only "
                                   f"{span.stop - span.start} grid points: too noisy, or the "
                                   "specimens did not respond")
        idx = np.flatnonzero(ok)[span]
        for d in trial:
            curve, q = fit_curve(xs[idx], grid[idx], d, what=f"the {name} curve")
            if len(trial) == 1 or (q.r2 >= p.get("unload_min_r2", 0.99)
                                   and curve.monotonic_violation()
                                   <= p["monotonic_tolerance_ratio"]):
                break
        curves[name] = (curve, {**q.to_dict(), "degree": curve.degree},
                        slice(int(idx[0]), int(idx[-1]) + 1))
    return BranchCurves(grid, load_x, unload_x, curves["load"][0], curves["unload"][0],
                        curves["load"][1], curves["unload"][1], curves["load"][2],
                        curves["unload"][2])


def _linear_r2(curves: BranchCurves) -> float:
    span = curves.unload_span
    x, e = curves.unload_x[span], curves.grid[span]
    ok = np.isfinite(x)
    return fit_curve(x[ok], e[ok], 1)[1].r2


def _fit_single(grid, load_x, unload_x, degree):
    """One curve fitted to both branches (the comparison the load/unload pair must beat)."""
    x = np.concatenate([load_x, unload_x])
    e = np.concatenate([grid, grid])
    ok = np.isfinite(x)
    return fit_curve(x[ok], e[ok], degree, what="the single curve")


def _combined_rmse(curves: BranchCurves) -> float:
    a = curves.load_quality["residual_rmse"]
    b = curves.unload_quality["residual_rmse"]
    na = curves.load_quality["points"]
    nb = curves.unload_quality["points"]
    return float(math.sqrt((a * a * na + b * b * nb) / max(na + nb, 1)))


def _table1(rig: Rig) -> dict[str, Any] | None:
    g = rig.geometry
    if "load_curve_coefficients_ratio" not in g:
        return None
    return {"load": list(g["load_curve_coefficients_ratio"]),
            "unload": list(g.get("unload_curve_coefficients_ratio", ()))}

