"""The one Tracker interface: a second instrument beside the board (motion capture, EM tracker).

A tracker delivers *frames* at its own rate and on its own clock. Each frame carries the
tracker's frame number, the tracker's own timestamp (s) and the host time it arrived (s, on the
device's clock), and one value per truth channel the rig's ``[[truth]]`` tables map onto the
tracker (``body`` and ``axis``, :attr:`softlab.rigs.Channel.feed`). The session keeps every
frame at the tracker's own times in its ``truth`` group; analyses that need truth at the board's
sample times interpolate then (:meth:`softlab.store.SessionReader.truth_on_samples`).

Clock offset: ``host_time - tracker_time`` of the frame that waited least (the lower envelope of
the arrival delays) puts the tracker's clock onto the host's, as the first batch does for the
board; the tracker's own reported latency (exposure to transmission), where it reports one, is
taken off as well. :class:`ClockFit` measures it and the spread of the delays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from softlab.errors import BadInput
from softlab.rigs import Rig


@dataclass
class FrameBatch:
    """Frames in arrival order; ``values`` has shape (n, C), columns as ``Tracker.channels``."""

    frame: np.ndarray         # (n,) int64, the tracker's frame numbers
    tracker_time: np.ndarray  # (n,) float64 s, the tracker's own clock
    host_time: np.ndarray     # (n,) float64 s, the host clock when the frame arrived
    values: np.ndarray        # (n, C) float64, SI units (m, rad)

    def __len__(self) -> int:
        return len(self.frame)

    @classmethod
    def empty(cls, n_channels: int) -> FrameBatch:
        return cls(np.empty(0, np.int64), np.empty(0), np.empty(0), np.empty((0, n_channels)))

    @classmethod
    def join(cls, batches: list[FrameBatch], n_channels: int) -> FrameBatch:
        if not batches:
            return cls.empty(n_channels)
        return cls(*(np.concatenate([getattr(b, f) for b in batches])
                     for f in ("frame", "tracker_time", "host_time", "values")))


@dataclass
class ClockFit:
    """The tracker clock against the host's, measured from every frame's arrival."""

    offset_s: float = float("nan")   # host = tracker + offset (the least-delayed frame)
    delay_median_s: float = float("nan")  # median arrival delay beyond the least one
    delay_spread_s: float = float("nan")  # its interquartile range
    frames: int = 0
    _min: float = field(default=float("inf"), repr=False)
    _delays: list[np.ndarray] = field(default_factory=list, repr=False)

    def add(self, batch: FrameBatch) -> None:
        if not len(batch):
            return
        d = batch.host_time - batch.tracker_time
        self._min = min(self._min, float(np.min(d)))
        self._delays.append(d)
        self.frames += len(batch)
        self.offset_s = self._min

    def finish(self) -> ClockFit:
        if self._delays:
            d = np.concatenate(self._delays) - self._min
            q1, q2, q3 = np.percentile(d, [25, 50, 75])
            self.delay_median_s, self.delay_spread_s = float(q2), float(q3 - q1)
        return self


def truth_feeds(rig: Rig) -> list[tuple[str, str, str]]:
    """(truth channel, body, axis) of every truth channel a tracker feeds in ``rig``."""
    return [(c.name, *c.feed) for c in rig.tracker_truth]  # type: ignore[misc]


class Tracker:
    """Base class: what every tracker backend provides.

    ``open()`` connects (and raises a one-line DeviceError when it cannot), ``start()`` begins
    keeping frames, ``read()`` hands over the frames received since the last call without
    waiting, ``close()`` is safe to call twice. ``bodies`` and ``markers`` are the names the
    tracker itself reports; ``channels`` the rig's truth channels it feeds.
    """

    kind = "tracker"
    url: str
    rig: Rig
    #: The latency the tracker reports itself (exposure to transmission), s; None when unknown.
    latency_s: float | None = None
    rate_hz: float | None = None

    def __init__(self, url: str, rig: Rig):
        self.url = url
        self.rig = rig
        self.feeds = truth_feeds(rig)
        if not self.feeds:
            raise BadInput(f"tracker '{url}': rig '{rig.name}' maps no truth channel onto a "
                           "tracker (its [[truth]] tables name no body and axis)")
        self.clock_fit = ClockFit()
        self.bodies: list[str] = []
        self.markers: list[str] = []

    @property
    def channels(self) -> list[str]:
        return [name for name, _, _ in self.feeds]

    def open(self) -> Tracker:
        return self

    def start(self) -> None:
        pass

    def read(self) -> FrameBatch:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self) -> Tracker:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def describe(self) -> dict:
        """What the session stores about the tracker (the ``truth`` group's attributes)."""
        fit = self.clock_fit.finish()
        return {
            "tracker_url": self.url, "tracker_kind": self.kind, "clock": "tracker",
            "rate_hz": float(self.rate_hz) if self.rate_hz else float("nan"),
            "reported_latency_s": float(self.latency_s) if self.latency_s is not None
            else float("nan"),
            "clock_offset_s": fit.offset_s, "arrival_delay_median_s": fit.delay_median_s,
            "arrival_delay_spread_s": fit.delay_spread_s, "frames": fit.frames,
            "bodies": list(self.bodies), "markers": list(self.markers),
            "feeds": {name: f"{body}.{axis}" for name, body, axis in self.feeds},
        }


def pick_columns(feeds: list[tuple[str, str, str]], poses: dict[str, np.ndarray],
                 url: str) -> np.ndarray:
    """The (n, C) truth columns from per-body arrays ``poses[body]`` of shape (n, 8):
    x, y, z, qx, qy, qz, qw, yaw. A body the tracker does not report is a BadInput."""
    index = {"x": 0, "y": 1, "z": 2, "qx": 3, "qy": 4, "qz": 5, "qw": 6, "yaw": 7}
    cols = []
    for name, body, axis in feeds:
        if body not in poses:
            raise BadInput(f"tracker '{url}' reports no body or marker '{body}' (truth channel "
                           f"'{name}'; it reports: {', '.join(sorted(poses)) or 'none'})")
        cols.append(poses[body][:, index[axis]])
    return np.column_stack(cols) if cols else np.empty((0, 0))


def yaw_of(q: np.ndarray) -> np.ndarray:
    """Rotation about z of unit quaternions (n, 4) as x, y, z, w: the planar heading, rad."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
