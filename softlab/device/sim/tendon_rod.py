"""The generic tendon-driven rod twin (``simulator = "tendon-rod"``): a lab's own arm.

Any rig file that describes a hanging, tendon-driven soft arm with stretch sensors (its
geometry, its tendons' routing and motors, its sensors' placement and material, the tracker's
truth channels) is simulated by the physics of :mod:`softlab.device.sim.sperling_arm` — the
extensible Kirchhoff rod of the mechanics core (:mod:`softlab.device.sim.rod`) under gravity,
two or more straight tendons at one radius with series stiffness and capstan friction in their
tubes, conductive-rubber stretch sensors with hysteresis, Mullins softening and drift, dividers
and 10-bit ADCs, the unit's own geometry errors — reading every number from the rig file (none
from the thesis). ``sim://./my-arm.toml`` works without code; the rod table for a new geometry
is computed once (a few seconds) and cached (:mod:`softlab.device.sim.tables`).

The keys it reads are listed in :data:`GEOMETRY_KEYS`, :data:`TENDON_KEYS` and
:data:`SENSOR_KEYS` (docs/rigs.md, "Your own tendon arm", with an example rig); a rig file
missing any is refused in one line that names every missing key.
"""

from __future__ import annotations

import numpy as np

from softlab.device.sim.sperling_arm import SperlingArm
from softlab.errors import RigError
from softlab.rigs import Rig

#: [geometry] keys the twin needs (the ``unit_*`` sizes and ``mounting_angle_rad`` are optional)
GEOMETRY_KEYS = (
    "length_m",                          # undeformed backbone length
    "diameter_m",                        # body diameter (a solid round section)
    "youngs_modulus_pa",                 # effective modulus of the body with its tubes
    "mass_per_length_kg_per_m",          # for gravity (hanging unless mounting_angle_rad)
    "sensor_rest_length_m",              # the stretch sensors' unstretched length
    "sensor_resistance_ohm_per_m",       # their material: resistance per length ...
    "sensor_gauge_ratio",                # ... and R = R0 (1 + g1 e + g2 e^2): g1 ...
    "sensor_gauge_quadratic_ratio",      # ... and g2
)
#: each ``tendon-motor`` actuator's ``parameters`` (plus its ``angle_rad`` and ``radius_m``)
TENDON_KEYS = ("counts_per_rev", "spool_radius_m", "max_speed_rad_per_s", "time_constant_s",
               "stop_travel_m", "tendon_stiffness_n_per_m", "tube_friction_ratio",
               "tube_wrap_angle_rad")
#: each ``resistance`` channel: its placement and its divider
SENSOR_KEYS = ("angle_rad", "radius_m", "conversion.r_fixed_ohm", "conversion.v_in_v",
               "conversion.adc_bits")


def missing_keys(rig: Rig) -> list[str]:
    """Every key the twin needs that ``rig`` lacks, named as a person would look for it."""
    g = rig.geometry
    missing = [f"[geometry] {k}" for k in GEOMETRY_KEYS if k not in g]
    tendons = [a for a in rig.actuators if a.kind == "tendon-motor"]
    if not tendons:
        missing.append("[[actuators]] of kind 'tendon-motor'")
    for a in tendons:
        for where in ("angle_rad", "radius_m"):
            if getattr(a, where) is None:
                missing.append(f"actuator '{a.name}' {where}")
        params = a.parameters or {}
        missing += [f"actuator '{a.name}' parameters.{k}" for k in TENDON_KEYS if k not in params]
    sensors = [c for c in rig.channels if c.kind == "resistance"]
    if not sensors:
        missing.append("[[channels]] of kind 'resistance' (stretch sensors)")
    for c in sensors:
        for key in SENSOR_KEYS:
            if key.startswith("conversion."):
                conv = c.conversion or {}
                if conv.get("type") != "divider" or conv.get(key.partition(".")[2]) is None:
                    missing.append(f"channel '{c.name}' {key} (a 'divider')")
            elif getattr(c, key) is None:
                missing.append(f"channel '{c.name}' {key}")
    return missing


class TendonRod(SperlingArm):
    """The sperling-arm's physics, every number from the rig file."""

    firmware = "sim-tendon-rod-1.0.0"

    def __init__(self, rig: Rig, rng: np.random.Generator, noise: float = 1.0, unit: int = 0):
        missing = missing_keys(rig)
        if missing:
            raise RigError(f"rig '{rig.name}' ({rig.path or 'no file'}): the tendon-rod "
                           f"simulator needs {'; '.join(missing)} (docs/rigs.md)")
        super().__init__(rig, rng, noise, unit)

    @staticmethod
    def sensor_material(rig: Rig) -> tuple[float, float, float]:
        g = rig.geometry
        return (float(g["sensor_resistance_ohm_per_m"]), float(g["sensor_gauge_ratio"]),
                float(g["sensor_gauge_quadratic_ratio"]))


__all__ = ["GEOMETRY_KEYS", "SENSOR_KEYS", "TENDON_KEYS", "TendonRod", "missing_keys"]
