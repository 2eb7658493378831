"""Physics of the simulated ``growing-robot`` (seed 004): an everting body steered by one cable.

Chain, vectorized over the samples of a batch (every motor state is a closed-form function of the
time since the last command):

1. **Motors** (steering and length). Speed mode (``s``): ``dω/dt = (u ω_max − ω)/τ``, exact.
   Target mode (``t``, integer counters): the board's position loop
   ``ω = clip(k (target − θ), ±ω_max)``, exact (a saturated run, then an exponential approach).
   Each motor stops at its mechanical limits: the steering motor at the rig's ``motor_angle_rad``
   limits, the length motor where the body reaches the ``length_m`` limits. Counters:
   ``floor(θ counts_per_rev / 2π) + offset``.
2. **Length.** The tail reel pays out ``spool_radius θ_length``; the body grows by
   ``growth_per_payout_ratio`` of it: ``L0 = length_at_zero_count_m + growth spool θ_length``.
3. **Steering** (seed 004 eq 4, read as in the rig file: steering-motor angle per tip angle):
   ``θ_tip = max(θ_steering, 0) / P'(L0)`` with ``P'(L0) = a L0² + b L0 + c`` (a slack cable,
   below zero, does not steer).
4. **Shape** (eqs 1-2): ``L = L0 − K θ_tip``, sharpness ``c = n! θ_tip / L^n``, tip pose
   :func:`softlab.models.continuous.tip` (Fresnel integrals for n = 2).
5. **Tracker** ("Optitrack at 120 Hz", sec. IV-A): the truth channels report the pose of the
   latest tracker frame (``geometry.truth_rate_hz``) at or before each sample, with each truth
   channel's ``noise`` (rms) drawn once per frame. ``noise=0`` gives exact frames.

The encoder channels carry no noise beyond their quantization (one count).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from softlab.device.sim.board import Plant, WireChannel
from softlab.errors import RigError
from softlab.models import continuous
from softlab.rigs import Rig

TARGET_GAIN_PER_S = 8.0        # position loop gain of the ``t`` command (1/s)
TARGET_DEADBAND_RAD = 1e-3


@dataclass(frozen=True)
class _Segment:
    """The motors' state from time ``t`` on (until the next command), arrays (2,)."""

    t: float
    angle: np.ndarray
    omega: np.ndarray
    mode: str            # "speed" or "target"
    command: np.ndarray  # speed fraction u, or the target angle (rad)


class GrowingRobot(Plant):
    """Seed 004's tendon-steered growing robot, planar, with its tip tracked at 120 Hz."""

    firmware = "sim-growing-robot-1.0.0"

    def __init__(self, rig: Rig, rng: np.random.Generator, noise: float = 1.0):
        super().__init__(rig, rng, noise)

        def geo(key):
            return float(rig.geometry_value(key))

        self.order = int(geo("curvature_order_count"))
        self.shortening = geo("shortening_slope_m_per_rad")
        self.gain = (geo("cable_pull_gain_quadratic_per_m2"), geo("cable_pull_gain_linear_per_m"),
                     geo("cable_pull_gain_ratio"))
        self.length_zero = geo("length_at_zero_count_m")
        self.frame_hz = geo("truth_rate_hz")
        acts = {a.kind: a for a in rig.actuators}
        if sorted(acts) != ["cable-motor", "length-motor"] or len(rig.actuators) != 2:
            raise RigError(f"rig '{rig.name}': the growing-robot simulator needs one cable-motor "
                           "(steering) and one length-motor actuator")
        self.actuators = list(rig.actuators)   # wire order
        steer = [i for i, a in enumerate(self.actuators) if a.kind == "cable-motor"][0]
        self.steer, self.grow = steer, 1 - steer
        p = [a.parameters or {} for a in self.actuators]
        self.counts_per_rev = np.array([float(x["counts_per_rev"]) for x in p])
        self.spool = np.array([float(x["spool_radius_m"]) for x in p])
        self.max_speed = np.array([float(x["max_speed_rad_per_s"]) for x in p])
        self.tau = np.array([float(x["time_constant_s"]) for x in p])
        self.growth = float(self.actuators[self.grow].parameter("growth_per_payout_ratio"))
        lo_hi = np.zeros((2, 2))
        lo_hi[steer] = self.actuators[steer].limits["motor_angle_rad"]
        lengths = self.actuators[self.grow].limits["length_m"]
        scale = self.growth * self.spool[self.grow]
        lo_hi[self.grow] = [(lengths[0] - self.length_zero) / scale,
                            (lengths[1] - self.length_zero) / scale]
        self.low, self.high = lo_hi[:, 0], lo_hi[:, 1]
        self.count_offset = np.zeros(2)
        start = np.clip(np.zeros(2), self.low, self.high)
        self.segments = [_Segment(0.0, start, np.zeros(2), "speed", np.zeros(2))]
        # Channels: the counters (in the actuators' order by name) then the tracker.
        counters = [c for c in rig.channels if c.kind == "count"]
        if len(counters) != 2:
            raise RigError(f"rig '{rig.name}': the growing-robot simulator needs two counters")
        self.counter_of = [self.actuators.index(self._actuator_for(c)) for c in counters]
        self.truth = list(rig.truth)
        self.truth_noise = np.array([float(c.noise or 0.0) for c in self.truth])
        self._frame = (-1, None)   # last tracker frame index and its values
        formats = ["%d"] * len(rig.channels) + ["%.7f"] * len(self.truth)
        names = [*rig.channel_names, *rig.truth_names]
        self._channels = tuple(WireChannel(n, rig.channel(n).unit, f)
                               for n, f in zip(names, formats, strict=True))

    def _actuator_for(self, channel):
        for a in self.actuators:
            if channel.name.startswith(a.name):
                return a
        raise RigError(f"rig '{self.rig.name}': counter '{channel.name}' matches no actuator "
                       "(name it <actuator>_count)")


    # --- motors -----------------------------------------------------------------------------
    def motor_angles(self, times: np.ndarray) -> np.ndarray:
        """Both motor angles (rad) at each time, shape (n, 2), in the actuators' order."""
        times = np.asarray(times, dtype=float)
        out = np.empty((len(times), 2))
        starts = np.array([s.t for s in self.segments])
        which = np.clip(np.searchsorted(starts, times, side="right") - 1, 0, None)
        for k in np.unique(which):  # one per command segment in the batch
            sel = which == k
            out[sel] = self._segment_angles(self.segments[k], times[sel])[0]
        return out

    def _segment_angles(self, seg: _Segment, times: np.ndarray):
        dt = np.maximum(times - seg.t, 0.0)[:, None]
        if seg.mode == "speed":
            target_speed = seg.command * self.max_speed
            decay = np.exp(-dt / self.tau)
            angle = seg.angle + target_speed * dt + (seg.omega - target_speed) * self.tau * (
                1.0 - decay)
            omega = target_speed + (seg.omega - target_speed) * decay
        else:
            error0 = seg.command - seg.angle
            knee = self.max_speed / TARGET_GAIN_PER_S          # error where saturation ends
            run = np.maximum(np.abs(error0) - knee, 0.0) / self.max_speed   # saturated time
            sign = np.sign(error0)
            saturated = dt < run
            error_sat = error0 - sign * self.max_speed * dt
            error_exp = np.where(np.abs(error0) > knee, sign * knee, error0) * np.exp(
                -TARGET_GAIN_PER_S * np.maximum(dt - run, 0.0))
            error = np.where(saturated, error_sat, error_exp)
            angle = seg.command - error
            omega = np.where(saturated, sign * self.max_speed, TARGET_GAIN_PER_S * error)
        stopped = (angle <= self.low) | (angle >= self.high)
        return np.clip(angle, self.low, self.high), np.where(stopped, 0.0, omega)

    def _rebase(self, mode: str, command: np.ndarray) -> None:
        angle, omega = self._segment_angles(self.segments[-1], np.array([self.t]))
        self.segments.append(_Segment(self.t, angle[0], omega[0], mode, command))
        del self.segments[:-4]  # the tracker looks back at most one frame

    def counts(self, angles: np.ndarray) -> np.ndarray:
        """Encoder counters of motor angles (n, 2), in the actuators' order."""
        return np.floor(angles * self.counts_per_rev / (2 * math.pi) + 1e-9) + self.count_offset

    def speeds(self, values):
        if len(values) != 2:
            return 2
        self._rebase("speed", np.clip(np.asarray(values, dtype=float), -1.0, 1.0))
        return None

    def targets(self, values):
        if len(values) != 2:
            return 2
        angle = (np.asarray(values, dtype=float) - self.count_offset) * (
            2 * math.pi / self.counts_per_rev)
        self._rebase("target", np.clip(angle, self.low, self.high))
        return None

    def set_counters(self, value):
        now = self.motor_angles(np.array([self.t]))
        self.count_offset = self.count_offset + (value - self.counts(now)[0])
        return None

    def stop(self) -> None:
        self._rebase("speed", np.zeros(2))
        last = self.segments[-1]
        self.segments[-1] = replace(last, omega=np.zeros(2))

    @property
    def moving(self) -> bool:
        seg = self.segments[-1]
        angle, omega = self._segment_angles(seg, np.array([self.t]))
        if seg.mode == "target":
            return bool(np.any(np.abs(seg.command - angle[0]) > TARGET_DEADBAND_RAD))
        return bool(np.any(seg.command != 0) or np.any(np.abs(omega) > 1e-9))

    def advance(self, t: float) -> None:
        self.t = max(self.t, t)

    # --- shape --------------------------------------------------------------------------------
    def pose(self, angles: np.ndarray) -> np.ndarray:
        """Tip (x, y, theta) and L0 of motor angles (n, 2): shape (n, 4)."""
        length0 = self.length_zero + self.growth * self.spool[self.grow] * angles[:, self.grow]
        a, b, c = self.gain
        gain = a * length0**2 + b * length0 + c
        theta = np.maximum(angles[:, self.steer], 0.0) / gain
        length = continuous.length_at_angle(theta, length0, self.shortening)
        sharp = continuous.sharpness(self.order, theta, length)
        tip = continuous.tip(self.order, sharp, length)
        return np.column_stack([tip, length0])

    def _tracker(self, times: np.ndarray) -> np.ndarray:
        frames = np.floor(times * self.frame_hz + 1e-9).astype(np.int64)
        unique, inverse = np.unique(frames, return_inverse=True)
        values = self.pose(self.motor_angles(unique / self.frame_hz))[:, :3]
        by_name = {"tip_x": values[:, 0], "tip_y": values[:, 1], "tip_theta": values[:, 2]}
        table = np.column_stack([by_name[c.name] for c in self.truth])
        if self.noise:
            table = table + self.rng.normal(0.0, 1.0, table.shape) * self.truth_noise * self.noise
            last_index, last_values = self._frame
            if last_values is not None and unique[0] == last_index:
                table[0] = last_values   # the frame already reported keeps its noise
        self._frame = (int(unique[-1]), table[-1].copy())
        return table[inverse.reshape(-1)]

    def outputs(self, times: np.ndarray) -> np.ndarray:
        times = np.asarray(times, dtype=float)
        self.t = max(self.t, float(times[-1]))
        counts = self.counts(self.motor_angles(times))
        columns = [counts[:, self.counter_of[i]] for i in range(len(self.counter_of))]
        return np.column_stack([*columns, self._tracker(times)])


__all__ = ["GrowingRobot"]
