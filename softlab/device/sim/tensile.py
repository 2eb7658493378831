"""Physics of the simulated ``tensile`` tester and of simulated Electrolycra (Maselli et al.).

A universal testing machine (Maselli et al. §II.B: an Instron 4464) whose crosshead stretches two
Electrolycra specimens clamped side by side, each in the acquisition circuit of the paper (a
12 ohm divider at 3.2 V read by a DAQ).

Crosshead (the actuator ``crosshead``): ``s<v>`` moves it at ``v`` times its maximum speed
(signed, v in [-1, 1]); ``t<um>`` moves it to a target position in micrometres from the gauge
length, at the speed of the last ``s`` (default 1/5 of the maximum), and stops there exactly.
It never leaves ``[0, max_travel]``. Motion is exact (piecewise linear), vectorized per batch.

Simulated Electrolycra (:class:`Electrolycra`, also used by the ``isupport`` board): its own
material model, not the calibration's (no play operators, no Table I polynomial). The normalised
resistance ``x = R / R0`` of each strip follows its strain history through

1. **viscoelasticity** (a generalized Maxwell solid): the conductive network follows the
   normalised stress ``e_n = sigma / E_inf = e + sum_k r_k e_k``, each Maxwell branch's elastic
   strain ``de_k/dt = de/dt - e_k / tau_k`` integrated exactly for a strain linear over each
   sample. A step ``e0`` relaxes as ``e0 (1 + sum_k r_k exp(-t / tau_k))``; stretching faster
   reads a lower resistance, and a hold relaxes back (the rate dependence the paper averages
   over its speeds);
2. **hysteresis** (Bouc-Wen, n = 1, beta = gamma): ``dz = A de_n - beta |de_n| z - gamma de_n |z|``
   with ``A = 1``, ``beta + gamma = 1 / z_s``, in closed form on each monotonic run of ``e_n``
   (linear while ``z`` and the motion disagree, then an exponential approach to ``+-z_s``). The
   network reads ``h = e_n + (z_s - z) min(1, e_n / e_taper)``: on loading (``z = z_s``)
   ``h = e_n``; after a reversal ``h`` first barely moves (the part of the paper's unload data
   that is not monotonic enough), then reads as if stretched ``2 z_s`` further (unloading reads a
   lower resistance than loading at the same strain), the branches closing toward zero strain;
3. **Mullins softening** (Ogden-Roxburgh on the resistance change): below the largest ``h`` yet
   reached, ``x = 1 - eta (1 - x_v(h))`` with ``eta = 1 - erf((h_max - h) / m) / r``, so the
   first stretch to a new peak reads more than the cycles after it;
4. **piezoresistance** of the virgin network: ``x_v(h) = 1 - a (1 - exp(-h / h1)) - b h``
   (contacts closing fast, then a linear loss), fitted once to the shape of Table I's load curve
   and then left alone;
5. per strip, fixed by the unit number (not the noise seed): its strain sensitivity (a gain of
   0.95-1.05 on the strain axis) and R0 (+-10 % of the resistance per metre times its length); a
   strip is slack (strain 0) whenever its path is shorter than its rest length;
6. readout: multiplicative textile contact noise (``TEXTILE_NOISE`` rms), the divider and the
   ADC (rig ``conversion``) with 0.5 LSB rms noise, then back to ohms.

The material's parameters are geometry keys of the rig (``piezo_*``, ``hysteresis_*``,
``mullins_*``, ``relaxation_*``; docs/simulators.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import erf

from softlab.device.sim.board import Plant, WireChannel
from softlab.device.sim.filters import first_order_filter
from softlab.rigs import Rig

TEXTILE_NOISE = 0.002     # rms relative resistance noise of the knitted contacts (assumed)
ADC_NOISE_LSB = 0.5       # rms at noise=1
GAIN_SPREAD = 0.02        # strain sensitivity of a strip: 1 +- this (uniform; assumed)
R0_SPREAD = 0.10          # unstrained resistance: nominal * (1 +- this) (uniform; assumed)
DEFAULT_RATE_FRACTION = 0.2
X_FLOOR = 0.02            # the network never reads below 2 % of R0

#: material keys of a rig's geometry -> :class:`Material` fields
MATERIAL_KEYS = {
    "drop": "piezo_drop_ratio", "knee": "piezo_strain_ratio", "slope": "piezo_slope_ratio",
    "zs": "hysteresis_strain_ratio", "taper": "hysteresis_taper_ratio",
    "mullins_r": "mullins_ratio", "mullins_m": "mullins_strain_ratio",
    "shares": "relaxation_shares_ratio", "times": "relaxation_times_s",
}


@dataclass(frozen=True)
class Material:
    """Electrolycra's constants (the module docstring's symbols)."""

    drop: float            # a
    knee: float            # h1
    slope: float           # b
    zs: float              # z_s
    taper: float           # e_taper
    mullins_r: float       # r
    mullins_m: float       # m
    shares: tuple          # r_k
    times: tuple           # tau_k, s

    @classmethod
    def from_geometry(cls, geometry) -> Material:
        values = {f: geometry[k] for f, k in MATERIAL_KEYS.items()}
        values["shares"] = tuple(float(v) for v in values["shares"])
        values["times"] = tuple(float(v) for v in values["times"])
        return cls(**{k: (float(v) if not isinstance(v, tuple) else v)
                      for k, v in values.items()})


def _bouc_wen_up(z0, delta, zs):
    """Bouc-Wen state (n = 1, A = 1, beta = gamma = 1 / (2 zs)) over a run of rising strain:
    ``delta`` (>= 0, increasing) from the run's start, ``z0`` its state there."""
    cross = max(-z0, 0.0)                 # strain to bring a negative z back to 0: dz = de
    linear = z0 + delta
    start = max(z0, 0.0)
    past = np.maximum(delta - cross, 0.0)
    saturating = zs + (start - zs) * np.exp(-past / zs)
    return np.where(delta < cross, linear, saturating)


class Electrolycra:
    """Normalised resistance of ``m`` Electrolycra strips from their strain, with state.

    material : Material    the constants (``Material.from_geometry(rig.geometry)``)
    gain : ndarray (m,)    strain-axis gain of each strip (its material variability)
    """

    def __init__(self, material: Material, gain):
        self.material = material
        self.gain = np.asarray(gain, dtype=float)
        m = len(self.gain)
        self.branches = np.zeros((len(material.times), m))   # Maxwell branches' elastic strain
        self.strain = np.zeros(m)                             # last geometric strain (gain'd)
        self.stress = np.zeros(m)                             # last normalised stress e_n
        self.z = np.full(m, material.zs)                      # Bouc-Wen state (a taut strip)
        self.peak = np.zeros(m)                               # largest h yet (Mullins)
        self.direction = np.ones(m)
        self.started = False          # the first sample: a strip that has sat at its strain

    # --- closed forms (quasi-static; for tests and docs) ------------------------------------
    def x_virgin(self, h):
        """x of the virgin network at a network strain ``h`` (>= 0)."""
        mat = self.material
        h = np.maximum(np.asarray(h, dtype=float), 0.0)
        return np.maximum(1.0 - mat.drop * (1.0 - np.exp(-h / mat.knee)) - mat.slope * h,
                          X_FLOOR)

    def x_load(self, strain):
        """x on a slow first stretch (the virgin load branch) at a material strain."""
        return self.x_virgin(strain)

    def x_unload(self, strain, peak):
        """x when slowly released to ``strain`` after a first stretch to ``peak``."""
        mat = self.material
        e = np.asarray(strain, dtype=float)
        z = -_bouc_wen_up(-mat.zs, peak - e, mat.zs)
        return self._read(e, z, np.maximum(peak, 0.0))

    def _read(self, stress, z, peak):
        mat = self.material
        h = stress + (mat.zs - z) * np.minimum(1.0, np.maximum(stress, 0.0) / mat.taper)
        h = np.maximum(h, 0.0)
        peak = np.maximum(peak, h)
        eta = 1.0 - erf((peak - h) / mat.mullins_m) / mat.mullins_r
        return 1.0 - eta * (1.0 - self.x_virgin(h))

    # --- dynamics ---------------------------------------------------------------------------
    def maxwell(self, strain: np.ndarray, dt: np.ndarray) -> np.ndarray:
        """Normalised stress e_n (n, m) of strains (n, m) (already gain'd), updating the state."""
        mat = self.material
        step = np.diff(strain, axis=0, prepend=self.strain[None, :])
        dt = np.maximum(np.asarray(dt, dtype=float), 1e-12)
        stress = strain.copy()
        uniform = len(dt) > 1 and np.allclose(dt[1:], dt[1], rtol=1e-9, atol=0)
        for k, (share, tau) in enumerate(zip(mat.shares, mat.times, strict=True)):
            a = np.exp(-dt / tau)
            c = tau * (1.0 - a) / dt       # exact for a strain linear over the step
            branch = np.empty_like(strain)
            branch[0] = a[0] * self.branches[k] + c[0] * step[0]
            if len(dt) > 1 and uniform:
                ak = float(a[1])  # y_i = a y_(i-1) + c x_i, as (1 - a) (c / (1 - a)) x_i
                branch[1:] = first_order_filter(step[1:] * (c[1] / (1.0 - ak)), ak,
                                                ak * branch[0])
            else:
                for i in range(1, len(dt)):   # irregular sampling (rare): one step at a time
                    branch[i] = a[i] * branch[i - 1] + c[i] * step[i]
            self.branches[k] = branch[-1]
            stress += share * branch
        self.strain = strain[-1].copy()
        return stress

    def ratio(self, strain: np.ndarray, dt: np.ndarray) -> np.ndarray:
        """x of every strip at every sample. strain (n, m) >= 0 (geometric); dt (n,) s."""
        if len(strain) == 0:
            return np.empty_like(strain)
        mat = self.material
        e = np.maximum(strain, 0.0) * self.gain
        if not self.started:
            # mounted long before the first sample: relaxed at its strain, conditioned up to it
            self.strain, self.stress, self.peak = e[0].copy(), e[0].copy(), e[0].copy()
            self.started = True
        stress = self.maxwell(e, dt)
        z = np.empty_like(stress)
        for j in range(stress.shape[1]):          # strips; then monotonic runs, not samples
            path = np.r_[self.stress[j], stress[:, j]]
            move = np.diff(path)
            sign = np.sign(move)
            # a still sample keeps the previous direction
            idx = np.where(sign != 0, np.arange(len(sign)), -1)
            np.maximum.accumulate(idx, out=idx)
            sign = np.where(idx >= 0, sign[np.maximum(idx, 0)], self.direction[j])
            starts = np.flatnonzero(np.r_[True, sign[1:] != sign[:-1]])
            ends = np.r_[starts[1:], len(sign)]
            z0 = float(self.z[j])
            for a, b in zip(starts, ends, strict=True):
                origin = path[a]                       # the run starts from the sample before
                delta = (path[a + 1:b + 1] - origin) * sign[a]
                run = (_bouc_wen_up(z0, delta, mat.zs) if sign[a] > 0
                       else -_bouc_wen_up(-z0, delta, mat.zs))
                z[a:b, j] = run
                z0 = float(run[-1])
            self.z[j] = z0
            self.direction[j] = sign[-1]
            self.stress[j] = stress[-1, j]
        h = stress + (mat.zs - z) * np.minimum(1.0, np.maximum(stress, 0.0) / mat.taper)
        h = np.maximum(h, 0.0)
        peak = np.maximum.accumulate(np.vstack([self.peak, h]), axis=0)[1:]
        self.peak = peak[-1].copy()
        eta = 1.0 - erf((peak - h) / mat.mullins_m) / mat.mullins_r
        return 1.0 - eta * (1.0 - self.x_virgin(h))


def divider_readout(resistance, conversion, rng, noise: float) -> np.ndarray:
    """Resistance (ohm) as the board reports it through a divider and its ADC, with noise."""
    r_fixed = conversion["r_fixed_ohm"]
    v_in = conversion["v_in_v"]
    counts_max = 2 ** conversion["adc_bits"] - 1
    high = conversion.get("sensor_position", "high") == "high"
    r = np.maximum(np.asarray(resistance, dtype=float), 0.0)
    v = v_in * (r_fixed / (r + r_fixed) if high else r / (r + r_fixed))
    adc = v / v_in * counts_max
    if noise:
        adc = adc + rng.normal(0.0, ADC_NOISE_LSB * noise, adc.shape)
    adc = np.clip(np.round(adc), 0.0, counts_max)
    with np.errstate(divide="ignore", invalid="ignore"):
        if high:
            out = r_fixed * (counts_max / adc - 1.0)
        else:
            out = r_fixed * adc / (counts_max - adc)
    return np.where(np.isfinite(out) & (adc > 0) & (adc < counts_max), out, np.nan)


def unit_constants(unit: int, salt: int, m: int, nominal_r0) -> tuple[np.ndarray, np.ndarray]:
    """(gain, r0) of ``m`` strips of one physical unit: fixed by ``unit``, not the noise seed."""
    rng = np.random.default_rng([unit, salt])
    gain = 1.0 + rng.uniform(-GAIN_SPREAD, GAIN_SPREAD, m)
    r0 = np.asarray(nominal_r0, dtype=float) * (1.0 + rng.uniform(-R0_SPREAD, R0_SPREAD, m))
    return gain, r0


class TensileTester(Plant):
    firmware = "sim-tensile-1.0.0"

    def __init__(self, rig: Rig, rng: np.random.Generator, noise: float = 1.0, unit: int = 0):
        super().__init__(rig, rng, noise)
        self.gauge = float(rig.geometry_value("gauge_length_m"))
        specimens = [c for c in rig.channels if c.kind == "resistance"]
        positions = [c for c in rig.channels if c.kind == "position"]
        heads = [a for a in rig.actuators if a.kind == "length-motor"]
        if len(positions) != 1 or len(heads) != 1 or not specimens:
            raise ValueError("the tensile simulator needs one crosshead position channel, one "
                             "length-motor actuator and at least one resistance channel")
        head = heads[0]
        self.max_speed = float(head.parameter("max_speed_m_per_s"))
        self.count_length = float(head.parameter("count_length_m"))
        self.max_travel = float(head.limits.get("position_m", (0.0, 0.1))[1])
        self.conversions = [c.conversion for c in specimens]
        self.n = len(specimens)
        nominal = float(rig.geometry_value("specimen_resistance_ohm_per_m")) * self.gauge
        gain, self.r0 = unit_constants(unit, 0x7E45, self.n, np.full(self.n, nominal))
        self.unit_constants = {"specimen strain gain": (np.ones(self.n), gain, "ratio"),
                               "specimen R0": (np.full(self.n, nominal), self.r0, "ohm")}
        self.material = Electrolycra(Material.from_geometry(rig.geometry), gain)
        self.position = 0.0             # crosshead travel from the gauge length, m
        self.velocity = 0.0             # m/s
        self.rate = DEFAULT_RATE_FRACTION * self.max_speed
        self.target: float | None = None
        formats = ["%.6f"] + ["%.5f"] * self.n + ["%.7f"] * len(rig.truth)
        names = [positions[0].name, *(c.name for c in specimens), *rig.truth_names]
        if names[: 1 + self.n] != rig.channel_names:
            raise ValueError("the tensile rig must list the crosshead first, then the specimens")
        self._channels = tuple(WireChannel(n, rig.channel(n).unit, f)
                               for n, f in zip(names, formats, strict=True))


    # --- commands -------------------------------------------------------------------------------

    def describe(self) -> dict:
        """The unit's own constants against the rig file: name -> (nominal, actual, unit)."""
        return dict(self.unit_constants)

    def speeds(self, values):
        if len(values) != 1:
            return 2
        self.velocity = float(np.clip(values[0], -1.0, 1.0)) * self.max_speed
        if self.velocity:
            self.rate = abs(self.velocity)
        self.target = None
        return None

    def targets(self, values):
        if len(values) != 1:
            return 2
        target = float(values[0]) * self.count_length
        if not 0.0 <= target <= self.max_travel:
            return 3
        self.target = target
        self.velocity = math.copysign(self.rate, target - self.position)
        if target == self.position:
            self.velocity = 0.0
        return None

    def stop(self):
        self.velocity = 0.0
        self.target = None

    @property
    def moving(self) -> bool:
        return self.velocity != 0.0

    # --- physics --------------------------------------------------------------------------------
    def _positions(self, times: np.ndarray) -> np.ndarray:
        p = self.position + self.velocity * (times - self.t)
        lo, hi = 0.0, self.max_travel
        if self.target is not None:
            if self.velocity > 0:
                hi = min(hi, self.target)
            elif self.velocity < 0:
                lo = max(lo, self.target)
        p = np.clip(p, lo, hi)
        if len(times):
            self.position = float(p[-1])
            if self.velocity and (self.position <= lo or self.position >= hi):
                self.velocity = 0.0
                self.target = None
        return p

    def advance(self, t: float) -> None:
        if t > self.t:
            self.outputs(np.array([t]), readout=False)

    def outputs(self, times: np.ndarray, readout: bool = True) -> np.ndarray:
        times = np.asarray(times, dtype=float)
        dt = np.diff(times, prepend=self.t)
        position = self._positions(times)
        self.t = max(self.t, float(times[-1])) if len(times) else self.t
        strain = np.repeat((position / self.gauge)[:, None], self.n, axis=1)
        x = self.material.ratio(strain, dt)
        if not readout:
            return np.empty((len(times), 0))
        r = self.r0 * x
        if self.noise:
            r = r * (1.0 + self.rng.normal(0.0, TEXTILE_NOISE * self.noise, r.shape))
        reported = np.column_stack([divider_readout(r[:, j], conv, self.rng, self.noise)
                                    for j, conv in enumerate(self.conversions)])
        crosshead = np.round(position / self.count_length) * self.count_length
        truth = self.gauge + position
        return np.column_stack([crosshead, reported, *([truth] * len(self.rig.truth))])
