"""``sim://RIG``: the twin's own tracker, a stream of its own beside a ``sim://`` board.

The tracker samples the plant's exact tracked coordinates (the rig's tracker-fed truth channels)
at its own rate on the board's clock (virtual or real), adds its own noise (seeded), and hands
each frame over ``latency`` seconds after it was taken. Its own clock reads ``epoch`` (100 s by
default) when it starts, so the session's clock offset is measured, not assumed. It reports its
latency the way NatNet does (exposure to transmission), so the stored ``t`` of each frame is
the moment it was taken.

It taps the simulated board without changing it: the plant is asked for its state at the
board's sample times and the tracker's frame times together (one vectorized call per board
step), and the board gets back exactly its own rows.
"""

from __future__ import annotations

import math

import numpy as np

from softlab.errors import BadInput
from softlab.params import Param
from softlab.rigs import Rig
from softlab.trackers.base import FrameBatch, Tracker

SIM_TRACKER_OPTIONS = {
    "rate": Param(float, 100.0, unit="Hz", doc="frame rate", min=1, max=2000),
    "latency": Param(float, 0.004, unit="s", doc="exposure to arrival", min=0, max=1.0),
    "noise": Param(float, 0.0002, unit="m", doc="rms noise of each coordinate (rad for "
                   "angles)", min=0, max=0.1),
    "seed": Param(int, 0, doc="noise seed", min=0, max=2**32 - 1),
    "epoch": Param(float, 100.0, unit="s", doc="what the tracker's own clock reads when it "
                   "starts (Motive counts from its own start)", min=0, max=1e9),
}


class SimTracker(Tracker):
    """The twin's tracker on a simulated board (see the module docstring)."""

    kind = "sim"

    def __init__(self, url: str, rig: Rig, board, clock, rate_hz: float = 100.0,
                 latency_s: float = 0.004, noise: float = 0.0002, seed: int = 0,
                 epoch_s: float = 100.0):
        super().__init__(url, rig)
        plant = board.plant
        names = [c.name for c in plant.wire_channels]
        missing = [n for n in self.channels if n not in names]
        if missing:
            raise BadInput(f"tracker '{url}': the simulated rig '{rig.name}' does not compute "
                           f"{', '.join(missing)}")
        self._cols = [names.index(n) for n in self.channels]
        self.board, self.plant, self.clock = board, plant, clock
        self.rate_hz, self.latency_s, self.noise = float(rate_hz), float(latency_s), noise
        self.rng = np.random.default_rng([seed, 0x7AC4])
        self.bodies = sorted({body for _, body, _ in self.feeds})
        self._started = False
        self._t_start = 0.0
        self.epoch_s = float(epoch_s)
        self._k = 0
        self._pending: list[FrameBatch] = []
        self._original_outputs = plant.outputs
        self._original_advance = board.advance_to

    # --- the tap ----------------------------------------------------------------------------
    def _due(self, t_end: float) -> np.ndarray:
        """Frame times not yet taken, up to ``t_end`` (board clock)."""
        k_end = math.floor(t_end * self.rate_hz + 1e-9)
        if k_end < self._k:
            return np.empty(0)
        ks = np.arange(self._k, k_end + 1)
        self._k = k_end + 1
        return ks / self.rate_hz

    def _outputs(self, times, readout: bool = True):
        times = np.asarray(times, dtype=float)
        frames = self._due(float(times[-1])) if len(times) else np.empty(0)
        frames = frames[frames > self.plant.t]
        if not len(frames):
            if readout:
                return self._original_outputs(times)
            return self._original_outputs(times, readout=False)
        merged = np.concatenate([times, frames])
        order = np.argsort(merged, kind="stable")
        values = self._original_outputs(merged[order])
        place = np.empty_like(order)
        place[order] = np.arange(len(order))
        self._take(frames, values[place[len(times):]][:, self._cols])
        if not readout:
            return np.empty((len(times), 0))
        return values[place[:len(times)]]

    def _advance_to(self, t_end: float) -> None:
        board = self.board
        if board.booted and not board.stream_hz and t_end > self.plant.t:
            frames = self._due(t_end)
            frames = frames[frames > self.plant.t]
            if len(frames):
                self._take(frames, self._original_outputs(frames)[:, self._cols])
        self._original_advance(t_end)

    def _take(self, times: np.ndarray, values: np.ndarray) -> None:
        if self.noise:
            values = values + self.rng.normal(0.0, self.noise, values.shape)
        frame = np.round(times * self.rate_hz).astype(np.int64)
        self._pending.append(FrameBatch(frame, times - self._t_start + self.epoch_s,
                                        times + self.latency_s, values))

    # --- the interface ----------------------------------------------------------------------
    def start(self) -> None:
        if self._started:
            return
        self._started = True
        now = self.clock.now()
        self._t_start = now
        self._k = math.floor(now * self.rate_hz + 1e-9) + 1
        self.plant.outputs = self._outputs          # instance attributes: the tap
        self.board.advance_to = self._advance_to

    def read(self) -> FrameBatch:
        """Frames that have arrived by now (the board's clock): taken ``latency`` ago."""
        now = self.clock.now()
        batch = FrameBatch.join(self._pending, len(self._cols))
        self._pending = []
        arrived = batch.host_time <= now + 1e-12
        if not arrived.all():
            later = ~arrived
            self._pending = [FrameBatch(batch.frame[later], batch.tracker_time[later],
                                        batch.host_time[later], batch.values[later])]
            batch = FrameBatch(batch.frame[arrived], batch.tracker_time[arrived],
                               batch.host_time[arrived], batch.values[arrived])
        self.clock_fit.add(batch)
        return batch

    def close(self) -> None:
        if self._started:
            self.plant.__dict__.pop("outputs", None)
            self.board.__dict__.pop("advance_to", None)
            self._started = False


def open_sim_tracker(url: str, rig: Rig, device, opts: dict) -> SimTracker:
    """The twin's tracker of ``device`` (a ``sim://`` board of the same rig)."""
    board = getattr(getattr(getattr(device, "link", None), "transport", None), "board", None)
    if device is None or getattr(device, "kind", "") != "sim" or board is None:
        raise BadInput(f"tracker '{url}' is a simulated rig's tracker: give it beside a "
                       "sim:// board (for any other board, serve it with `softlab sim tracker "
                       "RIG` and give --tracker natnet://127.0.0.1:PORT)")
    return SimTracker(url, rig, board, device.clock, opts.get("rate", 100.0),
                      opts.get("latency", 0.004), opts.get("noise", 0.0002),
                      opts.get("seed", 0), opts.get("epoch", 100.0))


def twin_motion(rig: Rig, seed: int = 0, speed: float = 0.3, period_s: float = 1.0):
    """The twin of ``rig`` moving by itself, for a tracker served alone (``softlab sim
    tracker``): each actuator in turn pulls at ``speed`` for ``period_s``, then releases as
    long. Returns (bodies, source): ``source(t)`` -> ({body: (position, quaternion)}, {}) at
    increasing times ``t`` (s); the twin computes no orientation (identity quaternion)."""
    from softlab.device.sim import make_board
    from softlab.trackers.base import truth_feeds

    feeds = truth_feeds(rig)
    if not feeds:
        raise BadInput(f"rig '{rig.name}' maps no truth channel onto a tracker")
    plant = make_board(rig, seed=seed).plant
    names = [c.name for c in plant.wire_channels]
    missing = [n for n, _, _ in feeds if n not in names]
    if missing:
        raise BadInput(f"the simulated rig '{rig.name}' does not compute {', '.join(missing)}")
    bodies = list(dict.fromkeys(body for _, body, _ in feeds))
    n_act = len(rig.actuators)
    state = {"phase": -1}
    axes = {"x": 0, "y": 1, "z": 2}

    def source(t: float):
        phase = int(t // period_s) % max(2 * n_act, 1)
        if n_act and phase != state["phase"]:
            state["phase"] = phase
            values = [0.0] * n_act
            values[phase // 2] = speed if phase % 2 == 0 else -speed
            plant.speeds(values)
        row = plant.outputs(np.array([max(t, plant.t + 1e-9)]))[0]
        poses = {}
        for body in bodies:
            pos = [math.nan, math.nan, math.nan]
            for name, b, axis in feeds:
                if b == body and axis in axes:
                    pos[axes[axis]] = float(row[names.index(name)])
            pos = [0.0 if math.isnan(v) else v for v in pos] if any(
                not math.isnan(v) for v in pos) else pos
            quat = (0.0, 0.0, 0.0, 1.0)
            for name, b, axis in feeds:  # a planar heading: the rotation about z
                if b == body and axis == "yaw":
                    half = float(row[names.index(name)]) / 2
                    quat = (0.0, 0.0, math.sin(half), math.cos(half))
            poses[body] = (tuple(pos), quat)
        return poses, {}

    return bodies, source


def emulated_motion(device, noise: float = 0.0002, seed: int = 0):
    """The tracked bodies of an emulated board's arm (``avr://``: the plant the chip drives), for
    a NatNet server beside it on the chip's clock (``NatNetServer(..., clock=device.clock)``):
    the tracker of that very arm, as an EM tracker sits beside a real one. Returns (bodies,
    source): ``source(t)`` -> ({body: (position, quaternion)}, {}) at emulated time ``t`` (s),
    the plant's exact position plus ``noise`` (m rms per coordinate, seeded; frames drawn in
    order); the plant computes no orientation (identity quaternion)."""
    from softlab.trackers.base import truth_feeds

    emulator = getattr(device, "emulator", None)
    if emulator is None or emulator.plant is None:
        raise BadInput("an emulated board's tracker needs an avr:// board")
    plant = emulator.plant
    feeds = [(n, b, a) for n, b, a in truth_feeds(device.rig) if a in ("x", "y", "z")]
    if not feeds:
        raise BadInput(f"rig '{device.rig.name}' maps no position onto a tracker")
    bodies = list(dict.fromkeys(body for _, body, _ in feeds))
    names = [n for n, _, _ in feeds]
    axes = {"x": 0, "y": 1, "z": 2}
    rng = np.random.default_rng([seed, 0x7AC4])

    def source(t: float):
        plant.wait_until(t)
        row = plant.truth_at(np.array([t - plant.boot_t]), names)[0]
        if noise:
            row = row + rng.normal(0.0, noise, row.shape)
        poses = {}
        for body in bodies:
            pos = [0.0, 0.0, 0.0]
            for value, (_, b, axis) in zip(row, feeds, strict=True):
                if b == body:
                    pos[axes[axis]] = float(value)
            poses[body] = (tuple(pos), (0.0, 0.0, 0.0, 1.0))
        return poses, {}

    return bodies, source
