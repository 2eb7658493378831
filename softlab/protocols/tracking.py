"""The tendon arm's tip during a move, three ways (Sperling 2018 Figs. 6.4-6.5;
``softlab tracking``).

For a ``softlab move`` session (the circle of ``protocols/circle.toml``): the tip from the EM
tracker (the truth), from the calibrated stretch sensors (the ``cc`` estimator on the calibrated
lengths) and from the motor counters (the tendon arm's forward model,
:meth:`softlab.models.ik.TendonArm.tip_from_counts`), over the ``trajectory`` phase; the RMSE
per axis of each against the tracker, and the share of samples with a slack sensor (a sensor
shorter than the rig's ``sensor_rest_length_m`` reads a constant resistance: nothing can be
estimated from it). Figures: the path seen from above with the targets (Fig. 6.4) and each
coordinate over time (Fig. 6.5), drawn by :mod:`softlab.plots.tracking`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from softlab.errors import BadInput
from softlab.models.ik import sensor_lengths_from_tracker
from softlab.numerics import metrics


@dataclass
class Tracking:
    path: Path
    calibration: str
    t: np.ndarray                  # (n,) s, the trajectory phase
    truth: np.ndarray              # (n, 3) m
    stretch: np.ndarray            # (n, 3) m
    counters: np.ndarray           # (n, 3) m
    targets: np.ndarray | None     # (M, 3) m
    slack_fraction: float | None

    def rmse(self) -> dict[str, dict[str, float]]:
        out = {}
        for name, tip in (("stretch", self.stretch), ("counters", self.counters)):
            per = metrics.rmse_per_axis(tip, self.truth)
            d = np.linalg.norm(tip - self.truth, axis=1)
            d = d[np.isfinite(d)]
            out[name] = {"x_m": float(per[0]), "y_m": float(per[1]), "z_m": float(per[2]),
                         "total_m": float(np.sqrt(np.mean(d**2))) if d.size else math.nan}
        return out

    def to_json(self) -> dict[str, Any]:
        return {"session": str(self.path), "calibration": self.calibration,
                "samples": int(len(self.t)), "rmse": self.rmse(),
                "slack_fraction": self.slack_fraction}


def tracking(path: str | os.PathLike, calibration: str | os.PathLike) -> Tracking:
    """The three tips of a move session's trajectory phase (module docstring)."""
    from softlab.estimators import get
    from softlab.formats.calibration import load_calibration
    from softlab.models.ik import TendonArm
    from softlab.rigs import counter_channels
    from softlab.store import SessionReader

    path = Path(path)
    with SessionReader(path) as reader:
        rig = reader.rig()
        if not {"tip_x", "tip_y", "tip_z"} <= set(reader.channel_names("truth")):
            raise BadInput(f"'{path}' has no tracked tip (truth tip_x, tip_y, tip_z)")
        n = reader.truth_rows()
        samples = reader.stream("samples", stop=n)
        truth = reader.truth_on_samples(stop=n)  # the tracker's, at the samples' times
        events = reader.events()
        move = reader.stream("move") if reader.has_stream("move") else None
    cal = load_calibration(calibration)
    cal.check_rig(rig)
    try:
        arm = TendonArm.from_rig(rig)
    except Exception as exc:  # noqa: BLE001 - a rig without tendon motors
        raise BadInput(f"rig '{rig.name}' is not a tendon arm: {exc}") from None
    counters = [c for _, c in counter_channels(rig)]
    stretch = get("cc")(rig, samples, cal).tip
    counts = np.column_stack([samples[c] for c in counters])
    from_counts = arm.tip_from_counts(counts)
    true = np.column_stack([truth[f"tip_{a}"] for a in "xyz"])
    phases = [(t, info.get("name")) for t, kind, info in events if kind == "phase"]
    start = next((t for t, name in phases if name == "trajectory"), None)
    if start is None:
        raise BadInput(f"'{path}' has no 'trajectory' phase: record it with softlab move "
                       "--trajectory protocols/circle.toml")
    sel = samples["t"] >= start
    slack = None
    rest = rig.geometry.get("sensor_rest_length_m")
    chans = [rig.channel(s.sensor) for s in cal.sensors]
    if rest is not None and chans and all(c.radius_m is not None and c.angle_rad is not None
                                          for c in chans):
        # each sensor's length from the tracked tip through the kinematics (Sperling 2018 sec. 6.1)
        lengths = sensor_lengths_from_tracker(true[sel], np.array([c.radius_m for c in chans]),
                                              np.array([c.angle_rad for c in chans]))
        slack = float(np.mean(np.any(lengths < float(rest), axis=1)))
    targets = None
    if move is not None and all(f"target_{a}" in move for a in "xyz"):
        targets = np.column_stack([move[f"target_{a}"] for a in "xyz"])
    return Tracking(path, str(calibration), samples["t"][sel], true[sel], stretch[sel],
                    from_counts[sel], targets, slack)


__all__ = ["Tracking", "tracking"]
