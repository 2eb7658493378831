"""The growing-steering protocol's parameters (one table: the file's top level), the steer
command's named options."""

from __future__ import annotations

import math

from softlab.params import STREAM_RATE, Param

STEERING: dict[str, Param] = {
    "lengths_m": Param("floats", unit="m", doc="everted lengths, one group of poses each",
                       min=0, min_open=True, max=100, min_items=1, max_items=1000),
    "steps": Param(int, 20, unit="1", doc="poses per length, straight to max_tip_angle_rad",
                   min=2, max=10_000, key="steps_count"),
    "max_tip_angle_rad": Param(float, math.pi / 2, unit="rad", doc="the last pose's tip "
                               "angle", min=0, min_open=True, max=2 * math.pi),
    "rate_hz": STREAM_RATE,
    "dwell_s": Param(float, 0.5, unit="s", doc="held at each pose; its samples are averaged",
                     min=0, min_open=True, max=3600),
    "tolerance_counts": Param(float, 2.0, unit="count", doc="a pose is reached within this",
                              min=0, min_open=True, max=1e6),
    "settle_hold_s": Param(float, 0.1, unit="s", doc="... and unchanged this long", min=0,
                           min_open=True, max=60),
}
