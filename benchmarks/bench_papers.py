"""Each paper's figure against its method on the twin and softlab's best (issue 14, item 4).

Run: ``python benchmarks/bench_papers.py [seed000 seed003 ...]`` (``make bench`` runs it too).

Prints two tables (issue 21, "tuning is not evidence"): **tuned to**, the figures that twin
parameters were set from (docs/simulators.md lists each parameter with its figure; shown for
completeness, they are no evidence), and **predicted**, every other figure: paper figure | the
paper's method on the twin | softlab's best method on the twin | ratio (the paper's method on
the twin / the published figure), and whether it lands in its band (written in
docs/simulators.md before the run); a predicted row that misses says so, with its reason. The
rows come from ``benchmarks/papers/seed*.py``, every one found there; each module has
``rows() -> list[dict]``, one dict per figure:

    figure       str             the paper's figure and where it is printed
    paper        float | str     the published value (a str for a qualitative finding)
    unit         str             of paper, twin and best ("mm", "deg", "1")
    method       str             the paper's method, as run on the twin
    twin         float           its value on the twin
    best_method  str             softlab's best method on the twin ("" when there is none)
    best         float | None    its value
    band         (lo, hi) | None the accepted range of ``twin`` (issue 14), if any
    note         str, optional   one line of context
    kind         str             "tuned" (a parameter was set from this figure) or "predicted"
    tuned        str             for "tuned": which parameter(s) it set
    miss         str             for "predicted": why it may miss its band (printed on a miss)

A figure that got worse on a fairer twin is printed as plainly as one that got better.
"""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
PAPERS = HERE / "papers"


def load_rows(names: list[str]) -> list[tuple[str, list[dict], float]]:
    out = []
    for path in sorted(PAPERS.glob("seed*.py")):
        if names and path.stem not in names:
            continue
        spec = importlib.util.spec_from_file_location(f"papers_{path.stem}", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        start = time.perf_counter()
        rows = module.rows()
        out.append((path.stem, rows, time.perf_counter() - start))
    return out


def _num(v, unit) -> str:
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
    return f"{v:.3g} {unit}".strip()


def _table(header, table) -> list[str]:
    widths = [max(len(row[i]) for row in [header, *table]) for i in range(len(header))]
    fmt = " | ".join(f"{{:{w}}}" for w in widths)
    return [fmt.format(*header), "-+-".join("-" * w for w in widths),
            *(fmt.format(*row) for row in table)]


def render(groups) -> str:
    """The two tables: tuned to (first), predicted (second)."""
    tables = {"tuned": [], "predicted": []}
    for _, rows, _ in groups:
        for r in rows:
            kind = r.get("kind", "predicted")
            if kind not in tables:
                raise ValueError(f"row '{r['figure']}': kind must be 'tuned' or 'predicted'")
            unit = r.get("unit", "")
            ratio = (f"{r['twin'] / r['paper']:.2f}" if isinstance(r["paper"], int | float)
                     and r["paper"] else "-")
            band = r.get("band")
            missed = False
            if kind == "tuned":
                verdict = r.get("tuned", "")
            elif band is not None:
                missed = not band[0] <= r["twin"] <= band[1]
                verdict = f"{'MISSED' if missed else 'in'} [{band[0]:.3g}, {band[1]:.3g}]"
            else:
                verdict = "-"
            best = (f"{r['best_method']} {_num(r.get('best'), unit)}" if r.get("best_method")
                    else "-")
            rows_out = tables[kind]
            rows_out.append((r["figure"], _num(r["paper"], unit),
                             f"{r['method']} {_num(r['twin'], unit)}", best, ratio, verdict))
            if r.get("note"):
                rows_out.append(("  " + r["note"], "", "", "", "", ""))
            if missed:
                rows_out.append(("  missed: " + r.get("miss", "no reason given"), "", "", "",
                                 "", ""))
    lines = []
    head = ("paper figure", "paper", "paper's method on the twin", "softlab's best on the twin",
            "ratio")
    if tables["tuned"]:
        lines += ["TUNED TO: twin parameters were set from these figures (docs/simulators.md); "
                  "shown for completeness, not evidence", ""]
        lines += _table((*head, "parameter set from it"), tables["tuned"])
        lines.append("")
    lines += ["PREDICTED: no parameter was set from these; bands written in "
              "docs/simulators.md before the run", ""]
    lines += _table((*head, "band"), tables["predicted"])
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    known = sorted(p.stem for p in PAPERS.glob("seed*.py"))
    unknown = [a for a in argv if a not in known]
    if unknown:     # (--help among them) a misspelt paper would print an empty table
        print(f"usage: python benchmarks/bench_papers.py [{' '.join(known)}]\n"
              f"not a paper here: {', '.join(unknown)}", file=sys.stderr)
        return 2
    groups = load_rows(argv)
    print(render(groups))
    print("\n" + ", ".join(f"{name}: {took:.0f} s" for name, _, took in groups))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
