"""Sperling 2018 (Sperling 2018, the tendon arm with stretch sensors) on the sperling-arm twin.

``rows()`` runs the thesis's open-loop experiment (ch. 6) on ``sim://sperling-arm`` in virtual
time: the stretch sensors calibrated by Algorithm 2 (``softlab calibrate -p sperling-cycles``,
3rd-order polynomials, first cycle discarded; ``c_max`` 360 counts so the calibration spans the
circle's sensor lengths), then ``protocols/circle.toml`` run for three turns (the thesis's
Figs 6.4-6.5 run over time), and the tip estimated from the calibrated sensors by constant
curvature, the thesis's method (``softlab estimate --model cc --calibration``). The same circle
on the twin with the tendons' tube friction set to zero shows what friction does. Thesis
figures are qualitative: x falls short of the commanded circle (friction, ch. 6), the sensors'
bending direction matches, their amplitude shrinks over time.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import tempfile
from pathlib import Path

import h5py
import numpy as np

from softlab.cli import main as softlab
from softlab.device import open_device
from softlab.protocols import move as mv
from softlab.rigs import load_rig, parse_rig
from softlab.store import SessionReader

ROOT = Path(__file__).resolve().parents[2]
CIRCLE = ROOT / "protocols" / "circle.toml"
DEVICE = "sim://sperling-arm?clock=virtual&seed=3"
TURNS = 3


def _cli(*args) -> dict:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        code = softlab([str(a) for a in args])
    if code:
        raise RuntimeError(f"softlab {' '.join(map(str, args))} failed ({code})")
    text = out.getvalue()
    return json.loads(text[text.index("{"):])


def _circle_file(folder: Path) -> Path:
    text = CIRCLE.read_text()
    text = re.sub(r"points_count = \d+", f"points_count = {12 * TURNS}", text)
    text = re.sub(r"turns_count = [0-9.]+", f"turns_count = {float(TURNS)}", text)
    path = folder / "circle-3.toml"
    path.write_text(text)
    return path


def _move(rig, trajectory, path: Path):
    with open_device(DEVICE, rig=rig) as dev:
        mv.move(dev, path, trajectory, force=True, wire=False)
    with SessionReader(path) as r:
        return r.stream("move"), r.stream("truth")


def _amplitudes(points) -> tuple[float, float]:
    """Least-squares scale of the reached x and y on the commanded ones."""
    out = []
    for axis in ("x", "y"):
        a = np.column_stack([np.ones(len(points["t"])), points[f"target_{axis}"]])
        out.append(float(np.linalg.lstsq(a, points[f"tip_{axis}"], rcond=None)[0][1]))
    return out[0], out[1]


def _direction_and_amplitude(truth, points, estimate):
    """At every recorded point: the bending direction error (deg) and |estimate| / |true|."""
    idx = np.clip(np.searchsorted(truth["t"], points["t"]) - 1, 0, len(truth["t"]) - 1)
    true = np.column_stack([truth["tip_x"], truth["tip_y"]])[idx]
    est = estimate[idx, :2]
    err = np.degrees(np.angle(np.exp(1j * (np.arctan2(est[:, 1], est[:, 0])
                                           - np.arctan2(true[:, 1], true[:, 0])))))
    return err, np.hypot(*est.T) / np.hypot(*true.T)


def measure() -> dict:
    rig = load_rig("sperling-arm")
    frictionless = parse_rig(re.sub(r"tube_friction_ratio = [0-9.]+", "tube_friction_ratio = 0.0",
                                    rig.text), source="sperling-arm without tube friction")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        trajectory = mv.load_trajectory(_circle_file(tmp))
        cal = tmp / "cal.h5"
        _cli("calibrate", "-d", DEVICE, "-p", "sperling-cycles", "--c-max", "360",
             "-o", cal, "--json")
        points, truth = _move(rig, trajectory, tmp / "circle.h5")
        points0, _ = _move(frictionless, trajectory, tmp / "circle-0.h5")
        out = {}
        for source, extra in (("stretch", ["--calibration", cal]), ("counters", [])):
            _cli("estimate", tmp / "circle.h5", "--model", "cc", "-o", tmp / f"{source}.h5",
                 "--json", *extra)
            with h5py.File(tmp / f"{source}.h5", "r") as f:
                out[source] = _direction_and_amplitude(truth, points, f["estimates/cc/tip"][:])
    return {"amp": _amplitudes(points), "amp0": _amplitudes(points0), **out}


def rows() -> list[dict]:
    m = measure()
    (ax, ay), (ax0, ay0) = m["amp"], m["amp0"]
    n = 12

    def rms(a):
        return float(np.sqrt(np.mean(a**2)))

    def shrink(amp):
        return float(amp[-n:].mean() / amp[:n].mean())

    d_stretch, a_stretch = m["stretch"]
    d_count, a_count = m["counters"]
    stretch = "cc from stretch (3rd order)"
    best_dir = "cc from counters" if rms(d_count) < rms(d_stretch) else stretch
    return [
        {"figure": "Sperling 2018 Fig. 6.4: open-loop circle, reached / commanded x amplitude",
         "paper": "x falls short", "unit": "", "method": "cc-tendon IK, open loop", "twin": ax,
         "best_method": "", "best": None, "band": None, "kind": "tuned",
         "tuned": "tendon 2's tube_wrap_angle_rad (3 pi / 2)",
         "note": f"y amplitude {ay:.3f}; without tube friction x {ax0:.3f}, y {ay0:.3f}"},
        {"figure": "Sperling 2018 ch. 6: x shortfall beyond y's (x / y amplitude; friction)",
         "paper": "x short (friction)", "unit": "", "method": "cc-tendon IK, open loop",
         "twin": ax / ay, "best_method": "", "best": None, "band": (0.0, 0.97),
         "kind": "tuned", "tuned": "tendon 2's tube_wrap_angle_rad (3 pi / 2)",
         "note": f"without tube friction x / y = {ax0 / ay0:.3f}"},
        {"figure": "Sperling 2018 Figs 6.4-6.5: bending direction from the stretch sensors, "
                   "rms error",
         "paper": "matches", "unit": "deg", "method": "cc from stretch (3rd order)",
         "twin": rms(d_stretch), "best_method": best_dir,
         "best": min(rms(d_stretch), rms(d_count)), "band": (0.0, 10.0),
         "kind": "predicted",
         "miss": "the unit's sensor angle errors (+-2 deg) and the sensors' hysteresis",
         "note": f"cc from counters {rms(d_count):.2f} deg"},
        {"figure": f"Sperling 2018 Fig. 6.5: stretch-sensor amplitude, turn {TURNS} / turn 1",
         "paper": "shrinks over time", "unit": "", "method": "cc from stretch (3rd order)",
         "twin": shrink(a_stretch), "best_method": "cc from counters",
         "best": shrink(a_count), "band": (0.0, 0.99), "kind": "tuned",
         "tuned": "DECAY_TRAVEL (0.3 over 2.0 strain travel)",
         "note": f"|estimate| / |true| turn 1 {a_stretch[:n].mean():.3f}, "
                 f"turn {TURNS} {a_stretch[-n:].mean():.3f}"},
    ]
