"""Maselli et al. (Maselli et al., I-Support with Electrolycra strips) on its twins: Table II.

The paper's method, end to end in virtual time: the Electrolycra load/unload curves from the
tensile twin (``protocols/electrolycra-load-unload.toml``, seed 1), transferred to the six strips
of the I-Support twin with R0 from a tare (``protocols/isupport-pattern1.toml`` / ``-pattern2``,
seed 3, three repeats as in the paper), then ``softlab.models.cc`` on the six calibrated lengths
and the paper's output filter (a 50th-order FIR at 0.01): tip RMSE per axis against the Vicon-like
truth. "Best" is the same without the output filter, or with the rig's Table I curves, whichever
is lower ("rig": Table I's published curves instead of the tensile twin's).
Run: ``python benchmarks/papers/seed002.py [repeats]``.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

from softlab.device import open_device
from softlab.formats.calibration import save_calibration
from softlab.models import cc
from softlab.numerics.calibration import zero_phase_lowpass
from softlab.protocols import calibrate as pc

TABLE_II_MM = {"pattern1": (9.9, 6.7, 10.6), "pattern2": (10.0, 11.4, 4.2)}
REPEATS = 3             # each pattern three times, as in the paper


def _calibrate(url, protocol, path, overrides):
    proto = pc.load_protocol(protocol, overrides)
    with open_device(url) as dev:
        outcome = pc.run(dev, proto, path, force=True)
    if outcome.error is not None:
        raise outcome.error
    return outcome


def _tip_rmse(path: Path, cal, filtered: bool) -> np.ndarray:
    rec = pc.read_recording(path)
    start, end = rec.phases("pattern")[0][:2]
    mask = rec.window(start, end)
    res = cal.apply(rec.columns)
    names = cal.sensor_names
    lengths = np.column_stack([res.lengths[n] for n in names])
    channels = [rec.rig.channel(n) for n in names]
    radius = np.array([c.radius_m for c in channels])
    angles = np.array([c.angle_rad for c in channels])
    tip = cc.tip(*cc.config_from_lengths(lengths, radius, angles))
    if filtered:
        tip = np.column_stack([zero_phase_lowpass(tip[:, i], 51, 0.01) for i in range(3)])
    true = np.column_stack([rec.columns[f"tip_{a}"] for a in "xyz"])
    return np.sqrt(np.mean((tip - true)[mask] ** 2, axis=0))


def measure(repeats: int = 3) -> dict:
    out = {}
    with tempfile.TemporaryDirectory(prefix="seed002-") as tmp:
        tmp = Path(tmp)
        material = tmp / "electrolycra.h5"
        outcome = _calibrate("sim://tensile?seed=1&clock=virtual", "electrolycra-load-unload",
                             tmp / "tensile-run.h5", {})
        save_calibration(outcome.calibration, material, force=True)
        for pattern in TABLE_II_MM:
            runs = {}
            for source in ("tensile", "rig"):
                path = tmp / f"{pattern}-{source}.h5"
                mat = str(material) if source == "tensile" else "rig"
                cal = _calibrate("sim://isupport?seed=3&clock=virtual", f"isupport-{pattern}",
                                 path, {"repeats": repeats, "material": mat}).calibration
                runs[source] = {"filtered": _tip_rmse(path, cal, True),
                                "raw": _tip_rmse(path, cal, False)}
            out[pattern] = runs
    return out


def rows() -> list[dict]:
    return table_rows(REPEATS)


def table_rows(repeats: int) -> list[dict]:
    """bench_papers.py's rows: figure, paper, unit, method, twin, best_method, best, band."""
    measured = measure(repeats)
    table = []
    for pattern, paper in TABLE_II_MM.items():
        m = measured[pattern]
        method = m["tensile"]["filtered"] * 1000
        options = {f"{s}, {k}": m[s][k] * 1000 for s in m for k in m[s]}
        for i, (axis, p) in enumerate(zip("xyz", paper, strict=True)):
            best = min(options, key=lambda k, i=i: options[k][i])
            table.append({
                "figure": f"Maselli et al. Table II: {pattern} tip RMSE {axis}",
                "paper": p, "unit": "mm",
                "method": "cc on load/unload strips (tensile curves), FIR",
                "twin": round(float(method[i]), 2),
                "best_method": f"cc ({best})", "best": round(float(options[best][i]), 2),
                "band": (p / 2, 2 * p), "kind": "predicted",
                "miss": "the twin's actuator swing was set from the paper's amplitudes, not "
                        "its errors; the strips' material is the tensile twin's",
            })
    return table


if __name__ == "__main__":
    for row in table_rows(int(sys.argv[1]) if len(sys.argv) > 1 else REPEATS):
        print(row)
