"""The ``lvpcc`` estimator: two arcs with a movable transition from M1, M2 and the tip angle.

Sorensen & Killpack's method on a planar rig with two overlapping length sensors and a tip IMU
(``lvpcc-joint``): :func:`softlab.models.lvpcc.estimate` gives ``(Pt, alpha1, alpha2)`` per sample,
:func:`softlab.models.lvpcc.backbone` the centre line at the tracked markers' arc positions.

Flags (per sample): ``singular`` (one arc: the transition is unobservable), ``boundary`` (the
transition fell at or beyond an end of the sensors' overlap and was clipped there), ``fallback``
(single-arc values returned), ``invalid`` (a measurement was not finite: NaN outputs), ``fold``
(the estimated curvature toward the sensors reaches ``1 / r``, where the sensed surface would fold
and the length model no longer holds).
"""

from __future__ import annotations

import numpy as np

from softlab.estimators import Estimate
from softlab.estimators._rig import (
    column,
    planar_points,
    planar_sensors,
    planar_to_points,
)
from softlab.models import lvpcc

MODEL = "lvpcc"
FOLD = 16
FLAG_NAMES = {lvpcc.SINGULAR: "singular", lvpcc.BOUNDARY: "boundary",
              lvpcc.FALLBACK: "fallback", lvpcc.INVALID: "invalid", FOLD: "fold"}


def headings(sensors, samples, model=MODEL):
    """The measured headings (psi at the sensors' inner ends, alpha), each shape (n,).

    ``psi(P1 h) = (P1 h - M1) / r`` and ``psi((1 - P2) h) = alpha - (P2 h - M2) / r``: the
    offset-curve length of any planar shape without folds.
    """
    m1 = column(samples, sensors.base_length.name, model)
    m2 = column(samples, sensors.tip_length.name, model)
    alpha = column(samples, sensors.tip_angle.name, model)
    h, r = sensors.length, sensors.offset
    return m1, m2, alpha, (sensors.fraction1 * h - m1) / r, alpha - (sensors.fraction2 * h - m2) / r


def estimate(rig, samples, calibration=None) -> Estimate:
    """LVPCC estimates of every sample of a planar two-sensor rig (see the module docstring)."""
    sensors = planar_sensors(rig, MODEL)
    names, fractions = planar_points(rig, MODEL, sensors.length)
    m1, m2, alpha, _, _ = headings(sensors, samples)
    h, r = sensors.length, sensors.offset
    result = lvpcc.estimate(m1, m2, alpha, h, r, sensors.fraction1, sensors.fraction2)
    wanted = np.append(fractions, 1.0)
    xy = lvpcc.backbone(result.Pt, result.alpha1, result.alpha2, h, wanted)
    points = planar_to_points(xy[:, :-1])
    tip = planar_to_points(xy[:, -1])
    flags = result.flags.copy()
    with np.errstate(invalid="ignore", divide="ignore"):
        kappa1 = np.where(result.Pt > 0, result.alpha1 / result.Pt, 0.0)
        kappa2 = np.where(result.Pt < h, result.alpha2 / (h - result.Pt), 0.0)
        fold = np.maximum(kappa1, kappa2) * r >= 1.0
    flags |= np.where(fold, FOLD, 0)
    params = {"Pt": result.Pt, "alpha1": result.alpha1, "alpha2": result.alpha2,
              "alpha": alpha}
    out = Estimate(MODEL, params, tip, points, names, flags, dict(FLAG_NAMES))
    out.source = (f"string pots {sensors.base_length.name}, {sensors.tip_length.name} and tip "
                  f"angle {sensors.tip_angle.name}")
    return out
