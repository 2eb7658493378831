"""What the control loop measures: the tendon length from the motor counters, from the calibrated
stretch sensors (constant curvature between them and the tendons), or from a simulator's true
sensor lengths.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from softlab.errors import BadInput
from softlab.models import cc, ik
from softlab.rigs import Rig, counter_channels

MEASUREMENTS = ("stretch", "counters", "truth")


# --- measurements ---------------------------------------------------------------------------
class Measurement:
    """Tendon lengths (n, N) in m from the channels a batch carries.

    kind : "stretch" | "counters" | "truth";  label : what a person is told;  channels : the
    channel names it reads (in that order in ``__call__``'s ``columns``).
    """

    kind = ""
    label = ""
    channels: list[str]

    def __call__(self, columns: np.ndarray) -> np.ndarray:
        raise NotImplementedError


def _sensor_geometry(rig: Rig):
    stretch = [c for c in rig.channels if c.kind == "resistance"]
    if len(stretch) < 3 or any(c.radius_m is None or c.angle_rad is None for c in stretch):
        raise BadInput(f"rig '{rig.name}' has no three stretch sensors with angle_rad and "
                       "radius_m: use --measure counters")
    return ([c.name for c in stretch], np.array([c.radius_m for c in stretch]),
            np.array([c.angle_rad for c in stretch]))


class CounterMeasurement(Measurement):
    kind = "counters"
    label = "tendon length from the motor counters (L0 - count x travel per count)"

    def __init__(self, rig: Rig, arm: ik.TendonArm):
        self.arm = arm
        pairs = dict(counter_channels(rig))
        self.channels = [pairs[name] for name in arm.names]

    def __call__(self, columns):
        return self.arm.lengths_from_counts(columns)


class _SensorLengths(Measurement):
    """Sensor lengths (n, 3) -> CC arc -> tendon lengths (n, N)."""

    def __init__(self, rig: Rig, arm: ik.TendonArm):
        self.arm = arm
        _, self.sensor_radius, self.sensor_angles = _sensor_geometry(rig)

    def tendons_from_sensors(self, sensor_lengths) -> np.ndarray:
        kappa, phi, ell = cc.config_from_lengths(sensor_lengths, self.sensor_radius,
                                                 self.sensor_angles)
        return cc.lengths_from_config(kappa, phi, ell, self.arm.radius, self.arm.angles)


class TruthMeasurement(_SensorLengths):
    kind = "truth"
    label = ("SIMULATOR GROUND TRUTH: the simulator's exact sensor lengths -> CC -> tendon "
             "lengths (not available on a real arm)")

    def __init__(self, rig: Rig, arm: ik.TendonArm):
        super().__init__(rig, arm)
        names = [c.name for c in rig.truth if c.kind == "length"]
        if len(names) != len(self.sensor_angles):
            raise BadInput(f"rig '{rig.name}' has no ground-truth sensor lengths: --measure "
                           "truth works on a simulator (sim://sperling-arm) only")
        self.channels = names

    @staticmethod
    def available(rig: Rig, channel_names: Sequence[str]) -> bool:
        """Whether the device streams a true length for each of the rig's stretch sensors."""
        stretch = [c for c in rig.channels if c.kind == "resistance"]
        names = [c.name for c in rig.truth if c.kind == "length"]
        return (len(stretch) >= 3 and len(names) == len(stretch)
                and all(c.radius_m is not None and c.angle_rad is not None for c in stretch)
                and set(names) <= set(channel_names))

    def __call__(self, columns):
        return self.tendons_from_sensors(columns)


class StretchMeasurement(_SensorLengths):
    kind = "stretch"

    def __init__(self, rig: Rig, arm: ik.TendonArm, calibration, source: str = ""):
        super().__init__(rig, arm)
        self.channels, _, _ = _sensor_geometry(rig)
        self.calibration = calibration
        self.source = source
        self.label = ("tendon length from the calibrated stretch sensors"
                      + (f" ({source})" if source else "") + " -> CC -> tendons")

    def __call__(self, columns):
        columns = np.asarray(columns, dtype=float)
        result = self.calibration.apply({name: columns[:, i]
                                         for i, name in enumerate(self.channels)})
        sensors = np.column_stack([np.asarray(result.lengths[name], dtype=float)
                                   for name in self.channels])
        return self.tendons_from_sensors(sensors)


def make_measurement(kind: str | None, rig: Rig, arm: ik.TendonArm, calibration=None,
                     calibration_source: str = "") -> Measurement:
    """The measurement ``kind`` (default: stretch with a calibration, else counters)."""
    if kind is None:
        kind = "stretch" if calibration is not None else "counters"
    if kind not in MEASUREMENTS:
        raise BadInput(f"--measure must be one of {', '.join(MEASUREMENTS)}, got '{kind}'")
    if kind == "stretch":
        if calibration is None:
            raise BadInput("--measure stretch needs --calibration CAL.h5 (from softlab "
                           "calibrate)")
        return StretchMeasurement(rig, arm, calibration, calibration_source)
    if kind == "truth":
        return TruthMeasurement(rig, arm)
    return CounterMeasurement(rig, arm)


def load_calibration_file(path: str | os.PathLike, rig: Rig):
    """A calibration from ``softlab calibrate`` (softlab.numerics.calibration), checked against
    ``rig``."""
    from softlab.formats.calibration import load_calibration
    cal = load_calibration(path)
    cal.check_rig(rig)
    return cal

