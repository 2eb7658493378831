"""The configurations protocol's numbers (``softlab record-protocol``'s named options): each
with its unit and range; the count is bounded, as the plan holds every configuration's efforts
in memory. Its [efforts] and [release] tables name the rig's actuators: the protocol's own."""

from __future__ import annotations

from dataclasses import replace

from softlab.params import REQUIRED, STREAM_RATE, Param

MAX_CONFIGURATIONS = 100_000

CONFIGURATIONS: dict[str, Param] = {
    "configurations": Param(int, unit="1", doc="loaded configurations to hold", min=1,
                            max=MAX_CONFIGURATIONS),
    "settle_s": Param(float, unit="s", doc="wait after each load", min=0, min_open=True,
                      max=3600),
    "hold_s": Param(float, unit="s", doc="recorded window of each load", min=0, min_open=True,
                    max=3600),
    "rate_hz": replace(STREAM_RATE, default=REQUIRED),
    "seed": Param(int, unit="1", doc="seed of the random efforts", min=0, max=2**63 - 1),
    "device": Param(str, None, doc="the device URL it runs on (sim://lvpcc-joint; add "
                    "?noise=0 for exact simulated sensors, &clock=virtual to run as fast as "
                    "possible)"),
}
