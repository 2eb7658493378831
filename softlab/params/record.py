"""The record protocol's parameters (``softlab record``'s --duration and --rate)."""

from __future__ import annotations

from softlab.params import STREAM_RATE, Param

RECORD: dict[str, Param] = {
    "duration_s": Param(float, 10.0, unit="s", doc="recording length", min=0, min_open=True,
                        max=1e7),
    "rate_hz": STREAM_RATE,
}
