"""Seed 000 (Sorensen & Killpack, LVPCC) on the lvpcc-joint twin: the paper's figures.

``rows()`` records ``protocols/lvpcc-56.toml`` (56 loaded configurations, 2 s holds at 100 Hz) on
``sim://lvpcc-joint`` in virtual time with the rig's noise and errors, runs ``softlab estimate
--model all`` and returns one row per published figure (see ``benchmarks/bench_papers.py`` for
the row format). The paper's methods are CC and LVPCC; softlab's best is the lowest of every
model that applies (cc, lvpcc, poly, continuous).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from softlab.device import open_device
from softlab.protocols import configurations as conf
from softlab.protocols.estimate import estimate_session

ROOT = Path(__file__).resolve().parents[2]
PROTOCOL = ROOT / "protocols" / "lvpcc-56.toml"
DEVICE = "sim://lvpcc-joint?clock=virtual&seed=56"
MM = 1e3
BAND = 0.35   # issue 14: each within +-35 %


def measure() -> dict[str, dict]:
    """Metrics of every applicable model on one recording of the 56 configurations."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "lvpcc-56.h5"
        with open_device(DEVICE) as dev:
            result = conf.run(dev, conf.load_spec(PROTOCOL), path, force=True, wire=False)
        if result.exit_status != "ok":
            raise RuntimeError(f"recording lvpcc-56 failed: {result.reason}")
        report = estimate_session(path, "all")
    return {r.model: r.metrics for r in report.results if r.skipped is None}


def _value(metrics: dict, what: str) -> float:
    c = metrics["configurations"]
    if what == "config_median":
        return c["config_median_mean_m"] * MM
    if what == "window_mean":
        return c["window_marker_error_mean_m"] * MM
    if what == "window_median":
        return c["window_marker_error_median_m"] * MM
    return metrics["marker_error_per_marker_m"][what] * MM


def rows() -> list[dict]:
    models = measure()
    out = []
    spec = [
        ("seed 000 sec. VI: CC average median error, 56 configurations", 16.61, "cc",
         "config_median", True),
        ("seed 000 sec. VI: LVPCC average median error, 56 configurations", 2.35, "lvpcc",
         "config_median", True),
        ("seed 000 Fig. 8: CC mean error, all markers and configurations", 17.05, "cc",
         "window_mean", False),
        ("seed 000 Fig. 8: CC median error, all markers and configurations", 12.81, "cc",
         "window_median", False),
        ("seed 000 Fig. 8: LVPCC mean error, all markers and configurations", 2.55, "lvpcc",
         "window_mean", False),
        ("seed 000 Fig. 8: LVPCC median error, all markers and configurations", 2.28, "lvpcc",
         "window_median", False),
        ("seed 000 Fig. 7: CC error at marker 0 (proximal)", 1.05, "cc", "marker0", False),
        ("seed 000 Fig. 7: CC error at marker 9 (distal)", 33.69, "cc", "marker9", False),
        ("seed 000 Fig. 7: LVPCC error at marker 0 (proximal)", 2.43, "lvpcc", "marker0", False),
        ("seed 000 Fig. 7: LVPCC error at marker 9 (distal)", 2.6, "lvpcc", "marker9", False),
    ]
    for figure, paper, method, what, banded in spec:
        values = {name: _value(m, what) for name, m in models.items()}
        best = min(values, key=values.get)
        out.append({
            "figure": figure, "paper": paper, "unit": "mm", "method": method,
            "twin": values[method], "best_method": best, "best": values[best],
            "band": (paper * (1 - BAND), paper * (1 + BAND)) if banded else None,
        })
    return out
