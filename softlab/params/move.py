"""The move protocol's parameters: every value of a move file's [stream], [home], [motion] and
[circle] (its [[points]] rows are the protocol's own schema), the move command's named options.
"""

from __future__ import annotations

from dataclasses import replace

from softlab.params import STREAM_RATE, Param

#: At most this many target points in one move (the plan is solved and checked whole).
MAX_POINTS = 100_000


def _in(section: str, params: dict[str, Param]) -> dict[str, Param]:
    return {name: replace(p, section=section) for name, p in params.items()}


#: The move parameters, by name (the section each sits in: Param.section).
MOVE: dict[str, Param] = {
    "rate_hz": replace(STREAM_RATE, section="stream"),
    "home": Param(bool, True, doc="home first (pull every tendon to its stop, release); a "
                  "single target (--to) does not", section="home", key="enabled"),
    **_in("home", {
        "stop_travel_m": Param(float, 0.040, unit="m", doc="tendon travel at the stop", min=0,
                               max=1),
        "home_hold_s": Param(float, 0.5, unit="s", doc="counters still this long: arrived",
                             min=0, max=60, key="hold_s"),
        "home_timeout_s": Param(float, 6.0, unit="s", doc="longest wait for each homing move",
                                min=0, min_open=True, max=600, key="timeout_s"),
    }),
    **_in("motion", {
        "point_time_s": Param(float, None, unit="s", doc="time per point (default: what the "
                              "slowest actuator needs)", min=0, min_open=True, max=3600),
        "dwell_s": Param(float, 0.3, unit="s", doc="recorded dwell at each point", min=0,
                         max=3600),
        "tolerance_counts": Param(float, 2.0, unit="count", doc="arrived within this", min=0,
                                  max=1e6),
        "settle_hold_s": Param(float, 0.1, unit="s", doc="counters still this long: arrived",
                               min=0, max=60),
        "max_travel_m": Param(float, None, unit="m", doc="tendon travel limit", min=0,
                              min_open=True, max=10),
        "length_at_zero_count_m": Param(float, None, unit="m", doc="growing robot: length at "
                                        "counter 0", min=0, min_open=True, max=100),
    }),
    **_in("circle", {
        "centre_m": Param("floats", [0.0, 0.0], unit="m", doc="[x, y] of the circle's centre",
                          min=-10, max=10, min_items=2, max_items=2),
        "radius_m": Param(float, None, unit="m", doc="circle radius", min=0, max=10),
        "height_m": Param(float, None, unit="m", doc="height of the circle", min=-10, max=10),
        "points_count": Param(int, None, unit="1", doc="points on the circle", min=1,
                              max=MAX_POINTS),
        "start_angle_rad": Param(float, 0.0, unit="rad", doc="angle of the first point"),
        "turns_count": Param(float, 1.0, unit="1", doc="turns around the circle", min=0,
                             min_open=True, max=1000),
    }),
}
