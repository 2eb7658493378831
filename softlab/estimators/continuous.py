"""The ``continuous`` estimator: the growing-robot paper's order-n continuous curvature,
``theta(l) = c l^n / n!``.

Growing robot (``growing-robot``: a steering and a length motor with encoders, the order ``n``,
``K`` and eq (4)'s gains in its geometry): from the counters, as the paper's model predicts the
shape from the motors alone --

* length motor: tail paid out ``count 2 pi spool / counts_per_rev`` (its ``encoder`` conversion),
  body length ``L0 = length_at_zero_count_m + growth_per_payout_ratio * payout``;
* steering motor angle ``count 2 pi / counts_per_rev``; eq (4) read as motor angle per tip angle:
  ``theta = angle / (a L0^2 + b L0 + c)`` (a negative angle is a slack cable: ``theta = 0``);
* ``L = L0 - K theta``, ``c = n! theta / L^n``, tip by :func:`softlab.models.continuous.tip`.

Planar rigs with a tip IMU (``lvpcc-joint``): the same curve from the measured tip angle over the
whole (inextensible) length, with ``n`` = the rig's ``curvature_order_count`` or 2 -- the
growing-robot paper's model tried on another robot, a baseline like ``cc``.

Flags: ``slack`` (steering angle below zero), ``angle_range`` (tip angle beyond the rig's
``max_tip_angle_rad``, outside the model's tested range), ``length_range`` (``L0`` outside the
``length_m`` limits of the length motor), ``invalid`` (an input was not finite: NaN outputs).
"""

from __future__ import annotations

import math

import numpy as np

from softlab.errors import BadInput
from softlab.estimators import Estimate
from softlab.estimators._rig import (
    column,
    geometry,
    planar_points,
    planar_to_points,
    tip_angle_channel,
)
from softlab.models import continuous

MODEL = "continuous"
SLACK = 1
ANGLE_RANGE = 2
LENGTH_RANGE = 4
INVALID = 8
FLAG_NAMES = {SLACK: "slack", ANGLE_RANGE: "angle_range", LENGTH_RANGE: "length_range",
              INVALID: "invalid"}
DEFAULT_ORDER = 2


def estimate(rig, samples, calibration=None) -> Estimate:
    """Order-n continuous-curvature estimates of every sample (see the module docstring)."""
    kinds = {a.kind for a in rig.actuators}
    if {"cable-motor", "length-motor"} <= kinds and "curvature_order_count" in rig.geometry:
        return _growing(rig, samples)
    try:
        angle, length = tip_angle_channel(rig, MODEL)
    except BadInput:
        raise BadInput(f"model '{MODEL}' does not apply to rig '{rig.name}': it needs a steering "
                       "and a length motor with encoders (a growing robot) or a planar tip "
                       "angle") from None
    return _planar(rig, samples, angle, length)


def _counter(rig, actuator, samples):
    """The encoder column of an actuator (channel named <actuator>_count, or the same index)."""
    counters = [c for c in rig.channels if c.kind == "count" and c.conversion
                and c.conversion.get("type") == "encoder"]
    named = [c for c in counters if c.name.startswith(actuator.name)]
    if len(named) != 1:
        raise BadInput(f"model '{MODEL}' on rig '{rig.name}': no encoder counter named "
                       f"'{actuator.name}_count' for the {actuator.kind} '{actuator.name}'")
    channel = named[0]
    return column(samples, channel.name, MODEL), channel.conversion


def _growing(rig, samples) -> Estimate:
    steer = next(a for a in rig.actuators if a.kind == "cable-motor")
    grow = next(a for a in rig.actuators if a.kind == "length-motor")
    order = int(geometry(rig, "curvature_order_count", MODEL))
    shortening = geometry(rig, "shortening_slope_m_per_rad", MODEL)
    gain = (geometry(rig, "cable_pull_gain_quadratic_per_m2", MODEL),
            geometry(rig, "cable_pull_gain_linear_per_m", MODEL),
            geometry(rig, "cable_pull_gain_ratio", MODEL))
    length_zero = geometry(rig, "length_at_zero_count_m", MODEL)
    growth = float(grow.parameter("growth_per_payout_ratio"))
    steer_counts, steer_conv = _counter(rig, steer, samples)
    grow_counts, grow_conv = _counter(rig, grow, samples)
    motor_angle = steer_counts * (2.0 * math.pi / steer_conv["counts_per_rev"])
    payout = grow_counts * (2.0 * math.pi * grow_conv["spool_radius_m"]
                            / grow_conv["counts_per_rev"])
    length0 = length_zero + growth * payout
    finite = np.isfinite(motor_angle) & np.isfinite(length0)
    length0 = np.where(finite, length0, length_zero)
    a, b, c = gain
    theta = np.maximum(np.where(finite, motor_angle, 0.0), 0.0) / (a * length0**2 + b * length0
                                                                    + c)
    length = continuous.length_at_angle(theta, length0, shortening)
    sharp = continuous.sharpness(order, theta, length)
    pose = continuous.tip(order, sharp, length)
    flags = np.where(finite & (motor_angle < 0), SLACK, 0).astype(np.int64)
    max_angle = rig.geometry.get("max_tip_angle_rad")
    if max_angle is not None:
        flags |= np.where(theta > float(max_angle) + 1e-12, ANGLE_RANGE, 0)
    limits = grow.limits.get("length_m")
    if limits is not None:
        flags |= np.where((length0 < limits[0] - 1e-9) | (length0 > limits[1] + 1e-9),
                          LENGTH_RANGE, 0)
    flags |= np.where(finite, 0, INVALID)
    nan = np.where(finite, 0.0, np.nan)
    tip = planar_to_points(pose[:, :2]) + nan[:, None]
    params = {"theta": theta + nan, "length0": length0 + nan, "length": length + nan,
              "sharpness": sharp + nan}
    out = Estimate(MODEL, params, tip, tip[:, None, :], ["tip"], flags, dict(FLAG_NAMES))
    out.source = f"motor counters (n = {order}, eq (4) for the steering angle)"
    return out


def _planar(rig, samples, angle, length) -> Estimate:
    order = int(rig.geometry.get("curvature_order_count", DEFAULT_ORDER))
    alpha = column(samples, angle.name, MODEL)
    names, fractions = planar_points(rig, MODEL, length)
    finite = np.isfinite(alpha)
    theta = np.where(finite, alpha, 0.0)
    sharp = continuous.sharpness(order, theta, length)
    curve = continuous.backbone(order, sharp, np.full_like(sharp, length),
                                np.append(fractions, 1.0))
    nan = np.where(finite, 0.0, np.nan)
    points = planar_to_points(curve[:, :-1, :2]) + nan[:, None, None]
    tip = planar_to_points(curve[:, -1, :2]) + nan[:, None]
    flags = np.where(finite, 0, INVALID).astype(np.int64)
    out = Estimate(MODEL, {"sharpness": sharp + nan, "alpha": alpha}, tip, points, names, flags,
                   dict(FLAG_NAMES))
    out.source = f"tip angle {angle.name} (n = {order} over the length)"
    return out
