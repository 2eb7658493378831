"""``fit-photocells`` (Squishy): the photocell law fitted on a recorded session and saved.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from softlab.errors import BadInput
from softlab.store import SessionReader


# --- Squishy's eqs 7-10 fitted to a free-space sweep (softlab fit-photocells) -----------------
def fit_photocell_session(path: str | os.PathLike, initial_s: float | None = None):
    """Read a recording with photocells 3, 4 and a tracker; fit eqs 7-10
    (:mod:`softlab.numerics.photocell_fit`): a ``PhotocellFit``."""
    from softlab.numerics import photocell_fit as pf

    path = Path(path)
    with SessionReader(path) as reader:
        rig = reader.rig()
        names = reader.channel_names("samples")
        truth_names = [c for c in reader.channel_names("truth")
                       if c not in rig.simulator_truth_names]  # what a lab's tracker gives
        if not {"photocell3", "photocell4"} <= set(names):
            raise BadInput(f"'{path}' has no photocell3 and photocell4 channels (a Squishy "
                           "recording has them)")
        n = reader.truth_rows()
        samples = reader.stream("samples", ["t", "photocell3", "photocell4"], stop=n)
        disc = int(rig.geometry.get("disc_count", 4))
        tip_cols = [f"disc{disc}_{a}" for a in "xyz"]
        base_cols = [f"disc1_{a}" for a in "xyz"]
        if {"curve_radius", "turning_angle"} <= set(truth_names):
            truth = reader.truth_on_samples(["curve_radius", "turning_angle"], stop=n)
            radius, turning = truth["curve_radius"], truth["turning_angle"]
            source = "the truth channels curve_radius, turning_angle"
        elif set(tip_cols) <= set(truth_names):
            truth = reader.truth_on_samples(tip_cols + [c for c in base_cols
                                                        if c in truth_names], stop=n)
            tip = np.column_stack([truth[c] for c in tip_cols])
            if set(base_cols) <= set(truth_names):
                tip = tip - np.column_stack([truth[c] for c in base_cols])
            radius, turning = pf.pcc_from_tip(tip, float(rig.geometry_value("length_m")))
            source = f"disc {disc}'s tracked centre (eqs 1-2 inverted)"
        else:
            raise BadInput(f"'{path}' has no tracker truth for the tip disc (disc{disc}_x/y/z) "
                           "to fit against")
        phases = [(t, info) for t, kind, info in reader.events() if kind == "phase"]
    return pf.fit_recording(samples, radius, turning, phases, rig.geometry, n, source,
                            initial_s)


def save_photocell_calibration(result, rig_name: str, path: str | os.PathLike,
                                source: str, force: bool = False) -> Path:
    """A calibration file (``softlab.calibration``) whose ``params`` are the fitted constants."""
    from softlab.formats.calibration import save_calibration as save
    from softlab.numerics.calibration import Calibration

    cal = Calibration(rig=rig_name, sensors=[], protocol="photocell-law",
                      params=result.params(), source={"session": str(source)},
                      extras={"photocell_fit": result.to_json()})
    return save(cal, path, force=force)

