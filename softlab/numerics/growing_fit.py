"""Fit the continuous-curvature model to a static-steering session (the growing-robot paper,
Table I, Fig. 3-4).

Input: a ``growing-steering`` session (:mod:`softlab.protocols.growing_steering`): per pose, the tip
``(x, y, theta)`` from the tracker averaged over the pose's dwell, and the steering motor angle P
from its counter. Per everted length (one group of poses) and per order ``n = 1..5``
(:func:`softlab.models.continuous.fit` with that one order):

* ``L0`` and ``K`` of ``L(theta) = L0 - K theta`` by linear least squares on the tip positions,
  the measured tip angle taken as ground truth (the paper's sec. IV-B, step 2);
* the error, as Table I: the RMS Euclidean distance between measured and model tips at the same
  angle, divided by the group's initial length, in percent. The initial length is the measured
  straight length (the tip's distance from the base at the pose with the smallest angle), as
  Table I's 0.526/0.792/0.987/1.23 m are measured values of nominal 0.5/0.8/1.0/1.2 m;
* the sharpness per pose, ``c = n! theta / L(theta)^n`` (Fig. 3 j-m: about linear in theta).

Across lengths: ``K(L0)``, a polynomial fit (degree 2, fewer with fewer lengths) of the K of the
order best on average, and eq. (4), ``P(L0, theta) = (a L0^2 + b L0 + g) theta``, by linear
least squares over every pose (the reached motor angles against the measured tip angles).

Pure: the poses are read from a session by
:func:`softlab.protocols.growing_steering.read_poses`, the figures drawn by
:mod:`softlab.plots.growing`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from softlab.errors import BadInput
from softlab.models import continuous

ORDERS = (1, 2, 3, 4, 5)


@dataclass
class Poses:
    """Window-averaged poses of a steering session; arrays (K,), SI."""

    group: np.ndarray            # index of the everted length
    length0_nominal: np.ndarray  # m, the reel's target
    x: np.ndarray                # m, tip
    y: np.ndarray
    theta: np.ndarray            # rad, tip angle (tracker)
    pull: np.ndarray             # rad, steering motor angle reached (counter)


@dataclass
class OrderFit:
    order: int
    length0: float      # m, fitted L0
    K: float            # m/rad
    rms_m: float
    percent: float      # rms / measured initial length x 100 (Table I)


@dataclass
class GroupFit:
    length0_nominal: float
    length0_measured: float
    fits: dict[int, OrderFit]
    theta: np.ndarray
    xy: np.ndarray           # (k, 2) measured tips
    pull: np.ndarray

    @property
    def best(self) -> int:
        return min(self.fits, key=lambda n: self.fits[n].percent)

    def sharpness(self, n: int | None = None) -> np.ndarray:
        """c per pose, rad/m^n, at the order's fitted length law."""
        f = self.fits[self.best if n is None else n]
        return continuous.sharpness(f.order, self.theta, f.length0 - f.K * self.theta)


@dataclass
class SteeringFit:
    groups: list[GroupFit]
    orders: tuple[int, ...]
    best_overall: int
    k_poly: np.ndarray           # K(L0) coefficients, highest power first (m/rad, L0 in m)
    pull_coefficients: dict[str, float]  # eq (4): a (1/m^2), b (1/m), g (1): rad per rad
    pull_rms_rad: float
    source: str = ""
    notes: list[str] = field(default_factory=list)

    def mean_percent(self, n: int) -> float:
        return float(np.mean([g.fits[n].percent for g in self.groups]))

    def to_json(self) -> dict[str, Any]:
        return {
            "source": self.source, "orders": list(self.orders), "best_order": self.best_overall,
            "lengths": [{
                "length0_nominal_m": g.length0_nominal, "length0_measured_m": g.length0_measured,
                "poses": int(len(g.theta)), "best_order": g.best,
                "orders": {str(n): {"length0_m": f.length0, "K_m_per_rad": f.K,
                                    "rms_m": f.rms_m, "error_percent": f.percent}
                           for n, f in g.fits.items()}} for g in self.groups],
            "mean_error_percent": {str(n): self.mean_percent(n) for n in self.orders},
            "K_of_L0_coefficients_highest_first": self.k_poly.tolist(),
            "pull_per_angle": self.pull_coefficients, "pull_rms_rad": self.pull_rms_rad,
            "notes": self.notes,
        }


# --- fitting ------------------------------------------------------------------------------
def fit_group(xy, theta, pull=None, orders=ORDERS, length0_nominal=math.nan) -> GroupFit:
    """Every order's (L0, K, error) for the poses of one everted length.

    xy : ndarray (k, 2) m; theta : ndarray (k,) rad; pull : ndarray (k,) rad (optional).
    """
    xy = np.asarray(xy, float)
    theta = np.asarray(theta, float)
    ok = np.isfinite(xy).all(axis=1) & np.isfinite(theta)
    xy, theta = xy[ok], theta[ok]
    pull = np.full(len(theta), np.nan) if pull is None else np.asarray(pull, float)[ok]
    if len(theta) < 3 or np.ptp(theta) < 1e-3:
        raise BadInput(f"the poses at L0 = {length0_nominal:g} m do not span the tip angle "
                       "(at least 3 poses, different angles, are needed)")
    measured = float(np.hypot(*xy[np.argmin(np.abs(theta))]))
    data = np.column_stack([xy, theta])
    fits = {}
    for n in orders:
        try:
            r = continuous.fit(data, orders=[n])
        except ValueError as exc:
            raise BadInput(f"L0 = {length0_nominal:g} m, n = {n}: {exc}") from None
        fits[n] = OrderFit(n, r.length0, r.K, r.rms_error, 100.0 * r.rms_error / measured)
    return GroupFit(float(length0_nominal), measured, fits, theta, xy, pull)


def fit_pull(length0, theta, pull) -> tuple[dict[str, float], float]:
    """Eq (4) by least squares: P = (a L0^2 + b L0 + g) theta; fewer terms for fewer lengths.

    length0, theta, pull : ndarray (k,): m, rad, rad. Returns ({a, b, g}, RMS residual rad).
    """
    length0, theta, pull = (np.asarray(v, float) for v in (length0, theta, pull))
    ok = np.isfinite(length0) & np.isfinite(theta) & np.isfinite(pull)
    length0, theta, pull = length0[ok], theta[ok], pull[ok]
    distinct = len(np.unique(np.round(length0, 6)))
    terms = min(3, distinct)
    if not len(theta) or not np.any(theta):
        return {"a": math.nan, "b": math.nan, "g": math.nan}, math.nan
    design = np.column_stack([theta * length0**2, theta * length0, theta])[:, 3 - terms:]
    solution, *_ = np.linalg.lstsq(design, pull, rcond=None)
    coef = np.r_[np.zeros(3 - terms), solution]
    rms = float(np.sqrt(np.mean((design @ solution - pull) ** 2)))
    return {"a": float(coef[0]), "b": float(coef[1]), "g": float(coef[2])}, rms


def fit_steering(poses: Poses, orders=ORDERS, source: str = "") -> SteeringFit:
    """Table I, K(L0) and eq (4) from the poses of a steering session."""
    orders = tuple(int(n) for n in orders)
    if not orders or min(orders) < 1:
        raise BadInput(f"orders must be integers >= 1, got {orders}")
    groups = []
    for g in np.unique(poses.group):
        sel = poses.group == g
        groups.append(fit_group(np.column_stack([poses.x[sel], poses.y[sel]]), poses.theta[sel],
                                poses.pull[sel], orders, float(poses.length0_nominal[sel][0])))
    best = min(orders, key=lambda n: np.mean([gr.fits[n].percent for gr in groups]))
    measured = np.array([gr.length0_measured for gr in groups])
    ks = np.array([gr.fits[best].K for gr in groups])
    degree = min(2, len(groups) - 1)
    k_poly = np.polyfit(measured, ks, degree) if len(groups) > 1 else ks.copy()
    group_l0 = np.concatenate([np.full(len(gr.theta), gr.length0_measured) for gr in groups])
    pull_coef, pull_rms = fit_pull(group_l0, np.concatenate([gr.theta for gr in groups]),
                                   np.concatenate([gr.pull for gr in groups]))
    notes = []
    if len(groups) < 3:
        notes.append(f"{len(groups)} length(s): K(L0) and eq. (4) fitted with fewer terms")
    return SteeringFit(groups, orders, best, k_poly, pull_coef, pull_rms, source, notes)


__all__ = ["ORDERS", "GroupFit", "OrderFit", "Poses", "SteeringFit", "fit_group", "fit_pull",
           "fit_steering"]
