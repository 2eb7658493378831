"""The ``rod`` estimator: the clamped elastica, and its tip loads, that match M1, M2 and alpha.

The same three readings as ``lvpcc`` and ``poly`` (two string pots and the tip IMU measure the
centre line's heading at ``P1 h``, ``(1 - P2) h`` and ``h``), put through a physical shape
family instead of a geometric one: :func:`softlab.models.rod.estimate` finds, per sample, the
tip force and moment (per unit bending stiffness) of a clamped planar elastic rod with exactly
those headings, and :func:`softlab.models.rod.backbone` gives its centre line at the markers.

From the rig file (``data/rigs/lvpcc-joint.toml``, the block "rod estimator"):

* ``rod_unit_bend_moment_nm`` (optional): ``EI / h`` (the tip moment bending the joint by
  1 rad, the simulator's convention for its stiffness); the loads are then also recorded in N and
  N m (``tip_force_x``, ``tip_force_y``, ``tip_moment``). Without it only the loads per unit
  stiffness are (``tip_force_x_per_ei`` 1/m^2, ``tip_force_y_per_ei``, ``tip_moment_per_ei``
  1/m): the shape does not depend on ``EI`` for tip loads.
* ``rod_mass_per_length_kg_per_m`` and ``rod_gravity_angle_rad`` (optional, with the stiffness):
  the rod's own weight, ``w / EI = mass_per_length g / EI`` along the gravity direction. 0 or
  absent: no gravity.
* ``rod_stiffness_ripple_ratio`` and ``rod_stiffness_ripple_count`` (optional, from a bending
  test of the joint): the bending stiffness ripples along the bellows,
  ``EI(s) = EI (1 + ripple cos(2 pi n s / h))``; the fit then uses that profile (loads per unit
  mean-line ``EI``). Absent: a uniform rod. The estimator never reads the simulator's own keys
  (``stiffness_ripple_ratio``, ``bellows_count``, ...): what it knows of the joint is what a lab
  would measure and write in this block.
* Each channel's ``noise``: a weak Tikhonov term toward zero loads, sized so that a load of
  ``LOAD_SCALE`` (dimensionless ``F h^2 / EI``) costs as much as one noise standard deviation of
  misfit, keeps the fit off the far branches that noise alone would call for (a nearly straight
  joint "explained" by 400 N of axial force); ``residual`` is then flagged beyond 3 noise
  standard deviations of misfit. And the readings are regularized toward the previous samples
  (:func:`softlab.models.rod.smooth_readings`: a causal mean over ``SMOOTHING_WINDOW`` samples
  where the sample agrees with it within that noise, chi^2 gate at 99 %); a rig without noise
  figures gets the exact per-sample fit. ``smoothed`` (0/1) records which samples took it.

Flags: ``residual`` (no elastica matches the readings: the least-squares shape), ``ill_conditioned``
(a load the readings barely observe, e.g. the axial force of a straight joint; the shape is still
fitted), ``restarted`` (solved from the previous sample's loads), ``invalid`` (a reading not
finite: NaN outputs), ``fold`` (the fitted curvature toward the sensors reaches ``1 / r``).
"""

from __future__ import annotations

import numpy as np

from softlab.errors import BadInput
from softlab.estimators import Estimate, expected_samples
from softlab.estimators._rig import column, planar_points, planar_sensors, planar_to_points
from softlab.models import rod

MODEL = "rod"
GRAVITY_M_PER_S2 = 9.80665
SMOOTHING_WINDOW = rod.SMOOTHING_WINDOW
#: Dimensionless load (kappa0 h, F h^2 / EI) that the noise-sized Tikhonov term toward zero
#: loads weighs like one noise standard deviation of misfit. The rig's loads stay below ~3
#: (first buckling: 2.5); noisy readings of a nearly straight or S-shaped joint otherwise send
#: the axial force to ~50 (400 N). 20 costs ~4 um of bias on exact readings (benchmark).
LOAD_SCALE = 20.0
FLAG_NAMES = {rod.RESIDUAL: "residual", rod.ILL_CONDITIONED: "ill_conditioned",
              rod.RESTARTED: "restarted", rod.INVALID: "invalid", rod.FOLD: "fold"}


def rig_physics(rig) -> dict:
    """What the rig file says about the rod: stiffness, gravity, stiffness profile, noise."""
    g = rig.geometry
    unit = g.get("rod_unit_bend_moment_nm")
    mass = float(g.get("rod_mass_per_length_kg_per_m", 0.0) or 0.0)
    out = {"stiffness": None if unit is None else float(unit) * float(g["length_m"]),
           "w_over_ei": None, "gravity_angle": None, "profile": None}
    if out["stiffness"] is not None and not out["stiffness"] > 0:
        raise BadInput(f"rig '{rig.name}': rod_unit_bend_moment_nm must be positive")
    if mass:
        if out["stiffness"] is None or "rod_gravity_angle_rad" not in g:
            raise BadInput(f"model '{MODEL}' on rig '{rig.name}': rod_mass_per_length_kg_per_m "
                           "needs rod_unit_bend_moment_nm and rod_gravity_angle_rad")
        out["w_over_ei"] = mass * GRAVITY_M_PER_S2 / out["stiffness"]
        out["gravity_angle"] = float(g["rod_gravity_angle_rad"])
    ripple = float(g.get("rod_stiffness_ripple_ratio", 0.0) or 0.0)
    if ripple:
        count = float(g.get("rod_stiffness_ripple_count", 4.0))

        def profile(sigma, ripple=ripple, count=count):
            return 1.0 + ripple * np.cos(2.0 * np.pi * count * np.asarray(sigma))

        out["profile"] = profile
    return out


def estimate(rig, samples, calibration=None) -> Estimate:
    """Elastica estimates of every sample of a planar two-sensor rig (module docstring)."""
    sensors = planar_sensors(rig, MODEL)
    names, fractions = planar_points(rig, MODEL, sensors.length)
    h, r = sensors.length, sensors.offset
    p1, p2 = sensors.fraction1, sensors.fraction2
    if abs(p1 + p2 - 1.0) < 0.02:
        raise BadInput(f"model '{MODEL}' does not apply to rig '{rig.name}': its sensors end at "
                       f"nearly the same point (P1 + P2 = {p1 + p2:g}), so only two headings "
                       "are measured; use --model lvpcc")
    physics = rig_physics(rig)
    m1 = column(samples, sensors.base_length.name, MODEL)
    m2 = column(samples, sensors.tip_length.name, MODEL)
    alpha = column(samples, sensors.tip_angle.name, MODEL)
    noise = [float(c.noise or 0.0) for c in (sensors.base_length, sensors.tip_length,
                                             sensors.tip_angle)]
    smoothed = np.zeros(m1.shape, bool)
    weight, residual_tol = 0.0, None
    if all(v > 0 for v in noise):
        covariance = rod.reading_covariance(*noise, r)
        m1, m2, alpha, smoothed = rod.smooth_readings(m1, m2, alpha, h, r, p1, p2,
                                                      covariance=covariance,
                                                      window=SMOOTHING_WINDOW)
        spread = float(np.sqrt(np.trace(covariance)))     # rad: the readings' noise
        weight = spread / LOAD_SCALE
        residual_tol = 3.0 * spread
    try:                                  # the compiled kernel, for a long file
        rod.expect(max(len(m1), expected_samples()))
    except (ImportError, ValueError) as exc:   # SOFTLAB_ROD_KERNEL asking for what is not there
        raise BadInput(f"model '{MODEL}': {exc}") from None
    result = rod.estimate(m1, m2, alpha, h, r, p1, p2, w_over_ei=physics["w_over_ei"],
                          gravity_angle=physics["gravity_angle"], profile=physics["profile"],
                          prior_weight=weight, residual_tol=residual_tol)
    xy = rod.backbone(result, h, np.append(fractions, 1.0), profile=physics["profile"])
    params = {"tip_force_x_per_ei": result.fx, "tip_force_y_per_ei": result.fy,
              "tip_moment_per_ei": result.m, "base_moment_per_ei": result.kappa0}
    if physics["stiffness"] is not None:
        ei = physics["stiffness"]
        params.update({"tip_force_x": result.fx * ei, "tip_force_y": result.fy * ei,
                       "tip_moment": result.m * ei})
    params.update({"residual": result.residual, "smoothed": smoothed.astype(float),
                   "alpha": alpha})
    out = Estimate(MODEL, params, planar_to_points(xy[:, -1]), planar_to_points(xy[:, :-1]),
                   names, result.flags, dict(FLAG_NAMES))
    gravity = "" if physics["w_over_ei"] is None else ", with its own weight"
    out.source = (f"string pots {sensors.base_length.name}, {sensors.tip_length.name} and tip "
                  f"angle {sensors.tip_angle.name} (clamped elastica{gravity})")
    return out
