"""Physics of the simulated ``isupport`` board (Maselli et al.): McKibben forces on a rod, strips.

Independent of ``softlab.models.cc`` (the estimator it tests). Chain, per sample (vectorized over
the samples of a batch):

1. **Valves.** ``t<p1>,<p2>,<p3>`` sets each McKibben's target gauge pressure in Pa (integers,
   within the rig's ``pressure_pa`` limits); each pressure follows its target through a
   first-order lag (the actuator's ``time_constant_s``), integrated exactly.
2. **McKibben actuators** (:func:`mckibben_force`): Tondu & Lopez (2000), the Chou & Hannaford
   (1996) force of a braided muscle, ``F = pi r0^2 P (a (1 - c)^2 - b)``, ``a = 3 / tan^2(a0)``,
   ``b = 1 / sin^2(a0)``, ``c`` the contraction ratio (negative when it elongates). The module's
   are extensors (braid angle ``a0`` above 54.7 deg): ``F < 0``, they push, the more the less
   they are elongated. Each runs in its slot from the base plate to the tip plate.
3. **Module** (:class:`Module`): a clamped, extensible Kirchhoff rod (silicone body, ``EI``,
   ``GJ = EI / 1.3``, ``EA``) hanging under gravity (the base plate up, ``+z`` down: assumed, as the
   arm hangs from the shoulder). The actuators are internal: a body-frame moment
   ``sum_i F_i r_i x e3`` and an axial force ``sum_i F_i`` on every section (a straight tendon's
   statics, Rucker & Webster 2011), plus the moment of the weight beyond each section. Solved
   per batch by fixed-point iteration: shape -> each actuator's length along its slot -> its
   force -> shape, warm-started from the previous batch. Its own weight bends and stretches the
   module, so the shape is not a constant-curvature arc.
4. **Strips.** Each strip's path is the surface curve at its angle and radius:
   ``int ((1 + e) + u_x y - u_y x) ds``, at the unit's own angle and radius and from its own
   rest length (each within the rig's ``unit_*`` sizes of the rig file's, drawn from ``unit``:
   :func:`strip_unit_errors`; the estimators read the rig file's). Its strain
   ``path / rest_length - 1`` (plain strips rest at the module's length, pre-stretched ones at
   ``prestretched_rest_length_m``) is clipped at 0: a strip whose path is shorter than its rest
   length is slack and reads as unstrained.
   The resistance follows the simulated Electrolycra of :mod:`softlab.device.sim.tensile`, then
   the 12 ohm divider and the ADC of the rig's conversion, with noise.
5. **Ground truth** (Vicon-like): the tip, and every strip's path length (slack or not), in m.

The rig's ``extension_m`` actuator parameter is not used: the McKibben and the module set the
extension (docs/simulators.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softlab.device.sim.board import Plant, WireChannel
from softlab.device.sim.squishy import integrate_backbone
from softlab.device.sim.tensile import (
    TEXTILE_NOISE,
    Electrolycra,
    Material,
    divider_readout,
    unit_constants,
)
from softlab.rigs import Rig

SEGMENTS = 20             # rod segments
ITERATIONS = 10           # fixed-point steps per batch (warm-started)
GRAVITY_M_PER_S2 = 9.81


def mckibben_force(pressure, contraction, radius, braid_angle):
    """Tondu-Lopez / Chou-Hannaford McKibben force (N, > 0 pulls), shapes broadcast.

    pressure : Pa gauge; contraction : (l0 - l) / l0 (negative: elongated); radius : m, the
    muscle's initial radius r0; braid_angle : rad, a0.
    """
    a = 3.0 / np.tan(braid_angle) ** 2
    b = 1.0 / np.sin(braid_angle) ** 2
    return np.pi * radius**2 * pressure * (a * (1.0 - contraction) ** 2 - b)


#: A unit's strip errors: name -> the rig's size key (uniform in +- the size; 0 when absent).
STRIP_UNIT_ERRORS = {"rest": "unit_placement_error_m", "angle": "unit_angle_error_rad",
                     "radius": "unit_radius_error_ratio"}


def strip_unit_errors(rig: Rig, unit: int, m: int, noise: float = 1.0) -> dict[str, np.ndarray]:
    """One unit's strip errors (m each: rest length m, angle rad, radius ratio), uniform in +-
    the rig's ``unit_*`` sizes, drawn from the unit number (not the noise seed), x ``noise``."""
    rng = np.random.default_rng([unit, 0x15A1])
    g = rig.geometry
    return {name: rng.uniform(-1.0, 1.0, m) * float(g.get(size, 0.0)) * float(noise)
            for name, size in STRIP_UNIT_ERRORS.items()}


@dataclass(frozen=True)
class Module:
    length: float
    stiffness: float         # EI, N m^2
    axial: float             # EA, N
    mass: float              # kg/m
    offsets: np.ndarray      # (3, 2) actuator (x, y) in the body frame, m
    muscle_radius: float     # r0, m
    braid_angle: float       # a0, rad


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
        nominal_angles = np.array([c.angle_rad for c in strips])
        nominal_radius = np.array([c.radius_m for c in strips])
        plain = float(g.get("plain_rest_length_m", self.length0))
        pre = float(rig.geometry_value("prestretched_rest_length_m"))
        nominal_rest = np.array([pre if c.name.startswith("prestretched") else plain
                                 for c in strips])
        # The unit's strips are not exactly where the rig file says (which the estimators
        # read): each one's rest length, angle and radius (attachment) within the rig's unit_*
        # sizes, drawn from the unit, x noise (docs/simulators.md).
        errors = strip_unit_errors(rig, unit, len(strips), noise)
        self.strip_angles = nominal_angles + errors["angle"]
        self.strip_radius = nominal_radius * (1.0 + errors["radius"])
        self.rest = nominal_rest + errors["rest"]
        self.conversions = [c.conversion for c in strips]
        nominal = float(rig.geometry_value("strip_resistance_ohm_per_m")) * nominal_rest
        gain, self.r0 = unit_constants(unit, 0x15A0, len(strips), nominal)
        self.unit_constants = {
            "strip strain gain": (np.ones(len(strips)), gain, "ratio"),
            "strip R0": (np.asarray(nominal, float), self.r0, "ohm"),
            "strip rest length": (nominal_rest, self.rest, "m"),
            "strip angle": (nominal_angles, self.strip_angles, "rad"),
            "strip radius": (nominal_radius, self.strip_radius, "m"),
        }
        self.material = Electrolycra(Material.from_geometry(rig.geometry), gain)
        modulus = float(g["module_modulus_pa"]) * float(g["module_section_fraction_ratio"])
        diameter = float(g["diameter_m"])
        self.module = Module(
            length=self.length0, stiffness=modulus * np.pi * diameter**4 / 64.0,
            axial=modulus * np.pi * diameter**2 / 4.0,
            mass=float(g["module_mass_kg"]) / self.length0,
            offsets=self.act_radius[:, None] * np.column_stack([np.cos(self.act_angles),
                                                                np.sin(self.act_angles)]),
            muscle_radius=float(g["mckibben_radius_m"]),
            braid_angle=float(g["mckibben_braid_angle_rad"]))
        self.strip_offsets = self.strip_radius[:, None] * np.column_stack(
            [np.cos(self.strip_angles), np.sin(self.strip_angles)])
        self.pressure = np.zeros(3)
        self.command = np.zeros(3)
        self._guess = None           # the last sample's shape (a warm start)
        names = [*rig.channel_names, *rig.truth_names]
        if names[: len(strips)] != [c.name for c in strips]:
            raise ValueError("the isupport rig must list its strips as its channels")
        formats = ["%.5f"] * len(strips) + ["%.6f"] * len(rig.truth)
        self._channels = tuple(WireChannel(n, rig.channel(n).unit, f)
                               for n, f in zip(names, formats, strict=True))
        self._truth_names = rig.truth_names


    # --- commands -------------------------------------------------------------------------------

    def describe(self) -> dict:
        """The unit's own constants against the rig file: name -> (nominal, actual, unit)."""
        return dict(self.unit_constants)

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

    def shape(self, pressure: np.ndarray, guess=None):
        """The module at pressures (n, 3) Pa: body-frame curvature (n, N, 3) per unit of
        undeformed length, axial stretch 1 + e (n,), frames (n, N + 1, 3, 3), points
        (n, N + 1, 3) m, the actuators' forces (n, 3) N. ``guess``: a previous (u, stretch)."""
        m = self.module
        n = len(pressure)
        step = m.length / SEGMENTS
        p = np.clip(pressure, 0.0, None)
        if guess is None:
            u, stretch = np.zeros((n, SEGMENTS, 3)), np.ones(n)
        else:
            u = np.broadcast_to(guess[0], (n, SEGMENTS, 3)).copy()
            stretch = np.broadcast_to(guess[1], (n,)).copy()
        base = np.broadcast_to(np.eye(3), (n, 3, 3))
        ox, oy = m.offsets[:, 0], m.offsets[:, 1]
        weight = GRAVITY_M_PER_S2 * m.mass * step
        hang = 0.5 * GRAVITY_M_PER_S2 * m.mass * m.length   # the weight's mean tension
        for _ in range(ITERATIONS):
            # each actuator's length along its slot, hence its force (Tondu-Lopez)
            slot = self._paths(u, stretch, m.offsets)
            force = mckibben_force(p, 1.0 - slot / m.length, m.muscle_radius, m.braid_angle)
            new_stretch = 1.0 + (hang - force.sum(axis=1)) / m.axial
            frames, points = integrate_backbone(u, base, step)
            points = points * stretch[:, None, None]      # uniform stretch: exact
            # the weight beyond each section (world +z is down), about its midpoint
            mid = 0.5 * (points[:, 1:] + points[:, :-1])
            beyond = np.cumsum(mid[:, ::-1, :2], axis=1)[:, ::-1] - mid[..., :2]
            count = (SEGMENTS - 1 - np.arange(SEGMENTS))[None, :, None]
            arm = weight * (beyond - count * mid[..., :2])
            moment = np.zeros_like(mid)
            moment[..., 0] = arm[..., 1]       # r x (0, 0, +w) = (w r_y, -w r_x, 0)
            moment[..., 1] = -arm[..., 0]
            local = np.einsum("nsji,nsj->nsi", frames[:, :-1], moment)
            new = np.empty_like(u)
            # an actuator's force F along its slot at r adds -F r x e3 (a pull bends toward it)
            new[..., 0] = (-(force @ oy)[:, None] + local[..., 0]) / m.stiffness
            new[..., 1] = ((force @ ox)[:, None] + local[..., 1]) / m.stiffness
            new[..., 2] = local[..., 2] / (m.stiffness / 1.3)
            change = max(float(np.max(np.abs(new - u))) * m.length,
                         float(np.max(np.abs(new_stretch - stretch)))) if n else 0.0
            u, stretch = new, new_stretch
            if change < 1e-10:
                break
        frames, points = integrate_backbone(u, base, step)
        points = points * stretch[:, None, None]
        return u, stretch, frames, points, force

    def _paths(self, u, stretch, offsets):
        """Length (n, k) of the surface curves at body-frame offsets (k, 2) from base to tip:
        the integral of ``|v + u x r| ~ (1 + e) + u_x y - u_y x`` over the undeformed length."""
        step = self.module.length / u.shape[1]
        bend = (u[..., 0:1] * offsets[:, 1] - u[..., 1:2] * offsets[:, 0]).sum(axis=1)
        return self.module.length * stretch[:, None] + step * bend

    def advance(self, t: float) -> None:
        if t > self.t:
            self.outputs(np.array([t]), readout=False)

    def outputs(self, times: np.ndarray, readout: bool = True) -> np.ndarray:
        times = np.asarray(times, dtype=float)
        dt = np.diff(times, prepend=self.t)
        pressure = self._pressures(times)
        if len(times):
            self.t = max(self.t, float(times[-1]))
        u, stretch, _frames, points, _force = self.shape(pressure, self._guess)
        if len(times):
            self._guess = (u[-1:], stretch[-1:])
        paths = self._paths(u, stretch, self.strip_offsets)
        strain = paths / self.rest - 1.0
        x = self.material.ratio(strain, dt)
        if not readout:
            return np.empty((len(times), 0))
        r = self.r0 * x
        if self.noise:
            r = r * (1.0 + self.rng.normal(0.0, TEXTILE_NOISE * self.noise, r.shape))
        reported = np.column_stack([divider_readout(r[:, j], conv, self.rng, self.noise)
                                    for j, conv in enumerate(self.conversions)])
        tip = points[:, -1]
        truth = {"tip_x": tip[:, 0], "tip_y": tip[:, 1], "tip_z": tip[:, 2]}
        for j, c in enumerate(self.rig.channels):
            if c.kind == "resistance":
                truth[_truth_name(c.name)] = paths[:, j]
        return np.column_stack([reported, *(truth[n] for n in self._truth_names)])


def _truth_name(channel: str) -> str:
    """plain_strip1 -> plain_strip_length1, prestretched_strip2 -> prestretched_strip_length2."""
    stem = channel.rstrip("0123456789")
    return f"{stem}_length{channel[len(stem):]}"
