"""Each paper's figure against its method on the twin and softlab's best (issue 14, item 4).

Run: ``python benchmarks/bench_papers.py [seed000 seed003 ...]`` (``make bench`` runs it too).

Prints one table: paper figure | the paper's method on the twin | softlab's best method on the
twin | ratio (the paper's method on the twin / the published figure), and whether a figure with
a band (issue 14, item 3) lands in it. The rows come from ``benchmarks/papers/seed*.py``, every
one found there; each module has ``rows() -> list[dict]``, one dict per figure:

    figure       str             the paper's figure and where it is printed
    paper        float | str     the published value (a str for a qualitative finding)
    unit         str             of paper, twin and best ("mm", "deg", "1")
    method       str             the paper's method, as run on the twin
    twin         float           its value on the twin
    best_method  str             softlab's best method on the twin ("" when there is none)
    best         float | None    its value
    band         (lo, hi) | None the accepted range of ``twin`` (issue 14), if any
    note         str, optional   one line of context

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


def render(groups) -> str:
    header = ("paper figure", "paper", "paper's method on the twin",
              "softlab's best on the twin", "ratio", "band")
    lines = []
    table = []
    for _, rows, _ in groups:
        for r in rows:
            unit = r.get("unit", "")
            ratio = (f"{r['twin'] / r['paper']:.2f}" if isinstance(r["paper"], int | float)
                     and r["paper"] else "-")
            band = r.get("band")
            verdict = "-"
            if band is not None:
                ok = band[0] <= r["twin"] <= band[1]
                verdict = f"{'in' if ok else 'MISSED'} [{band[0]:.3g}, {band[1]:.3g}]"
            best = (f"{r['best_method']} {_num(r.get('best'), unit)}" if r.get("best_method")
                    else "-")
            table.append((r["figure"], _num(r["paper"], unit),
                          f"{r['method']} {_num(r['twin'], unit)}", best, ratio, verdict))
            if r.get("note"):
                table.append(("  " + r["note"], "", "", "", "", ""))
    widths = [max(len(row[i]) for row in [header, *table]) for i in range(len(header))]
    fmt = " | ".join(f"{{:{w}}}" for w in widths)
    lines.append(fmt.format(*header))
    lines.append("-+-".join("-" * w for w in widths))
    lines += [fmt.format(*row) for row in table]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    groups = load_rows(argv)
    print(render(groups))
    print("\n" + ", ".join(f"{name}: {took:.0f} s" for name, _, took in groups))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
