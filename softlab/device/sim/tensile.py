"""Physics of the simulated ``tensile`` tester and of simulated Electrolycra (seed 002).

A universal testing machine (seed 002 §II.B: an Instron 4464) whose crosshead stretches two
Electrolycra specimens clamped side by side, each in the acquisition circuit of the paper (a
12 ohm divider at 3.2 V read by a DAQ).

Crosshead (the actuator ``crosshead``): ``s<v>`` moves it at ``v`` times its maximum speed
(signed, v in [-1, 1]); ``t<um>`` moves it to a target position in micrometres from the gauge
length, at the speed of the last ``s`` (default 1/5 of the maximum), and stops there exactly.
It never leaves ``[0, max_travel]``. Motion is exact (piecewise linear), vectorized per batch.

Simulated Electrolycra (:class:`Electrolycra`, also used by the ``isupport`` board): the
normalised resistance ``x = R / R0`` of each strip follows its strain history through

1. a small viscoelastic overshoot: the strain that drives the fibres is
   ``e + RELAX_SHARE * (e - lag(e))``, with a first-order lag of ``RELAX_TIME_S``, so faster
   stretching reads a little lower (rate dependence, why the paper averages over speeds);
2. rate-independent hysteresis, a Prandtl-Ishlinskii operator (the model family of seed 002's
   ref. [13]) on the strain that drives the resistance: the mean of ``PLAYS`` play operators
   ``d_k = clip(d_k, e, (1 + h_k) e)`` with widths ``h_k`` spread evenly over
   ``(0, 2 HYSTERESIS)``, and ``x = x_load(mean d)``, where ``x_load`` inverts Table I's load curve
   ``strain = L(x)`` (4th order) with its 0.93 % offset at x = 1 removed, so an unstrained strip
   reads exactly R0:

   * stretching follows the **load** branch ``x_load(e)`` exactly (every play at ``e``);
   * releasing from a peak ``e_r`` follows ``x_load(mean_k min(e_r, (1 + h_k) e))``: the
     resistance first barely moves (the part of the unload data that is not monotonic enough,
     which the paper cuts off), then rises along the **unload** branch, which reads a lower
     resistance than loading at the same strain, as if stretched further;
   * both branches meet at zero strain, where the state resets; minor loops stay inside.

   Table I's own unload line cannot serve as a branch: it lies above the load curve below 6 %
   strain and would give a negative resistance above 21 % (see docs/calibrate.md). A strip is
   slack (strain 0) whenever its path is shorter than its rest length;
3. per strip, fixed by the unit number (not the noise seed): its strain sensitivity (a gain of
   0.95-1.05 on the strain axis) and R0 (+-10 % of the resistance per metre times its length);
4. readout: multiplicative textile contact noise (``TEXTILE_NOISE`` rms), the divider and the
   ADC (rig ``conversion``) with 0.5 LSB rms noise, then back to ohms.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.polynomial import Polynomial

from softlab.device.sim.board import Plant, WireChannel
from softlab.device.sim.filters import first_order_filter
from softlab.numerics.calibration import play
from softlab.rigs import Rig

HYSTERESIS = 0.30         # mean relative play width of the unload branch (assumed)
PLAYS = 8                 # plays of the Prandtl-Ishlinskii operator
RELAX_SHARE = 0.10        # viscoelastic overshoot share (assumed)
RELAX_TIME_S = 1.0        # its lag time constant (assumed)
TEXTILE_NOISE = 0.002     # rms relative resistance noise of the knitted contacts (assumed)
ADC_NOISE_LSB = 0.5       # rms at noise=1
GAIN_SPREAD = 0.05        # strain sensitivity of a strip: 1 +- this (uniform; assumed)
R0_SPREAD = 0.10          # unstrained resistance: nominal * (1 +- this) (uniform; assumed)
DEFAULT_RATE_FRACTION = 0.2
TABLE_POINTS = 4001


class Electrolycra:
    """Normalised resistance of ``m`` Electrolycra strips from their strain, with state.

    load_coefficients : Table I's load curve, strain = poly(x), highest power first
    gain : ndarray (m,)   strain-axis gain of each strip (its material variability)
    """

    def __init__(self, load_coefficients, gain):
        load = Polynomial(list(load_coefficients)[::-1])
        load = load - load(1.0)                      # an unstrained strip reads exactly R0
        # The load curve is monotonic (falling) from x = 1 down to 0 (its minimum lies at
        # x = 1.029): tabulate strain(x) there and invert it by interpolation.
        x = np.linspace(1.0, 0.0, TABLE_POINTS)
        strain = np.maximum.accumulate(load(x))
        self._strain_table = strain
        self._x_table = x
        self.load_polynomial = load
        self.gain = np.asarray(gain, dtype=float)
        self.state: np.ndarray | None = None          # (m, PLAYS) play outputs
        self.lag: np.ndarray | None = None            # lagged strain of each strip

    # --- the two branches (closed forms, for tests) ---------------------------------------------
    def x_load(self, strain):
        """x on the load branch at a material strain (>= 0)."""
        return np.interp(strain, self._strain_table, self._x_table, right=0.0)

    @staticmethod
    def widths() -> np.ndarray:
        return 2.0 * HYSTERESIS * (np.arange(PLAYS) + 0.5) / PLAYS

    def x_unload(self, strain, peak):
        """x when released to a material ``strain`` after loading to ``peak`` (closed form)."""
        e = np.asarray(strain, dtype=float)[..., None]
        drive = np.minimum(peak, (1.0 + self.widths()) * e).mean(axis=-1)
        return self.x_load(drive)

    # --- dynamics -------------------------------------------------------------------------------
    def ratio(self, strain: np.ndarray, dt: np.ndarray) -> np.ndarray:
        """x of every strip at every sample. strain (n, m) >= 0 (geometric); dt (n,) s."""
        e = np.maximum(strain, 0.0) * self.gain
        if self.lag is None:
            self.lag = e[0].copy()
        a = np.exp(-np.asarray(dt, dtype=float) / RELAX_TIME_S)
        lagged = np.empty_like(e)
        if len(e):
            # Exact first-order lag with the input held over each step: y_k = a y_{k-1} + (1-a) e_k.
            if np.allclose(a[1:], a[1] if len(a) > 1 else a[0], rtol=1e-9, atol=0):
                lagged[0] = a[0] * self.lag + (1 - a[0]) * e[0]
                if len(e) > 1:
                    ak = float(a[1])
                    lagged[1:] = first_order_filter(e[1:], ak, ak * lagged[0])
            else:
                y = self.lag
                for k in range(len(e)):
                    y = a[k] * y + (1 - a[k]) * e[k]
                    lagged[k] = y
            self.lag = lagged[-1].copy()
        drive = np.maximum(e + RELAX_SHARE * (e - lagged), 0.0)
        widths = self.widths()
        if self.state is None:
            self.state = np.repeat(drive[:1].T if len(drive) else
                                   np.zeros((drive.shape[1], 1)), PLAYS, axis=1)
        out = np.zeros_like(drive)
        last = np.empty_like(self.state)
        for j in range(drive.shape[1]):
            for k, h in enumerate(widths):
                d = play(drive[:, j], (1.0 + h) * drive[:, j], y0=float(self.state[j, k]),
                         mode0=1)
                out[:, j] += d
                if len(d):
                    last[j, k] = d[-1]
        out /= PLAYS
        if len(out):
            self.state = last
        return self.x_load(out)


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
        self.material = Electrolycra(rig.geometry_value("load_curve_coefficients_ratio"), gain)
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
