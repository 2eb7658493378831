"""Per-configuration errors of held configurations, two metrics, and Sorensen & Killpack's Fig. 6.

Sorensen & Killpack holds 56 configurations, averages each one's estimates over its two-second
window and reports, per configuration, the distribution of "the distance from each IR marker to the
predicted center line" (Fig. 6, box plots); its Figs. 7-8 use the point-to-point error of each
marker. Both are computed here from the window-averaged values:

* **point-to-point**: ``|estimated marker - tracked marker|``
  (:func:`softlab.metrics.point_errors`);
* **marker-to-curve**: the shortest distance from the tracked marker to the estimated centre
  line (:func:`softlab.metrics.curve_distances`). It is never larger than point-to-point: it
  forgives an error along the curve (a marker that slid along the body, a model that places a
  point at the wrong arc length) and keeps the error of the shape.

Both come from one centre line per configuration, drawn densely (:data:`CURVE_POINTS` vertices
plus the markers' arc positions) from the model's window-averaged parameters where softlab knows
the model's curve: ``lvpcc`` (two arcs, ``Pt``, ``alpha1``, ``alpha2``) and planar ``cc`` (one arc,
``kappa``); the estimated markers are its points at the markers' arc lengths. (``softlab
estimate``'s "config median" averages the estimated points instead: a few tenths of a mm apart
where the parameters vary within a window.) For any other model the curve is the polyline from
the base through the model's window-averaged points (``curve_source`` says which), which cuts
the corners of a curved body by at most ``kappa c^2 / 8`` for markers ``c`` apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from softlab.numerics import metrics

#: vertices of a dense centre line: the polyline then lies within R (1 - cos(d/2)) of an arc of
#: radius R turning by d between vertices (under 0.01 um for the lvpcc joint's configurations).
CURVE_POINTS = 2001
DEFAULT_MODELS = ("cc", "lvpcc")


@dataclass
class ModelConfigurations:
    """One model's window-averaged errors: (K, M) arrays in metres, one row per configuration."""

    model: str
    point: np.ndarray
    curve: np.ndarray
    curve_source: str
    centre_lines: np.ndarray  # (K, C, 3), m

    def summary(self) -> dict[str, Any]:
        """Sorensen & Killpack's headline numbers, both metrics (m): the mean over configurations of
        the median over markers ("average median error") and the minimum of those medians."""
        out: dict[str, Any] = {"model": self.model, "curve_source": self.curve_source}
        for name, errors in (("point", self.point), ("curve", self.curve)):
            med = metrics.per_configuration_errors(errors).median
            ok = np.isfinite(med)
            out[f"{name}_average_median_m"] = float(med[ok].mean()) if ok.any() else None
            out[f"{name}_min_median_m"] = float(med[ok].min()) if ok.any() else None
            out[f"{name}_mean_m"] = metrics.error_summary(errors)["mean"] if ok.any() else None
        return out


@dataclass
class ConfigurationReport:
    input: Path
    rig: str
    configurations: int
    point_names: list[str]
    models: list[ModelConfigurations] = field(default_factory=list)
    truth: np.ndarray | None = None  # (K, M, 3) window-averaged tracked markers, m


def dense_centre_line(model: str, rig, params: dict[str, np.ndarray], points: np.ndarray,
                      count: int = CURVE_POINTS) -> tuple[np.ndarray, np.ndarray, str]:
    """Centre lines of K configurations and the model's markers on them.

    params : {name: ndarray (K,)}   window-averaged model parameters (SI)
    points : ndarray (K, M, 3), m   window-averaged estimated markers (the fallback's curve)
    returns : curves (K, C, 3) m, markers (K, M, 3) m (vertices of the curves, so a marker's
              curve distance never exceeds its point error), and where the curves came from.
    """
    from softlab.estimators._rig import planar_points
    from softlab.models import cc, lvpcc

    dense = np.linspace(0.0, 1.0, count)
    if model == "lvpcc" and {"Pt", "alpha1", "alpha2"} <= set(params):
        from softlab.estimators._rig import planar_sensors

        h = planar_sensors(rig, "lvpcc").length
        _, at = planar_points(rig, model, h)
        fractions = np.union1d(dense, at)
        xy = lvpcc.backbone(params["Pt"], params["alpha1"], params["alpha2"], h, fractions)
        curves = np.zeros(xy.shape[:-1] + (3,))
        curves[..., :2] = xy
        source = "two arcs from the window-averaged Pt, alpha1, alpha2"
    elif model == "cc" and "kappa" in params and "phi" not in params:
        from softlab.estimators._rig import tip_angle_channel

        _, length = tip_angle_channel(rig, "cc")
        _, at = planar_points(rig, model, length)
        fractions = np.union1d(dense, at)
        kappa = params["kappa"]
        spatial = cc.backbone(kappa, np.zeros_like(kappa), np.full_like(kappa, length),
                              fractions)
        curves = np.zeros(spatial.shape)
        curves[..., 0], curves[..., 1] = spatial[..., 2], spatial[..., 0]
        source = "one arc from the window-averaged kappa"
    else:
        base = np.zeros(points.shape[:1] + (1, 3))
        return (np.concatenate([base, points], axis=1), points,
                "polyline from the base through the window-averaged points")
    return curves, curves[:, np.searchsorted(fractions, at)], source


def pick_configurations(count: int, shown: int = 28) -> np.ndarray:
    """Sorensen & Killpack shows 28 of its 56 configurations: evenly spaced indices, all if
    fewer."""
    return np.unique(np.linspace(0, count - 1, min(shown, count)).round().astype(int))


__all__ = ["CURVE_POINTS", "DEFAULT_MODELS", "ConfigurationReport", "ModelConfigurations",
           "dense_centre_line", "pick_configurations"]
