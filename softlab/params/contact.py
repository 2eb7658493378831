"""The contact campaign's parameters (``softlab record-contact``'s named options): each with its
default, unit, range and section of ``protocols/squishy-contact.toml``. Its [pusher] table
(``discN_depth_m = [min, max]``) is the protocol's own free section.
"""

from __future__ import annotations

from dataclasses import replace

from softlab.params import STREAM_RATE, Param

#: The discs a pusher can push and the directions it pushes from (Squishy's twelve labels;
#: the same as softlab.numerics.contact's DISCS and DIRECTION_ANGLES, which a test checks).
DISCS = (2, 3, 4)
DIRECTIONS = ("E", "W", "S", "N")


def _pos(unit: str, doc: str, max: float, default: float, section: str, key: str = "") -> Param:
    return Param(float, default, unit=unit, doc=doc, min=0, min_open=True, max=max,
                 section=section, key=key)


CONTACT: dict[str, Param] = {
    "rate_hz": replace(STREAM_RATE, default=5.0, max=200, section="campaign",
                       words="a whole number of Hz from 1 to 200"),
    "pressures_pa": Param("floats", [6894.757, 10342.136, 13789.514, 17236.893, 20684.271],
                          unit="Pa", doc="chamber pressures of the campaign", min=0,
                          min_open=True, max=1e7, min_items=1, max_items=100,
                          section="campaign"),
    "discs": Param("ints", [2, 3, 4], unit="1", doc="discs pushed", min=min(DISCS),
                   max=max(DISCS), min_items=1, max_items=len(DISCS),
                   section="campaign"),
    "directions": Param("strings", ["E", "W", "S", "N"], doc="directions pushed from (E, W, "
                        "S, N)", min_items=1, max_items=4,
                        check=lambda v: all(k in DIRECTIONS for k in v),
                        words="among E, W, S, N", section="campaign"),
    "trials": Param(int, 10, unit="1", doc="trials per label and pressure", min=1, max=1000,
                    section="campaign"),
    "order": Param(("shuffled", "sequential"), "shuffled", doc="labels and trials in a random "
                   "order at each pressure, or as listed", section="campaign"),
    "seed": Param(int, 0, unit="1", doc="seed of the order and the depths", min=0,
                  max=2**63 - 1, section="campaign"),
    "settle_s": _pos("s", "wait after a pressure change", 3600, 2.0, "timing"),
    "reference_s": _pos("s", "free-space reference window", 3600, 2.0, "timing"),
    "before_s": _pos("s", "free window before a push", 3600, 0.6, "timing"),
    "hold_s": _pos("s", "push held", 3600, 2.4, "timing"),
    "after_s": _pos("s", "free window after a push", 3600, 1.8, "timing"),
    "sweep": Param(bool, True, doc="the free-space validation sweep first", section="sweep",
                   key="enabled"),
    "sweep_duration_s": _pos("s", "length of the sweep", 86400, 60.0, "sweep", "duration_s"),
    "sweep_low_pa": _pos("Pa", "lowest pressure of the sweep", 1e7, 6894.757, "sweep",
                         "low_pa"),
    "sweep_high_pa": _pos("Pa", "highest pressure of the sweep", 1e7, 20684.271, "sweep",
                          "high_pa"),
    "sweep_step_s": _pos("s", "time between the sweep's targets", 3600, 0.2, "sweep",
                         "step_s"),
    "sphere_radius_m": _pos("m", "bounding sphere radius (tracker)", 1, 0.008, "detector"),
    "estimate_sphere_radius_m": _pos("m", "bounding sphere radius (estimated tip)", 1, 0.018,
                                     "detector"),
    "operator_timeout_s": _pos("s", "how long to wait for an operator's push", 86400, 30.0,
                               "operator", "timeout_s"),
}
