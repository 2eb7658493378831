"""Squishy's eqs 7-10 constants from a recording with ground truth (softlab fit-photocells).

Eqs 7-10 map Squishy's photocell signals to its curve radius and turning angle::

    R     = R0     exp((V_b / V_b0)**beta_b - 1)      V_b = exp(V3 + V4)        (eqs 5, 8)
    alpha = alpha0 exp((V_t / V_t0)**beta_t - 1)      V_t = exp(V3 + V4**1.4)   (eqs 6, 10)

The paper tunes ``beta_b``, ``beta_t`` by hand ("the tuning parameter allows us to shift the
signal in the calibration process"); here every constant comes from a free-space recording
with a tracker (``softlab record-contact --sweep-only``: inflate 6.89 -> 20.68 kPa and back):

* the tracked ``R`` and ``alpha`` of each sample: the truth channels ``curve_radius`` and
  ``turning_angle`` where the recording has them (a simulator), else from the tip disc's centre
  ``O_n = (rho cos alpha, rho sin alpha, z)`` on an arc of the fabric's length L (eqs 1-2):
  ``alpha = atan2(y, x)``, ``phi = 2 atan2(rho, z)``, ``R = L / phi`` (closed form, exact);
* ``R0``, ``alpha0``: their means over the initial state, the free-space ``settle`` phase at the
  lowest pressure before the sweep (or the first ``initial_s`` seconds);
* ``V_b0, beta_b`` and ``V_t0, beta_t``: :func:`softlab.models.discs.fit_signal_law` (eqs 7 and
  9 in logarithms are straight lines), the turning fit over the samples within eqs 7-10's
  12 degrees of validity.

The result is a :class:`softlab.models.discs.PhotocellLaw`; ``-o CAL.h5`` writes it as a
calibration file whose ``params`` hold the rig's geometry keys, which ``softlab estimate --model
discs --calibration CAL.h5`` uses in place of the rig's constants.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from softlab.errors import BadInput
from softlab.models import discs

VALID_TURNING_RAD = math.radians(12.0)


def pcc_from_tip(tip, length):
    """Curve radius R (m) and turning alpha (rad) of an arc of length L ending at ``tip``.

    tip : ndarray, shape (..., 3), m   the tip disc's centre in the base frame (eqs 1-2)
    length : float, m                  arc length L of the disc-centre line
    returns : R (...), alpha (...): R = L / phi with phi = 2 atan2(rho, z); inf when straight
    """
    tip = np.asarray(tip, dtype=float)
    rho = np.hypot(tip[..., 0], tip[..., 1])
    phi = 2.0 * np.arctan2(rho, tip[..., 2])
    with np.errstate(divide="ignore"):
        radius = np.where(phi > 0, length / phi, np.inf)
    return radius, np.arctan2(tip[..., 1], tip[..., 0])


@dataclass
class PhotocellFit:
    law: discs.PhotocellLaw
    rig_law: discs.PhotocellLaw | None
    samples: int
    initial: tuple[float, float]          # (start_s, stop_s) of the initial state
    truth_source: str
    rmse: dict[str, dict[str, float]]     # {"fitted"|"rig": {"radius_m", "turning_rad"}}

    def params(self) -> dict[str, float]:
        """The law as the rig's geometry keys (what a calibration's ``params`` hold)."""
        return {key: float(getattr(self.law, name))
                for name, key in discs.PhotocellLaw.KEYS.items()}

    def to_json(self) -> dict[str, Any]:
        return {"constants": self.params(),
                "rig_constants": None if self.rig_law is None else {
                    key: float(getattr(self.rig_law, name))
                    for name, key in discs.PhotocellLaw.KEYS.items()},
                "samples": self.samples, "initial_state_s": list(self.initial),
                "truth_source": self.truth_source, "rmse": self.rmse}


def _rmse(estimate, truth) -> float:
    d = np.asarray(estimate, float) - np.asarray(truth, float)
    d = d[np.isfinite(d)]
    return float(np.sqrt(np.mean(d**2))) if d.size else math.nan


def fit_law(v3, v4, radius, turning, initial) -> discs.PhotocellLaw:
    """Eqs 7-10's constants from photocell voltages and tracked (R, alpha), arrays (n,).

    initial : boolean mask (n,) of the initial-state samples (R0, alpha0 are their means).
    """
    v3, v4, radius, turning = (np.asarray(a, float) for a in (v3, v4, radius, turning))
    initial = np.asarray(initial, bool)
    if not initial.any():
        raise BadInput("no samples in the initial state: cannot set R0 and alpha0")
    r0 = float(np.nanmean(radius[initial]))
    alpha0 = float(np.nanmean(turning[initial]))
    if not (np.isfinite(r0) and r0 > 0):
        raise BadInput(f"the initial curve radius is {r0:g} m: the tracker saw a straight or "
                       "unknown body")
    if not (np.isfinite(alpha0) and alpha0 != 0):
        raise BadInput("the initial turning angle is 0: eq 10 needs alpha0 != 0 (the "
                       "turning at the initial state)")
    vb = discs.bending_signal(v3, v4)
    vt = discs.turning_signal(v3, v4)
    valid = np.abs(turning) <= VALID_TURNING_RAD
    try:
        vb0, beta_b = discs.fit_signal_law(vb, radius, r0)
        vt0, beta_t = discs.fit_signal_law(vt[valid], turning[valid], alpha0)
    except ValueError as exc:
        raise BadInput(f"cannot fit eqs 7-10: {exc} (did the robot move? record a sweep with "
                       "softlab record-contact --sweep-only)") from None
    return discs.PhotocellLaw(r0, alpha0, vb0, beta_b, vt0, beta_t)


def fit_recording(samples, radius, turning, phases, geometry, samples_count: int,
                  truth_source: str, initial_s: float | None = None) -> PhotocellFit:
    """Eqs 7-10 fitted to one recording's columns (the module docstring).

    samples : {"t", "photocell3", "photocell4": ndarray (n,)}; radius, turning : ndarray (n,),
    the tracked R (m) and alpha (rad); phases : [(t, info)] of the session's ``phase`` events
    (the initial state is the ``settle`` phase, else the first ``initial_s`` s, 1 s by default);
    geometry : the rig's geometry table (the rig's constants, when it has them).
    """
    t = samples["t"]
    window = None
    if initial_s is None:
        for k, (start, info) in enumerate(phases):
            if info.get("name") == "settle":
                stop = phases[k + 1][0] if k + 1 < len(phases) else math.inf
                window = (float(start), float(stop))
                break
    if window is None:
        window = (float(t[0]), float(t[0]) + float(initial_s or 1.0))
    initial = (t >= window[0]) & (t < window[1])
    law = fit_law(samples["photocell3"], samples["photocell4"], radius, turning, initial)
    try:
        rig_law = discs.PhotocellLaw.from_geometry(geometry)
    except KeyError:
        rig_law = None
    rmse = {}
    for name, which in (("fitted", law), ("rig", rig_law)):
        if which is None:
            continue
        r_est, a_est = which.pcc_from_voltages(samples["photocell3"], samples["photocell4"])
        valid = np.abs(turning) <= VALID_TURNING_RAD
        rmse[name] = {"radius_m": _rmse(r_est, radius),
                      "turning_rad": _rmse(a_est[valid], turning[valid])}
    return PhotocellFit(law, rig_law, int(samples_count), window, truth_source, rmse)


__all__ = ["PhotocellFit", "fit_law", "fit_recording", "pcc_from_tip"]
