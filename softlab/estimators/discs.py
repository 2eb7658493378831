"""``discs``: Squishy's free-space pose from its photocells and pressure (Squishy, sec. III).

Photocells 3 and 4 give the bending and turning signals (eqs 5-6), hence the curve radius R and
the turning angle alpha (eqs 8 and 10, with the constants of the rig's ``[geometry]`` or of a
calibration), hence the disc centres O2..O4 on the arc (eqs 1-4); the chamber pressure gives the
diameter of the free discs (eq 11). Valid in free space only: during a contact the body leaves
the PCC shape (the paper says so, and so does the simulator).

``points`` are the centres of discs 2-4 with ``point_names`` ``disc2``..``disc4``, matching the
truth channels ``disc2_x``... The paper reports mean errors of 0.174, 0.227 and 0.237 cm for O2,
O3 and O4 (:func:`disc_errors` computes the same figures).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from softlab.errors import BadInput
from softlab.estimators import Estimate
from softlab.models import discs

NEEDED = ("photocell3", "photocell4", "chamber_pressure")
FLAG_NAMES = {
    1: "turning beyond the 12 deg validity of eqs 7-10",
    2: "photocell voltages outside eqs 5-6 (no solution)",
    4: "pressure outside the operating range 6.89-20.68 kPa",
}
OPERATING_PRESSURE_PA = (6894.757 * 0.98, 20684.271 * 1.02)


def law_for(rig, calibration=None) -> discs.PhotocellLaw:
    """The eqs 7-10 constants: a calibration's (``params`` with the rig's geometry keys, or a
    mapping) over the rig's."""
    overrides = None
    if calibration is not None:
        overrides = calibration if isinstance(calibration, Mapping) else getattr(
            calibration, "params", None)
        if overrides is not None and not isinstance(overrides, Mapping):
            overrides = None
    try:
        return discs.PhotocellLaw.from_geometry(rig.geometry, overrides)
    except KeyError as exc:
        raise BadInput(f"rig '{rig.name}' has no geometry key {exc} that the discs model needs "
                       f"(eqs 7-10: {', '.join(discs.PhotocellLaw.KEYS.values())})") from None


def estimate(rig, samples: Mapping[str, np.ndarray], calibration=None) -> Estimate:
    """Disc centres, bending radius and turning angle of every sample.

    samples : {channel: ndarray (n,)}   photocell3, photocell4 (V), chamber_pressure (Pa)
    returns : Estimate with params curve_radius (m), turning_angle (rad), bending_angle (rad, of
              the tip from the base), disc_diameter (m, discs 2-3); points (n, 3, 3) for discs
              2-4; tip (n, 3) the centre of disc 4
    """
    missing = [name for name in NEEDED if name not in samples]
    if missing:
        raise BadInput(f"the discs model needs channel(s) {', '.join(missing)} (rig "
                       f"'{rig.name}' recordings of Squishy have them)")
    for key in ("length_m", "disc_count"):
        if key not in rig.geometry:
            raise BadInput(f"rig '{rig.name}' has no geometry key '{key}' that the discs model "
                           "needs")
    law = law_for(rig, calibration)
    g = rig.geometry
    length = float(g["length_m"])
    n_discs = int(g["disc_count"])
    v3 = np.asarray(samples["photocell3"], dtype=float)
    v4 = np.asarray(samples["photocell4"], dtype=float)
    pressure = np.asarray(samples["chamber_pressure"], dtype=float)
    radius, turning = law.pcc_from_voltages(v3, v4)
    centres = discs.disc_centres(radius, turning, length, n_discs)
    diameter = discs.disc_diameter(pressure, float(g.get("disc_diameter_m", 0.05)),
                                   float(g.get("disc_diameter_slope_m_per_pa", 3e-8)),
                                   float(g.get("disc_diameter_curvature_m_per_pa2", 1e-11)))
    flags = np.zeros(len(v3), dtype=np.int64)
    limit = float(g.get("max_turning_angle_rad", np.radians(12.0)))
    flags |= np.where(np.abs(turning) > limit, 1, 0)
    flags |= np.where(~np.isfinite(radius) | ~np.isfinite(turning), 2, 0)
    lo, hi = OPERATING_PRESSURE_PA
    flags |= np.where((pressure < lo) | (pressure > hi), 4, 0)
    return Estimate(
        model="discs",
        params={"curve_radius": radius, "turning_angle": turning,
                "bending_angle": length / radius, "disc_diameter": diameter},
        tip=centres[:, -1],
        points=centres[:, 1:],
        point_names=[f"disc{i}" for i in range(2, n_discs + 1)],
        flags=flags,
        flag_names=dict(FLAG_NAMES),
    )


def disc_errors(est: Estimate, truth: Mapping[str, np.ndarray], rows=None) -> dict[str, float]:
    """Mean distance (m) between estimated and tracked centres of each point, paper Fig. 8.

    truth : {"disc2_x": ndarray (n,), ...}; rows without a tracker reading (NaN) are skipped.
    rows  : optional boolean mask (n,) of the samples to score (e.g. free space only)
    """
    out = {}
    for j, name in enumerate(est.point_names):
        tracked = np.column_stack([np.asarray(truth[f"{name}_{a}"], dtype=float)
                                   for a in "xyz"])
        error = np.linalg.norm(est.points[:, j] - tracked, axis=1)
        keep = np.isfinite(error) if rows is None else np.isfinite(error) & rows
        out[name] = float(np.mean(error[keep])) if np.any(keep) else float("nan")
    return out
