"""benchmarks/bench_papers.py's row format and table (the rows themselves are benchmarks)."""

from __future__ import annotations

import importlib.util

from .conftest import ROOT


def _bench():
    spec = importlib.util.spec_from_file_location("bench_papers", ROOT / "benchmarks" /
                                                  "bench_papers.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_table_gives_ratio_and_band_and_says_missed_plainly():
    rows = [
        {"figure": "seed 9: error", "paper": 2.0, "unit": "mm", "method": "cc", "twin": 3.0,
         "best_method": "poly", "best": 1.0, "band": (1.3, 2.7)},
        {"figure": "seed 9: shape", "paper": "bends", "unit": "", "method": "cc", "twin": 0.5,
         "best_method": "", "best": None, "band": (0.0, 1.0), "note": "context"},
    ]
    text = _bench().render([("seed009", rows, 0.0)])
    lines = text.splitlines()
    assert "paper's method on the twin" in lines[0] and "ratio" in lines[0]
    assert "cc 3 mm" in lines[2] and "poly 1 mm" in lines[2] and "1.50" in lines[2]
    assert "MISSED [1.3, 2.7]" in lines[2]
    assert "in [0, 1]" in lines[3] and lines[4].strip().startswith("context")


def test_every_paper_module_has_rows():
    names = sorted(p.stem for p in (ROOT / "benchmarks" / "papers").glob("seed*.py"))
    assert {"seed000", "seed003"} <= set(names)
    for name in names:
        text = (ROOT / "benchmarks" / "papers" / f"{name}.py").read_text()
        assert "def rows() -> list[dict]" in text, name
