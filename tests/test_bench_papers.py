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
    rows[0]["miss"] = "the twin's markers sit off the centre line"
    tuned = {"figure": "seed 9: tuned error", "paper": 4.0, "unit": "mm", "method": "cc",
             "twin": 9.0, "best_method": "", "best": None, "band": (3.0, 5.0), "kind": "tuned",
             "tuned": "stiffness_pa"}
    text = _bench().render([("seed009", [tuned, *rows], 0.0)])
    lines = text.splitlines()
    assert lines[0].startswith("TUNED TO")
    assert "paper's method on the twin" in lines[2] and "parameter set from it" in lines[2]
    # a tuned row shows the parameter it set, never a band verdict (it is no evidence)
    assert "cc 9 mm" in lines[4] and "stiffness_pa" in lines[4] and "MISSED" not in lines[4]
    start = next(i for i, line in enumerate(lines) if line.startswith("PREDICTED"))
    head = lines[start + 2]
    assert "ratio" in head and "band" in head
    first = lines[start + 4]
    assert "cc 3 mm" in first and "poly 1 mm" in first and "1.50" in first
    assert "MISSED [1.3, 2.7]" in first
    assert lines[start + 5].split("|")[0].strip() == ("missed: the twin's markers sit off the "
                                                      "centre line")
    assert "in [0, 1]" in lines[start + 6] and lines[start + 7].strip().startswith("context")


def test_every_paper_module_has_rows():
    names = sorted(p.stem for p in (ROOT / "benchmarks" / "papers").glob("seed*.py"))
    assert {"seed000", "seed003"} <= set(names)
    for name in names:
        text = (ROOT / "benchmarks" / "papers" / f"{name}.py").read_text()
        assert "def rows() -> list[dict]" in text, name
