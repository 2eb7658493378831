"""Physics of the simulated ``isupport`` board (seed 002): McKibben pressures, shape, strips.

Chain, per sample (vectorized over the samples of a batch):

1. **Valves.** ``t<p1>,<p2>,<p3>`` sets each McKibben's target gauge pressure in Pa (integers,
   within the rig's ``pressure_pa`` limits); each pressure follows its target through a
   first-order lag (the actuator's ``time_constant_s``), integrated exactly.
2. **Shape.** Pressurizing McKibben ``i`` lengthens its line by ``extension_m * p_i / p_supply``
   (linear; the rig's ``supply_pressure_pa``). The three lines, at the actuators' angles and
   radius, fix one constant-curvature arc (``softlab.models.cc``): one actuator bends the module
   away from itself, all three extend it. The module obeys the arc exactly (no gravity, no
   twist), so any estimation error left comes from the sensors.
3. **Strips.** Each strip's path ``s = ell (1 - kappa r cos(a - phi))`` at its angle and radius;
   its strain ``s / rest_length - 1`` (plain strips rest at the module's length, pre-stretched
   ones at ``prestretched_rest_length_m``) is clipped at 0: a strip whose path is shorter than
   its rest length is slack and reads as unstrained. The resistance follows the simulated
   Electrolycra of :mod:`softlab.device.sim.tensile` (Table I's load curve with hysteresis, a
   viscoelastic overshoot, per-strip variability fixed by ``unit``), then the 12 ohm divider
   and the ADC of the rig's conversion, with noise.
4. **Ground truth** (Vicon-like): the tip, and every strip's path length (slack or not), in m.
"""

from __future__ import annotations

import numpy as np

from softlab.device.sim.board import Plant, WireChannel
from softlab.device.sim.tensile import (
    TEXTILE_NOISE,
    Electrolycra,
    Material,
    divider_readout,
    unit_constants,
)
from softlab.models import cc
from softlab.rigs import Rig


class ISupport(Plant):
    firmware = "sim-isupport-1.0.0"

    def __init__(self, rig: Rig, rng: np.random.Generator, noise: float = 1.0, unit: int = 0):
        super().__init__(rig, rng, noise)
        g = rig.geometry
        self.length0 = float(rig.geometry_value("length_m"))
        self.supply = float(rig.geometry_value("supply_pressure_pa"))
        acts = [a for a in rig.actuators if a.kind == "pressure"]
        strips = [c for c in rig.channels if c.kind == "resistance"]
        if len(acts) != 3 or not strips:
            raise ValueError("the isupport simulator needs 3 pressure actuators and strips")
        self.act_angles = np.array([a.angle_rad for a in acts])
        self.act_radius = np.array([a.radius_m for a in acts])
        self.tau = np.array([float(a.parameter("time_constant_s")) for a in acts])
        self.extension = np.array([float(a.parameter("extension_m")) for a in acts])
        self.p_max = np.array([a.limits["pressure_pa"][1] for a in acts])
        self.strip_angles = np.array([c.angle_rad for c in strips])
        self.strip_radius = np.array([c.radius_m for c in strips])
        plain = float(g.get("plain_rest_length_m", self.length0))
        pre = float(rig.geometry_value("prestretched_rest_length_m"))
        self.rest = np.array([pre if c.name.startswith("prestretched") else plain
                              for c in strips])
        self.conversions = [c.conversion for c in strips]
        nominal = float(rig.geometry_value("strip_resistance_ohm_per_m")) * self.rest
        gain, self.r0 = unit_constants(unit, 0x15A0, len(strips), nominal)
        self.material = Electrolycra(Material.from_geometry(rig.geometry), gain)
        self.pressure = np.zeros(3)
        self.command = np.zeros(3)
        names = [*rig.channel_names, *rig.truth_names]
        if names[: len(strips)] != [c.name for c in strips]:
            raise ValueError("the isupport rig must list its strips as its channels")
        formats = ["%.5f"] * len(strips) + ["%.6f"] * len(rig.truth)
        self._channels = tuple(WireChannel(n, rig.channel(n).unit, f)
                               for n, f in zip(names, formats, strict=True))
        self._truth_names = rig.truth_names


    # --- commands -------------------------------------------------------------------------------
    def targets(self, values):
        if len(values) != 3:
            return 2
        p = np.asarray(values, dtype=float)
        if np.any(p < 0) or np.any(p > self.p_max):
            return 3
        self.command = p
        return None

    def stop(self):
        """Stop-all and the watchdog vent every actuator."""
        self.command = np.zeros(3)

    @property
    def moving(self) -> bool:
        return bool(np.any(self.command > 0) or np.any(self.pressure > 1.0))

    # --- physics --------------------------------------------------------------------------------
    def _pressures(self, times: np.ndarray) -> np.ndarray:
        since = (times - self.t)[:, None]
        p = self.command + (self.pressure - self.command) * np.exp(-since / self.tau)
        if len(times):
            self.pressure = p[-1].copy()
        return p

    def shape(self, pressure: np.ndarray):
        """(kappa, phi, ell) from pressures (n, 3), Pa."""
        lines = self.length0 + self.extension * np.clip(pressure, 0.0, None) / self.supply
        return cc.config_from_lengths(lines, self.act_radius, self.act_angles)

    def advance(self, t: float) -> None:
        if t > self.t:
            self.outputs(np.array([t]), readout=False)

    def outputs(self, times: np.ndarray, readout: bool = True) -> np.ndarray:
        times = np.asarray(times, dtype=float)
        dt = np.diff(times, prepend=self.t)
        pressure = self._pressures(times)
        if len(times):
            self.t = max(self.t, float(times[-1]))
        kappa, phi, ell = self.shape(pressure)
        paths = cc.lengths_from_config(kappa, phi, ell, self.strip_radius, self.strip_angles)
        strain = paths / self.rest - 1.0
        x = self.material.ratio(strain, dt)
        if not readout:
            return np.empty((len(times), 0))
        r = self.r0 * x
        if self.noise:
            r = r * (1.0 + self.rng.normal(0.0, TEXTILE_NOISE * self.noise, r.shape))
        reported = np.column_stack([divider_readout(r[:, j], conv, self.rng, self.noise)
                                    for j, conv in enumerate(self.conversions)])
        tip = cc.tip(kappa, phi, ell)
        truth = {"tip_x": tip[:, 0], "tip_y": tip[:, 1], "tip_z": tip[:, 2]}
        for j, c in enumerate(self.rig.channels):
            if c.kind == "resistance":
                truth[_truth_name(c.name)] = paths[:, j]
        return np.column_stack([reported, *(truth[n] for n in self._truth_names)])


def _truth_name(channel: str) -> str:
    """plain_strip1 -> plain_strip_length1, prestretched_strip2 -> prestretched_strip_length2."""
    stem = channel.rstrip("0123456789")
    return f"{stem}_length{channel[len(stem):]}"
