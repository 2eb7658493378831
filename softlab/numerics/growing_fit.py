"""Fit the continuous-curvature model to a static-steering session (seed 004, Table I, Fig. 3-4).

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
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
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


# --- reading a session --------------------------------------------------------------------
def read_poses(path: str | os.PathLike) -> Poses:
    """Window-averaged tip and steering angle of every ``pose`` phase of a session."""
    from softlab.numerics import metrics
    from softlab.store import SessionReader

    path = Path(path)
    with SessionReader(path) as reader:
        rig = reader.rig()
        events = reader.events()
        truth_names = reader.channel_names("truth")
        need = ("tip_x", "tip_y", "tip_theta")
        if not all(c in truth_names for c in need):
            raise BadInput(f"'{path}' has no tracked tip (truth tip_x, tip_y, tip_theta): the "
                           "fit needs the tip position and angle")
        truth = reader.stream("truth", ["t", *need])
        steering = [a for a in rig.actuators if a.kind == "cable-motor"]
        counter = f"{steering[0].name}_count" if steering else None
        samples = (reader.stream("samples", ["t", counter])
                   if counter in reader.channel_names("samples") else None)
    poses = [(t, info) for t, kind, info in events if kind == "phase"
             and info.get("name") == "pose"]
    if len(poses) < 2:
        raise BadInput(f"'{path}' has no static-steering poses (no 'pose' phases): record one "
                       "with softlab steer protocols/growing-steering.toml")
    later = [t for t, _, _ in events]
    windows = []
    for t, _ in poses:
        after = [u for u in later if u > t]
        windows.append((t, min(after) if after else math.inf))
    labels = metrics.configuration_labels(truth["t"], windows)
    tip = metrics.window_average(np.column_stack([truth[c] for c in need]), labels,
                                 len(windows))
    if samples is not None:
        per_rev = (steering[0].parameters or {}).get("counts_per_rev", math.nan)
        count = metrics.window_average(samples[counter],
                                       metrics.configuration_labels(samples["t"], windows),
                                       len(windows))
        pull = count * 2 * math.pi / per_rev
    else:
        pull = np.array([float(info.get("pull_rad", math.nan)) for _, info in poses])
    return Poses(group=np.array([int(info.get("group", 0)) for _, info in poses]),
                 length0_nominal=np.array([float(info.get("length0_m", math.nan))
                                           for _, info in poses]),
                 x=tip[:, 0], y=tip[:, 1], theta=tip[:, 2], pull=pull)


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


def fit_session(path: str | os.PathLike, orders=ORDERS) -> SteeringFit:
    return fit_steering(read_poses(path), orders, source=str(path))


# --- figures ------------------------------------------------------------------------------
def write_figures(result: SteeringFit, folder: str | os.PathLike, *, force: bool = True,
                  inputs=()) -> list[Path]:
    """Fig. 3 (tip paths, L(theta), c(theta) per length) and Fig. 4 (P vs theta) as PNG."""
    from softlab.plots.figures import pyplot, save_png

    folder = Path(folder)
    if not folder.exists():
        if not folder.parent.exists():
            raise BadInput(f"the folder '{folder.parent}' does not exist")
        folder.mkdir()
    plt = pyplot()
    groups = result.groups
    cols = len(groups)
    fig, axes = plt.subplots(3, cols, figsize=(3.4 * cols, 9.6), squeeze=False)
    for j, g in enumerate(groups):
        best = g.best
        ax = axes[0, j]
        # The paper's frame: the straight robot hangs down to (0, -L0): (x_fig, y_fig) = (y, -x).
        ax.plot(g.xy[:, 1], -g.xy[:, 0], "o", color="tab:red", ms=4, label="measured")
        grid = np.linspace(0, float(g.theta.max()), 60)
        for n, f in g.fits.items():
            lengths = f.length0 - f.K * grid
            tip = continuous.tip(n, continuous.sharpness(n, grid, lengths), lengths)
            ax.plot(tip[:, 1], -tip[:, 0], "-", lw=2.0 if n == best else 0.8,
                    color=f"C{n - 1}", label=f"n = {n} ({f.percent:.2f} %)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"L0 = {g.length0_measured:.3f} m (best n = {best})", fontsize=9)
        ax.set_xlabel("x (m)", fontsize=8)
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
        f = g.fits[best]
        unit = continuous.tip(best, continuous.sharpness(best, g.theta, 1.0), 1.0)[:, :2]
        implied = np.linalg.norm(g.xy, axis=1) / np.linalg.norm(unit, axis=1)
        ax = axes[1, j]
        ax.plot(np.degrees(g.theta), implied, "o", color="tab:red", ms=4,
                label="|tip| / |unit tip|")
        ax.plot(np.degrees(grid), f.length0 - f.K * grid, "-", color="k",
                label=f"L0 - K θ, K = {f.K * 1e3:.1f} mm/rad")
        ax.set_xlabel("tip angle θ (°)", fontsize=8)
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
        ax = axes[2, j]
        c = g.sharpness(best)
        ax.plot(np.degrees(g.theta), c, "o", color="tab:red", ms=4, label="c per pose")
        if len(g.theta) > 1:
            slope, icpt = np.polyfit(g.theta, c, 1)
            ax.plot(np.degrees(grid), slope * grid + icpt, "-", color="k",
                    label=f"linear: {slope:.3g} θ + {icpt:.3g}")
        ax.set_xlabel("tip angle θ (°)", fontsize=8)
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("y (m), the paper's frame", fontsize=8)
    axes[1, 0].set_ylabel("body length L (m)", fontsize=8)
    axes[2, 0].set_ylabel("sharpness c (rad/m^n), best n", fontsize=8)
    fig.suptitle("seed 004 Fig. 3: tip positions, L(θ) and c(θ) per length", fontsize=10)
    written = [save_png(fig, folder / "fig3-steering-fit.png", force=force, inputs=inputs)]
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    p = result.pull_coefficients
    for k, g in enumerate(groups):
        ax.plot(np.degrees(g.theta), g.pull, "o", ms=4, color=f"C{k}",
                label=f"L0 = {g.length0_measured:.3f} m")
        grid = np.linspace(0, float(g.theta.max()), 30)
        L0 = g.length0_measured
        ax.plot(np.degrees(grid), (p["a"] * L0**2 + p["b"] * L0 + p["g"]) * grid, "-",
                color=f"C{k}", lw=1)
    ax.set_xlabel("tip angle θ (°)")
    ax.set_ylabel("steering motor angle P (rad)")
    ax.set_title(f"eq. (4): P = ({p['a']:.3f} L0² + {p['b']:.3f} L0 + {p['g']:.3f}) θ, "
                 f"RMS {result.pull_rms_rad:.3f} rad", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    written.append(save_png(fig, folder / "fig4-cable-pull.png", force=force, inputs=inputs))
    return written


__all__ = ["ORDERS", "GroupFit", "OrderFit", "Poses", "SteeringFit", "fit_group", "fit_pull",
           "fit_session", "fit_steering", "read_poses", "write_figures"]
