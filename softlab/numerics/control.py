"""Closed-loop control numerics: a PI controller, a moving-average filter, step-response metrics.

Pure: no I/O, no clocks, no global state. The controller and the filter keep their state in
their objects and work on all controlled channels at once (shape ``(K,)`` per update); the
metrics take responses of shape ``(..., T)`` and compute every response at once.

The PI controller (thesis sec. 6.3, Fig. 6.6)
---------------------------------------------
``r`` is the reference (target), ``y`` the measurement after the moving-average filter,
``e = r - y`` the error, ``h`` the loop period::

    I_k = I_{k-1} + e_k h                      (unless that would wind up, below)
    v_k = sign * (kp e_k + ki I_k)
    u_k = clip(v_k, u_min, u_max)              (saturation: a motor speed in [-1, 1])

``sign`` is the plant's direction: +1 when a larger ``u`` raises ``y``, -1 when it lowers it
(pulling a tendon in, ``u > 0``, *shortens* it). **Anti-windup** by conditional integration
(clamping): while the output is saturated and the error drives it further into saturation, the
integral is frozen, so it never builds up during a long saturated rise and the response does
not overshoot because of it. Optionally (``integral_band``) the integral also rests while the
error is large (integral separation), which matters on an integrating plant such as a motor
driving a tendon: there the integral gathered during the approach can only be paid back by an
overshoot.

Step-response metrics (:func:`step_metrics`)
--------------------------------------------
For a response ``y(t)`` to a step of the reference from ``y0`` to ``r``, with ``A = r - y0``:

* **rise time**: from the first time ``y`` crosses ``y0 + 0.1 A`` to the first time it crosses
  ``y0 + 0.9 A`` (linearly interpolated between samples);
* **overshoot**: ``max(0, max_t (y - r) / A)``, a fraction of the step (0.1 is 10 %);
* **settling time**: from the step until ``y`` enters, for good, the band
  ``|y - r| <= band`` (default ``band = 0.02 |A|``), interpolated; NaN if it never settles;
* **steady-state error**: ``|mean(y - r)|`` over the last ``tail_fraction`` of the record.

For a first-order response ``1 - exp(-t / tau)`` these are ``tau ln 9``, 0, ``tau ln 50`` and
the tail's exponential (tested against the closed forms).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["MovingAverage", "PIController", "PILaw", "StepMetrics", "step_metrics", "jitter"]


class MovingAverage:
    """Moving average over the last ``window`` samples of K channels.

    Until ``window`` samples have arrived it averages the ones it has.

    window : int >= 1;  channels : int K
    """

    def __init__(self, window: int, channels: int = 1):
        if int(window) != window or window < 1:
            raise ValueError(f"window must be a positive integer, got {window!r}")
        self.window = int(window)
        self.channels = int(channels)
        self._buffer = np.zeros((self.window, self.channels))
        self._count = 0
        self._next = 0
        self._sum = np.zeros(self.channels)

    def reset(self) -> None:
        self._buffer[:] = 0.0
        self._sum[:] = 0.0
        self._count = 0
        self._next = 0

    @property
    def ready(self) -> bool:
        return self._count > 0

    @property
    def value(self) -> np.ndarray:
        """The current average, shape (K,); NaN before the first sample."""
        if self._count == 0:
            return np.full(self.channels, np.nan)
        return self._sum / min(self._count, self.window)

    def update(self, samples) -> np.ndarray:
        """Push samples of shape (K,) or (n, K); returns the average after the last one."""
        samples = np.asarray(samples, dtype=float).reshape(-1, self.channels)
        if len(samples) >= self.window:
            # Only the newest window matter: rebuild from them (also clears rounding drift).
            self._buffer[:] = samples[-self.window:]
            self._next = 0
            self._count += len(samples)
            self._sum = self._buffer.sum(axis=0)
            return self.value
        for row in samples:
            self._sum += row - self._buffer[self._next]
            self._buffer[self._next] = row
            self._next = (self._next + 1) % self.window
            self._count += 1
            if self._next == 0:
                self._sum = self._buffer.sum(axis=0)  # once per window: no drift
        return self.value


@dataclass
class PIController:
    """A discrete PI controller with saturation and anti-windup, for K channels at once.

    kp : float or (K,)     proportional gain, output units per measurement unit (1/m here)
    ki : float or (K,)     integral gain, output units per (measurement unit * s)
    period_s : float       loop period h, s
    u_min, u_max : float or (K,)  output limits (a motor speed fraction: -1, 1)
    sign : +1 or -1        plant direction (see the module docstring)
    channels : int         K
    integral_band : float or (K,), optional
        Integrate only while ``|e| <= integral_band`` (integral separation): during a large
        step the error is the proportional term's job, and an integral built up then has to
        be unwound by an overshoot on an integrating plant (a motor). None: always.
    """

    kp: float | np.ndarray
    ki: float | np.ndarray
    period_s: float
    u_min: float | np.ndarray = -1.0
    u_max: float | np.ndarray = 1.0
    sign: float = 1.0
    channels: int = 1
    integral_band: float | np.ndarray | None = None
    integral: np.ndarray = field(init=False)
    saturated: np.ndarray = field(init=False)

    def __post_init__(self):
        if not self.period_s > 0:
            raise ValueError(f"period_s must be > 0, got {self.period_s!r}")
        if self.sign not in (1, -1, 1.0, -1.0):
            raise ValueError(f"sign must be +1 or -1, got {self.sign!r}")
        k = self.channels
        self.kp = np.broadcast_to(np.asarray(self.kp, dtype=float), (k,)).copy()
        self.ki = np.broadcast_to(np.asarray(self.ki, dtype=float), (k,)).copy()
        self.u_min = np.broadcast_to(np.asarray(self.u_min, dtype=float), (k,)).copy()
        self.u_max = np.broadcast_to(np.asarray(self.u_max, dtype=float), (k,)).copy()
        if np.any(self.u_min > self.u_max):
            raise ValueError("u_min must not exceed u_max")
        band = np.inf if self.integral_band is None else self.integral_band
        self._band = np.broadcast_to(np.asarray(band, dtype=float), (k,)).copy()
        self.reset()

    def reset(self) -> None:
        self.integral = np.zeros(self.channels)
        self.saturated = np.zeros(self.channels, bool)

    def update(self, reference, measurement) -> np.ndarray:
        """One loop period: reference and measurement (K,) -> output u (K,) in [u_min, u_max].

        A NaN measurement (no reading yet) gives u = 0 and leaves the state alone.
        """
        reference = np.asarray(reference, dtype=float).reshape(self.channels)
        measurement = np.asarray(measurement, dtype=float).reshape(self.channels)
        error = reference - measurement
        valid = np.isfinite(error)
        error = np.where(valid, error, 0.0)
        candidate = self.integral + np.where(np.abs(error) <= self._band, error, 0.0) * (
            self.period_s)
        v = self.sign * (self.kp * error + self.ki * candidate)
        u = np.clip(v, self.u_min, self.u_max)
        saturated = u != v
        # Clamping: freeze the integral where the output saturates and the error pushes it
        # further out (the integral's contribution to v has the sign of sign * ki * error).
        winding = saturated & (np.sign(v - u) == np.sign(self.sign * self.ki * error))
        self.integral = np.where(valid & ~winding, candidate, self.integral)
        v = self.sign * (self.kp * error + self.ki * self.integral)
        u = np.where(valid, np.clip(v, self.u_min, self.u_max), 0.0)
        self.saturated = valid & (u != v)
        return u


class PILaw:
    """The control law of ``softlab control``: moving average, then PI, then every actuator's
    speed. Pure: the control plan measures and sends, this only computes.

    kp, ki, period_s, u_min, u_max, sign, integral_band : as :class:`PIController`
    window : int              moving-average window, samples
    tendons : list[int]       the controlled actuators' indices (K of them)
    actuators : int           N, the length of the speeds vector (uncontrolled ones get 0)
    """

    def __init__(self, kp, ki, period_s: float, u_min, u_max, *, window: int,
                 tendons: list[int], actuators: int, sign: float = -1.0,
                 integral_band=None):
        k = len(tendons)
        self.tendons = list(tendons)
        self.actuators = int(actuators)
        self.filter = MovingAverage(window, k)
        self.pi = PIController(kp, ki, period_s, u_min, u_max, sign=sign, channels=k,
                               integral_band=integral_band)
        self.measured = np.full(k, np.nan)   # the newest measurement, (K,)
        self.filtered = np.full(k, np.nan)   # after the moving average, (K,)
        self.u = np.zeros(k)                 # the controlled actuators' speeds, (K,)

    def start(self, measured) -> None:
        """Prime the filter with one measurement (K,) taken before the loop."""
        self.measured = np.asarray(measured, dtype=float).reshape(-1)
        self.filter.update(self.measured)

    def tick(self, readings, reference) -> np.ndarray:
        """One period: the lengths measured since the last tick, shape (n, K) (n may be 0),
        and the reference (K,) -> speeds of every actuator, shape (N,)."""
        readings = np.asarray(readings, dtype=float).reshape(-1, len(self.tendons))
        if len(readings):
            self.measured = readings[-1]
            self.filtered = self.filter.update(readings)
        else:
            self.filtered = self.filter.value
        self.u = self.pi.update(reference, self.filtered)
        speeds = np.zeros(self.actuators)
        speeds[self.tendons] = self.u
        return speeds


@dataclass(frozen=True)
class StepMetrics:
    """Step-response metrics, each of shape (...) (one per response).

    rise_time_s, settling_time_s : s (NaN: never reached / never settled)
    overshoot : fraction of the step;  steady_state_error : |mean error| over the tail, in the
    response's unit;  step : r - y0;  final : mean of y over the tail.
    """

    rise_time_s: np.ndarray
    overshoot: np.ndarray
    settling_time_s: np.ndarray
    steady_state_error: np.ndarray
    step: np.ndarray
    final: np.ndarray

    def as_dict(self, index=()) -> dict[str, float]:
        return {k: float(np.asarray(getattr(self, k))[index]) for k in (
            "rise_time_s", "overshoot", "settling_time_s", "steady_state_error", "step",
            "final")}


def _first_crossing(t, y_rel, level):
    """First time y_rel reaches ``level`` (..., ) going up, interpolated; NaN if never.

    t : (T,), y_rel : (..., T) normalized so the step goes from 0 up to 1.
    """
    above = y_rel >= level[..., None]
    has = above.any(axis=-1)
    k = np.argmax(above, axis=-1)
    km1 = np.maximum(k - 1, 0)
    y_k = np.take_along_axis(y_rel, k[..., None], -1)[..., 0]
    y_p = np.take_along_axis(y_rel, km1[..., None], -1)[..., 0]
    t_k, t_p = t[k], t[km1]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where((k > 0) & (y_k != y_p), (level - y_p) / (y_k - y_p), 1.0)
    out = t_p + frac * (t_k - t_p)
    return np.where(has, out, np.nan)


def step_metrics(t, y, reference, initial=None, *, band=None, band_fraction=0.02,
                 rise=(0.1, 0.9), tail_fraction=0.1) -> StepMetrics:
    """Rise time, overshoot, settling time and steady-state error of step responses.

    Parameters
    ----------
    t : ndarray, shape (T,), s
        Sample times; the step happens at ``t[0]``.
    y : ndarray, shape (..., T)
        Responses (e.g. a tendon length in m, one row per tendon).
    reference : float or ndarray, shape (...)
        The step's final reference value r.
    initial : float or ndarray, shape (...), optional
        The value before the step, y0; by default ``y[..., 0]``.
    band : float or ndarray (...), optional
        Settling band half-width in y's unit; default ``band_fraction * |r - y0|``.
    rise : (low, high)
        Rise-time levels as fractions of the step.
    tail_fraction : float
        Share of the record at its end over which the steady-state error is averaged.

    Returns
    -------
    StepMetrics
        Times relative to ``t[0]``.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.ndim != 1 or y.shape[-1] != t.shape[0] or t.shape[0] < 2:
        raise ValueError(f"t must be (T,) with T >= 2 and y (..., T); got {t.shape}, {y.shape}")
    if np.any(np.diff(t) <= 0):
        raise ValueError("t must increase")
    t = t - t[0]
    lead = y.shape[:-1]
    r = np.broadcast_to(np.asarray(reference, dtype=float), lead)
    y0 = y[..., 0] if initial is None else np.broadcast_to(np.asarray(initial, float), lead)
    step = r - y0
    with np.errstate(invalid="ignore", divide="ignore"):
        y_rel = (y - y0[..., None]) / step[..., None]  # 0 -> 1 for every response
        low, high = rise
        t_low = _first_crossing(t, y_rel, np.full(lead, float(low)))
        t_high = _first_crossing(t, y_rel, np.full(lead, float(high)))
        rise_time = t_high - t_low
        overshoot = np.maximum(0.0, np.nanmax(y_rel, axis=-1) - 1.0)
        half = np.abs(step) * band_fraction if band is None else np.broadcast_to(
            np.asarray(band, dtype=float), lead)
        error = y - r[..., None]
        outside = np.abs(error) > half[..., None]
        # Settling: just after the last sample outside the band (interpolated crossing).
        any_out = outside.any(axis=-1)
        last = y.shape[-1] - 1 - np.argmax(outside[..., ::-1], axis=-1)
        never = outside[..., -1]
        nxt = np.minimum(last + 1, y.shape[-1] - 1)
        e_l = np.abs(np.take_along_axis(error, last[..., None], -1)[..., 0])
        e_n = np.abs(np.take_along_axis(error, nxt[..., None], -1)[..., 0])
        frac = np.where(e_l != e_n, (e_l - half) / (e_l - e_n), 1.0)
        settling = t[last] + np.clip(frac, 0.0, 1.0) * (t[nxt] - t[last])
        settling = np.where(any_out, settling, 0.0)
        settling = np.where(never, np.nan, settling)
        tail = max(1, int(round(tail_fraction * y.shape[-1])))
        final = y[..., -tail:].mean(axis=-1)
        sse = np.abs(final - r)
    return StepMetrics(rise_time, overshoot, settling, sse, step, final)


def jitter(times, period_s) -> dict[str, float]:
    """Period jitter of a fixed-rate loop from its tick times.

    times : ndarray (M,), s  tick start times;  period_s : nominal period.
    returns : {"p50_s", "p99_s", "max_s"} of |period - period_s| and "mean_period_s".
    """
    times = np.asarray(times, dtype=float)
    if len(times) < 2:
        return {"p50_s": float("nan"), "p99_s": float("nan"), "max_s": float("nan"),
                "mean_period_s": float("nan")}
    dev = np.abs(np.diff(times) - period_s)
    return {"p50_s": float(np.percentile(dev, 50)), "p99_s": float(np.percentile(dev, 99)),
            "max_s": float(dev.max()), "mean_period_s": float(np.mean(np.diff(times)))}
