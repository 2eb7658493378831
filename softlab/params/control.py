"""The control protocol's parameters: the controller's gains ([controller]) and the targets
([target]) of a control file, one Param each; the control command's named options.
"""

from __future__ import annotations

from dataclasses import replace

from softlab.params import STREAM_RATE, Param

#: The controller's parameters with their defaults, units and ranges: a protocol file's
#: [controller], the CLI options, and Gains before a run (:func:`check_targets`).
GAINS: dict[str, Param] = {
    "kp_per_m": Param(float, 200.0, unit="1/m", doc="proportional gain, speed fraction per "
                      "metre of error", min=0, max=1e6, section="controller"),
    "ki_per_m_s": Param(float, 20.0, unit="1/(m s)", doc="integral gain, speed fraction per "
                        "metre-second", min=0, max=1e6, section="controller"),
    "filter_samples": Param(int, 4, unit="1", doc="moving-average window, samples of the "
                            "stream", min=1, max=10_000, section="controller"),
    "rate_hz": Param(float, 100.0, unit="Hz", doc="control loop rate", min=0, min_open=True,
                     max=1000, section="controller"),
    "stream_rate_hz": replace(STREAM_RATE, default=200.0, section="controller"),
    "max_speed_fraction": Param(float, 1.0, unit="1", doc="|u| limit (inside the rig's "
                                "speed_fraction limits)", min=0, min_open=True, max=1,
                                section="controller"),
    "integral_band_m": Param(float, 0.002, unit="m", doc="integrate only while |error| <= "
                             "this (integral separation)", min=0, max=1,
                             section="controller"),
}


#: The targets of a protocol file's [target] (the command's target options override them).
TARGET: dict[str, Param] = {
    "tendons": Param("ints", [1], unit="1", doc="tendons controlled, numbered from 1 (1 or "
                     "1,2,3; --tendon also takes all)", min=1,
                     max=64, min_items=1, max_items=64, section="target"),
    "step_m": Param(float, None, unit="m", doc="step of the target tendon length from its "
                    "current value (negative pulls in)", min=-1, max=1,
                    section="target"),
    "length_m": Param(float, None, unit="m", doc="target tendon length", min=0, min_open=True,
                      max=10, section="target"),
    "step_at_s": Param(float, 0.5, unit="s", doc="holding before the step", min=0, max=86400,
                       section="target"),
    "duration_s": Param(float, None, unit="s", doc="length of the control phase (default: "
                        "the last target's time + 3 s)", min=0, min_open=True, max=86400,
                        section="target"),
    "sequence": Param("rows", None, doc="[[t_s, length_m, ...], ...]: targets from each time",
                      min_items=1, max_items=100_000, section="target"),
    "measure": Param(str, None, doc="how the length is measured: stretch (needs "
                     "--calibration), counters (the default without one) or truth (simulator "
                     "only)", section="target"),
}
