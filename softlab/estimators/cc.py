"""The ``cc`` estimator: one constant-curvature arc (Webster & Jones; Sperling 2018 ch. 4;
Sorensen & Killpack's baseline).

Spatial rigs (three or more length sensors around the backbone, ``angle_rad`` and ``radius_m`` on
each channel: ``sperling-arm``, ``isupport``): :func:`softlab.models.cc.config_from_lengths` on
the sensor lengths, least squares beyond three. Where those lengths come from:

* sensors that report lengths (kind ``length``) are used as they are;
* resistive sensors need ``--calibration`` (:meth:`Calibration.apply` gives their lengths and
  whether each reading lies in the calibrated range; with more than three sensors a sample is
  refitted without its out-of-range sensors when at least three remain);
* without a calibration, a rig whose tendon motors have encoder counters (``count`` channels with
  an ``encoder`` conversion, matched in order to its ``tendon-motor`` actuators, which give the
  tendons' angles and radii) is estimated **from the counters**, as the thesis's Fig. 6.4 does
  "from the Hall effect sensors": counts -> tendon travel (the conversion) -> tendon lengths
  ``length_m - travel`` (a tendon paid out past zero is slack and does not push) -> the arc.

Planar rigs with a tip IMU (``lvpcc-joint``): the arc of the tip angle, ``kappa = alpha / h`` over
the whole length, as Sorensen & Killpack compares against ("we recorded the deflected angle of the
end of the joint and estimated a single constant curvature shape").

Points: every tracked point of the rig's ground truth, at its arc-length fraction ``position_m /
length_m`` of the estimated arc (the tip when it has no position).

Flags: ``out_of_range`` (a calibrated length outside its calibrated range), ``slack`` (a tendon
counter below zero: taken as slack), ``invalid`` (an input was not finite: NaN outputs).
"""

from __future__ import annotations

import math

import numpy as np

from softlab.errors import BadInput
from softlab.estimators import Estimate
from softlab.estimators._rig import (
    column,
    geometry,
    planar_points,
    planar_to_points,
    sample_count,
    tip_angle_channel,
    tracked_points,
)
from softlab.models import cc
from softlab.models.cc import _arc_in_plane

MODEL = "cc"
OUT_OF_RANGE = 1
SLACK = 2
INVALID = 8
FLAG_NAMES = {OUT_OF_RANGE: "out_of_range", SLACK: "slack", INVALID: "invalid"}


def encoder_travel(counts, conversion) -> np.ndarray:
    """Cable travel (m) of encoder counts: ``count * 2 pi spool_radius_m / counts_per_rev``."""
    return np.asarray(counts, dtype=float) * (
        2.0 * math.pi * conversion["spool_radius_m"] / conversion["counts_per_rev"])


def estimate(rig, samples, calibration=None) -> Estimate:
    """Constant-curvature estimates of every sample (see the module docstring)."""
    spatial = [c for c in rig.channels if c.angle_rad is not None and c.radius_m is not None]
    if len(spatial) >= 3:
        return _spatial(rig, samples, calibration, spatial)
    try:
        angle, length = tip_angle_channel(rig, MODEL)
    except BadInput:
        raise BadInput(f"model '{MODEL}' does not apply to rig '{rig.name}': it has neither "
                       "three length sensors around the backbone nor a planar tip angle") from None
    return _planar(rig, samples, angle, length)


# --- spatial rigs ---------------------------------------------------------------------------
def _spatial(rig, samples, calibration, spatial) -> Estimate:
    n = sample_count(samples)
    flags = np.zeros(n, dtype=np.int64)
    in_range = None
    if all(c.kind == "length" for c in spatial):
        channels = spatial
        lengths = np.column_stack([column(samples, c.name, MODEL) for c in channels])
        radius = np.array([c.radius_m for c in channels])
        angles = np.array([c.angle_rad for c in channels])
        source = "length sensors " + ", ".join(c.name for c in channels)
    elif calibration is not None:
        result = calibration.apply(samples)
        channels = [c for c in spatial if c.name in result.lengths]
        if len(channels) < 3:
            raise BadInput(f"model '{MODEL}': the calibration gives lengths for "
                           f"{len(channels)} of rig '{rig.name}''s sensors; it needs three")
        lengths = np.column_stack([np.asarray(result.lengths[c.name], float) for c in channels])
        in_range = np.column_stack([np.asarray(result.in_range.get(c.name, np.ones(n, bool)),
                                               bool) for c in channels])
        radius = np.array([c.radius_m for c in channels])
        angles = np.array([c.angle_rad for c in channels])
        source = "calibrated sensors " + ", ".join(c.name for c in channels)
    else:
        lengths, radius, angles, slack, source = _from_counters(rig, samples)
        flags |= np.where(slack, SLACK, 0)
    finite = np.all(np.isfinite(lengths), axis=1)
    safe = np.where(finite[:, None], lengths, 0.0)
    kappa, phi, ell = cc.config_from_lengths(safe, radius, angles)
    if in_range is not None:
        bad = ~in_range.all(axis=1) & finite
        flags |= np.where(bad, OUT_OF_RANGE, 0)
        if len(radius) > 3:
            refit = bad & (in_range.sum(axis=1) >= 3)
            if refit.any():
                kappa[refit], phi[refit], ell[refit] = _masked_fit(
                    safe[refit], in_range[refit], radius, angles)
    flags |= np.where(finite, 0, INVALID)
    nan = np.where(finite, 0.0, np.nan)
    kappa, phi, ell = kappa + nan, phi + nan, ell + nan
    tip = cc.tip(kappa, phi, ell)
    points, names = _spatial_points(rig, kappa, phi, ell, tip)
    out = Estimate(MODEL, {"kappa": kappa, "phi": phi, "ell": ell}, tip, points, names, flags,
                   dict(FLAG_NAMES))
    out.source = source
    return out


def _from_counters(rig, samples):
    counters = [c for c in rig.channels if c.kind == "count" and c.conversion
                and c.conversion.get("type") == "encoder"]
    tendons = [a for a in rig.actuators if a.kind == "tendon-motor"
               and a.angle_rad is not None and a.radius_m is not None]
    sensor_kind = next(c.kind for c in rig.channels if c.angle_rad is not None)
    if len(tendons) < 3 or len(counters) != len(tendons):
        raise BadInput(f"model '{MODEL}' on rig '{rig.name}' needs sensor lengths: its sensors "
                       f"report {sensor_kind}, so pass --calibration CAL.h5")
    length = geometry(rig, "length_m", MODEL)
    counts = np.column_stack([column(samples, c.name, MODEL) for c in counters])
    travel = np.column_stack([encoder_travel(counts[:, i], c.conversion)
                              for i, c in enumerate(counters)])
    slack = np.any(travel < 0, axis=1)
    lengths = length - np.maximum(travel, 0.0)
    radius = np.array([a.radius_m for a in tendons])
    angles = np.array([a.angle_rad for a in tendons])
    source = ("motor counters " + ", ".join(c.name for c in counters)
              + " (no calibration: tendon travel from the encoders)")
    return lengths, radius, angles, slack, source


def _masked_fit(lengths, mask, radius, angles):
    """Weighted least squares of the CC length model with 0/1 weights per sensor, (m, N)."""
    design = np.column_stack([np.ones_like(angles), -radius * np.cos(angles),
                              -radius * np.sin(angles)])
    w = mask.astype(float)
    normal = np.einsum("mn,ni,nj->mij", w, design, design)
    rhs = np.einsum("mn,ni,mn->mi", w, design, lengths)
    ell, u, v = np.linalg.solve(normal, rhs[..., None])[..., 0].T
    bend = np.hypot(u, v)
    kappa = np.divide(bend, ell, out=np.zeros_like(bend), where=(bend != 0) & (ell != 0))
    return kappa, np.arctan2(v, u + 0.0), ell


def _spatial_points(rig, kappa, phi, ell, tip):
    points = tracked_points(rig)
    if not points:
        return tip[:, None, :], ["tip"]
    length = float(rig.geometry.get("length_m", 0.0)) or None
    out = np.empty((len(kappa), len(points), 3))
    for j, p in enumerate(points):
        if p.position_m is None or length is None:
            out[:, j] = tip
        else:
            out[:, j] = cc.backbone(kappa, phi, ell, np.array([p.position_m / length]))[:, 0]
    return out, [p.name for p in points]


# --- planar rigs ----------------------------------------------------------------------------
def _planar(rig, samples, angle, length) -> Estimate:
    alpha = column(samples, angle.name, MODEL)
    names, fractions = planar_points(rig, MODEL, length)
    finite = np.isfinite(alpha)
    kappa = np.where(finite, alpha, 0.0) / length
    # cc's frame has z along the backbone and bends toward phi in xy: with phi = 0 (and a signed
    # kappa) its (z, x) are the planar (x, y): the arc's (axial, radial) offsets, which
    # cc.backbone gives at phi = 0 (times cos 0 = 1: the same bits) without the turn.
    radial, axial = _arc_in_plane(kappa[:, None], length * np.append(fractions, 1.0))
    nan = np.where(finite, 0.0, np.nan)
    points = planar_to_points(axial[:, :-1], radial[:, :-1]) + nan[:, None, None]
    tip = planar_to_points(axial[:, -1], radial[:, -1]) + nan[:, None]
    flags = np.where(finite, 0, INVALID).astype(np.int64)
    out = Estimate(MODEL, {"kappa": kappa + nan, "alpha": alpha}, tip, points, names, flags,
                   dict(FLAG_NAMES))
    out.source = f"tip angle {angle.name} (one arc over the length)"
    return out
