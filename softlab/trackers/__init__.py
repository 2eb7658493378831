"""Trackers: the second instrument beside the board, one interface, a URL picks the backend.

=====================================  ========================================================
``sim://RIG?rate=100&latency=0.004``   the twin's own tracker beside a ``sim://RIG`` board
``natnet://HOST[:PORT]``               OptiTrack Motive's NatNet 3.x stream, unicast (the
                                       ``natnet`` client package); PORT is the command port
                                       (default 1510)
``ndi:///dev/ttyUSB0?rate=40&tip=0A``  NDI Aurora / Polaris over its serial API (pyserial);
                                       bodies onto port handles by name or in order
=====================================  ========================================================

Tracker recordings exported from Vicon Nexus, Motive or Qualisys (C3D, CSV) are attached after
the fact with ``softlab attach-truth`` (:mod:`softlab.trackers.files`). The rig's ``[[truth]]``
tables say which body or marker (``body``) and which coordinate (``axis``) feeds each truth
channel, and which channels only a simulator has (``source = "simulator"``). ``docs/trackers.md``
is the reference.
"""

from __future__ import annotations

from softlab.errors import BadInput
from softlab.rigs import Rig
from softlab.trackers.base import ClockFit, FrameBatch, Tracker, truth_feeds

NATNET_COMMAND_PORT = 1510


def open_tracker(url: str, rig: Rig, device=None) -> Tracker:
    """Open (connect) the tracker a URL names, for ``rig``'s truth channels; started later by
    the run. ``device``: the board it runs beside (a ``sim://`` tracker taps its twin)."""
    from softlab.device import _options, split_url

    parts = split_url(url, "tracker")
    scheme = parts.scheme.lower()
    if scheme == "sim":
        from softlab.trackers.sim import SIM_TRACKER_OPTIONS, open_sim_tracker

        opts = _options(url, parts.query, SIM_TRACKER_OPTIONS)
        name = (parts.netloc + parts.path).strip("/")
        if name and name != rig.name:
            raise BadInput(f"tracker '{url}' is rig '{name}'s tracker; the board is a "
                           f"'{rig.name}'")
        return open_sim_tracker(url, rig, device, opts).open()
    if scheme == "natnet":
        from softlab.trackers.natnet import NATNET_OPTIONS, NatNetTracker

        opts = _options(url, parts.query, NATNET_OPTIONS)
        try:
            host, port = parts.hostname, parts.port or NATNET_COMMAND_PORT
        except ValueError:
            raise BadInput(f"tracker URL '{url}': the port must be a number from 1 to "
                           "65535") from None
        if not host:
            raise BadInput(f"tracker URL '{url}' names no host (e.g. natnet://127.0.0.1)")
        clock = getattr(device, "clock", None)
        return NatNetTracker(url, rig, host, port, clock=clock,
                             timeout_s=opts.get("timeout", 3.0),
                             clock_hz=opts.get("clock_hz"),
                             board_clock=opts.get("clock", "real") == "board").open()
    if scheme == "ndi":
        from urllib.parse import unquote

        from softlab.trackers.ndi import open_ndi

        return open_ndi(url, rig, parts.query, unquote(parts.netloc + parts.path),
                        getattr(device, "clock", None))
    raise BadInput(f"unknown tracker URL '{url}' (use sim://RIG, natnet://HOST[:PORT] or "
                   "ndi://PORT; a "
                   "C3D or CSV export is attached afterwards with `softlab attach-truth`)")


__all__ = ["ClockFit", "FrameBatch", "Tracker", "open_tracker", "truth_feeds"]
