"""``isupport-pattern1``, ``isupport-pattern2``, ``isupport-babbling`` (Maselli et al. sec. II.C):
the tare and the activation patterns of the I-Support module, the strips' calibration transferred
from the material curves, and the per-session errors of Tables II-III.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from softlab.errors import BadInput
from softlab.formats.calibration import load_calibration
from softlab.numerics import metrics
from softlab.numerics.calibration import (
    Calibration,
    CalibrationError,
    Curve,
    SensorCalibration,
    channel_fingerprint,
    quality,
)
from softlab.numerics.isupport import OUTPUT_FILTER_HZ, filter_estimate, sample_rate
from softlab.params.calibrate import ISUPPORT_PARAMS
from softlab.protocols.calibrate.base import Recording, _sensors
from softlab.protocols.runner import (
    Msg,
    acquire,
    command,
    phase,
    stop_stream,
    stream,
)
from softlab.protocols.session import phase_windows
from softlab.rigs import Rig


def isupport_schedule(name: str, p: Mapping[str, Any]) -> list[tuple[list[float], float]]:
    """(pressures Pa, hold s) steps of an I-Support pattern, after the tare."""
    pmax = p["max_pressure_pa"]
    levels, holds = p["levels_ratio"], p["holds_s"]
    if len(levels) != len(holds):
        raise BadInput(f"levels_ratio has {len(levels)} steps but holds_s {len(holds)}")
    if name == "isupport-babbling":
        rng = np.random.default_rng([p["command_seed"], 0xBAB])
        period = 1.0 / p["command_rate_hz"]
        count = max(1, int(round(p["duration_s"] * p["command_rate_hz"])))
        commands = np.round(rng.uniform(0.0, pmax, (count, 3)))
        return [(row.tolist(), period) for row in commands]
    groups = ([[0], [1], [2], [0, 1, 2]] if name == "isupport-pattern1"
              else [[0, 1], [1, 2], [0, 2]])
    steps = []
    for _ in range(p["repeats"]):
        for group in groups:
            for level, hold in zip(levels, holds, strict=True):
                pressures = [0.0] * 3
                for i in group:
                    pressures[i] = round(level * pmax)
                steps.append((pressures, hold))
            if p["rest_s"] > 0:
                steps.append(([0.0, 0.0, 0.0], p["rest_s"]))
    return steps


def isupport_plan(name: str, p: Mapping[str, Any], rig: Rig) -> Iterator[Msg]:
    yield phase("calibrate", protocol=name)
    yield stream(p["rate_hz"])
    yield command("targets", 0, 0, 0)
    yield phase("tare")
    yield acquire(p["tare_s"])
    yield phase("pattern", pattern=name)
    for pressures, hold in isupport_schedule(name, p):
        yield command("targets", *pressures)
        yield acquire(hold)
    yield phase("end")
    yield command("targets", 0, 0, 0)
    yield acquire(0.5)
    yield stop_stream()


# --- I-Support ---------------------------------------------------------------------------------
#: Why there is no default strip material: Table I's curves ('rig') give 10-16 mm strip errors on
#: the simulated module (negative R^2 on the prestretched strips), a tensile calibration 1-2 mm.
MATERIAL_FIRST = ("the strips need the Electrolycra material curves: calibrate the material "
                  "first (softlab calibrate -d sim://tensile -p electrolycra-load-unload -o "
                  "material.h5) and pass --material material.h5; --material rig uses the rig's "
                  "Table I curves instead (about 10x larger strip errors)")


def _material_curves(material: str, rig: Rig) -> tuple[Curve, Curve | None, str]:
    """(load, unload, description) of strain(R/R0) from the rig's Table I or a calibration."""
    if not material:
        raise BadInput(MATERIAL_FIRST)
    if material == "rig":
        g = rig.geometry
        if "load_curve_coefficients_ratio" not in g:
            raise BadInput(f"rig '{rig.name}' has no Table I curves "
                           "(load_curve_coefficients_ratio): give a material calibration")
        max_strain = float(g.get("max_strain_ratio", 0.5))
        raw = Curve.from_power(g["load_curve_coefficients_ratio"], (0.0, 1.0))
        # Table I's load curve falls monotonically up to its minimum near x = 1.03: use it from
        # where it reaches the working range's top strain up to x = 1.
        lo = float(raw.inverse(max_strain))
        load = Curve.from_power(g["load_curve_coefficients_ratio"], (lo, 1.0))
        unload = None
        if g.get("unload_curve_coefficients_ratio"):
            line = Curve.from_power(g["unload_curve_coefficients_ratio"], (lo, 1.0))
            top = float(np.clip(line.inverse(max_strain), lo, 1.0))
            hi = float(np.clip(line.inverse(0.0), lo, 1.0)) if line(1.0) < 0 else 1.0
            unload = Curve.from_power(g["unload_curve_coefficients_ratio"], (top, hi))
        return load, unload, f"Table I of rig '{rig.name}'"
    cal = load_calibration(material)
    first = cal.sensors[0]
    if first.kind != "load-unload":
        raise BadInput(f"'{material}' is a {first.kind} calibration, not load/unload material "
                       "curves")
    return first.load, first.unload, f"{cal.protocol} calibration '{material}' ({cal.rig})"


def analyse_isupport(rec: Recording, name: str, p: Mapping[str, Any]
                     ) -> tuple[Calibration, dict]:
    rig = rec.rig
    sensors = _sensors(rig, {})
    load, unload, described = _material_curves(p["material"], rig)
    tare = rec.phases("tare")
    if not tare:
        raise CalibrationError("the recording has no 'tare' phase: was it made by an "
                               "isupport protocol?")
    start, end, _ = tare[0]
    mask = rec.window(start + 0.5 * (end - start), end)   # the settled half of the tare
    g = rig.geometry
    plain_rest = float(g.get("plain_rest_length_m", rig.geometry_value("length_m")))
    pre_rest = float(rig.geometry_value("prestretched_rest_length_m"))
    prestretch = float(rig.geometry_value("prestretch_ratio"))
    x_pre = float(load.inverse(prestretch))
    # a strip's length only a simulator knows is no reference (scored in the tests instead)
    truth = {c.name for c in rig.truth if c.source != "simulator"}
    sens = []
    rows = []
    pattern = rec.phases("pattern")
    p_mask = rec.window(pattern[0][0], pattern[0][1]) if pattern else np.ones(len(rec.t), bool)
    for s in sensors:
        r_rest = float(np.nanmean(rec.columns[s][mask]))
        if not np.isfinite(r_rest) or r_rest <= 0:
            raise CalibrationError(f"strip '{s}': no valid reading during the tare")
        pre = s.startswith("prestretched")
        number = s[len(s.rstrip("0123456789")):]
        partner = None if pre else next((c for c in sensors if c.startswith("prestretched")
                                         and c.endswith(number)), None)
        ref = f"{s.rstrip('0123456789')}_length{number}"
        sens.append(SensorCalibration(
            sensor=s, kind="load-unload", reference=ref if ref in truth else None, load=load,
            unload=unload, r0_ohm=r_rest / x_pre if pre else r_rest,
            rest_length_m=pre_rest if pre else plain_rest,
            dead_band_ratio=p["dead_band_ratio"],
            slack_ratio=None if pre else 1.0 - p["slack_band_ratio"], partner=partner,
            range_tolerance=p["dead_band_ratio"],
            quality={"r2": None, "residual_rmse_m": None, "tare_ohm": r_rest,
                     "material": described}))
    cal = Calibration(rig=rig.name, sensors=sens,
                      channels={s: channel_fingerprint(rig, s) for s in sensors},
                      prefilter={"numtaps": p["filter_numtaps"],
                                 "cutoff": p["filter_cutoff_ratio"]} if p["filter_numtaps"] > 1
                      else None, extras={"material": described})
    applied = cal.apply(rec.columns)
    for sc in sens:
        s = sc.sensor
        est = applied.lengths[s][p_mask]
        ok = applied.in_range[s][p_mask]
        lo, hi = sc.load.domain
        sc.range = {"resistance_ohm": [lo * sc.r0_ohm, hi * sc.r0_ohm],
                    "length_m": [sc.rest_length_m * (1 + v) for v in sc.load.range_of_values()]}
        row = {"sensor": s, "in_range_fraction": float(ok.mean()) if len(ok) else math.nan}
        if sc.reference is not None:
            true = rec.columns[sc.reference][p_mask]
            good = ok & np.isfinite(est)
            err = est[good] - true[good]
            rmse = float(np.sqrt(np.mean(err**2))) if len(err) else math.nan
            sc.quality["residual_rmse_m"] = rmse
            q = quality(est[good], true[good])
            sc.quality["r2"] = q.r2
            row.update(length_rmse_m=rmse, r2=q.r2)
            if s in applied.slack:
                row["slack_fraction"] = float(applied.slack[s][p_mask].mean())
        rows.append(row)
    report = {"material": described, "strips": rows, "warnings": [],
              "next": "softlab estimate SESSION --calibration CAL --model cc"}
    return cal, report


# --- Maselli et al.'s Tables II and III (softlab pattern-errors, softlab generalize) --------------
# The repeats of an isupport-pattern1/-pattern2 session are cut from its 'pattern' phase and the
# protocol's own schedule; each is scored against the tracked tip (RMSE per axis, eq. (2)'s %),
# the estimates low-passed as the paper's step 3 (numerics.isupport.output_filter). The
# generalization protocol records a calibration pattern and test patterns and scores both ways.
def repeat_windows(events, params: dict[str, Any]) -> list[tuple[float, float]]:
    """(start_s, stop_s) of each repeat of an I-Support pattern session (one for babbling)."""
    patterns = phase_windows(events, "pattern")
    if not patterns:
        raise BadInput("the session has no 'pattern' phase: record it with softlab calibrate "
                       "-p isupport-pattern1 (or -pattern2, -babbling)")
    start, end, _ = patterns[0]
    name = str(params.get("protocol", ""))
    if name not in ("isupport-pattern1", "isupport-pattern2"):
        return [(start, end)]
    full = {k: v.default for k, v in ISUPPORT_PARAMS.items()}  # every pattern's table
    full.update({k: v for k, v in params.items() if k in full})
    steps = isupport_schedule(name, full)
    repeats = int(full["repeats"])
    per = len(steps) // repeats
    holds = np.array([hold for _, hold in steps])
    edges = start + np.r_[0.0, np.cumsum(holds)]
    return [(float(edges[k * per]), float(edges[(k + 1) * per])) for k in range(repeats)]


@dataclass
class SessionErrors:
    """One session's tip errors per repeat: arrays (K, 3), SI (m) and percent."""

    path: Path
    pattern: str
    calibration: str
    rmse_m: np.ndarray
    nrmse_percent: np.ndarray
    windows: list[tuple[float, float]]
    filter_hz: float | None

    def mean_std(self) -> dict[str, Any]:
        """Mean and (population, as over 3 repeats) std over the repeats."""
        return {"rmse_m": {"mean": self.rmse_m.mean(axis=0).tolist(),
                           "std": self.rmse_m.std(axis=0).tolist()},
                "nrmse_percent": {"mean": self.nrmse_percent.mean(axis=0).tolist(),
                                  "std": self.nrmse_percent.std(axis=0).tolist()}}

    def to_json(self) -> dict[str, Any]:
        return {"session": str(self.path), "pattern": self.pattern,
                "calibration": self.calibration, "repeats": len(self.windows),
                "windows_s": [list(w) for w in self.windows], "output_filter_hz": self.filter_hz,
                "per_repeat": {"rmse_m": self.rmse_m.tolist(),
                               "nrmse_percent": self.nrmse_percent.tolist()},
                **self.mean_std()}


def session_errors(path: str | os.PathLike, calibration: str | os.PathLike | None = None,
                   filter_hz: float | None = OUTPUT_FILTER_HZ, model: str = "cc"
                   ) -> SessionErrors:
    """Tip RMSE per axis and eq. (2)'s % per repeat of one I-Support session."""
    from softlab.estimators import get
    from softlab.formats.calibration import load_calibration
    from softlab.store import SessionReader

    path = Path(path)
    with SessionReader(path) as reader:
        rig = reader.rig()
        params = reader.json_attr("protocol_params", {}) or {}
        events = reader.events()
        if not {"tip_x", "tip_y", "tip_z"} <= set(reader.channel_names("truth")):
            raise BadInput(f"'{path}' has no tracked tip (truth tip_x, tip_y, tip_z)")
        n = reader.truth_rows()
        samples = reader.stream("samples", stop=n)
        truth = reader.truth_on_samples(["tip_x", "tip_y", "tip_z"], stop=n)
    source = calibration if calibration is not None else path
    cal = load_calibration(source)
    cal.check_rig(rig)
    est = get(model)(rig, samples, cal)
    if filter_hz:
        est = filter_estimate(est, sample_rate(samples["t"]), filter_hz)
    true = np.column_stack([truth[f"tip_{a}"] for a in "xyz"])
    windows = repeat_windows(events, params)
    t = samples["t"]
    rmse, pct = [], []
    for lo, hi in windows:
        sel = (t >= lo) & (t < hi)
        if not sel.any():
            raise BadInput(f"'{path}': no samples in the repeat {lo:g}-{hi:g} s")
        rmse.append(metrics.rmse_per_axis(est.tip[sel], true[sel]))
        pct.append(metrics.normalized_rmse_percent(est.tip[sel], true[sel]))
    return SessionErrors(path, str(params.get("protocol", "")), str(source), np.array(rmse),
                         np.array(pct), windows, filter_hz or None)

