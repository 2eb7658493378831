"""``softlab sim describe``: one simulated unit against its rig file (issue 21).

Every simulated unit differs a little from the rig file that the estimators read (sensor and
tendon angles, radii, rest lengths, anchors: a lab's measuring tolerances), drawn from the unit
number; this prints them, in mm and degrees for a person (``--json``: SI).
"""

from __future__ import annotations

import json
import math
from typing import Annotated
from urllib.parse import parse_qs, urlsplit

import typer

from softlab.commands.ui import Table, out
from softlab.errors import BadInput

_SHOWN = {"m": ("mm", 1000.0), "rad": ("deg", 180.0 / math.pi), "ratio": ("", 1.0)}


def sim_describe(
    device: Annotated[str, typer.Argument(
        help="A simulated rig and its unit: 'sperling-arm?unit=3', 'sim://lvpcc-joint?unit=1' "
             "or './my-arm.toml?unit=2' (seed: the run's noise, not the unit).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print as JSON (SI units).")] = False,
) -> None:
    """Print a simulated unit's own geometry against its rig file's nominal values.

    Example: softlab sim describe "sperling-arm?unit=3"
    """
    import numpy as np

    from softlab.device import SIM_OPTIONS
    from softlab.device.sim import make_board
    from softlab.params import parse_texts
    from softlab.rigs import load_rig

    url = device if "://" in device else f"sim://{device}"
    parts = urlsplit(url)
    if parts.scheme != "sim":
        raise BadInput(f"'{device}' is not a simulated rig (use RIG?unit=N or sim://RIG?unit=N)")
    name = (parts.netloc + parts.path).strip("/") if not parts.netloc.startswith(".") else (
        parts.netloc + parts.path)
    if not name:
        raise BadInput(f"'{device}' names no rig (e.g. sperling-arm?unit=3)")
    try:
        pairs = parse_qs(parts.query, keep_blank_values=True, strict_parsing=bool(parts.query))
    except ValueError:
        raise BadInput(f"'{device}': malformed query '{parts.query}' (use key=value&...)") \
            from None
    opts = parse_texts({k: v[-1] for k, v in pairs.items()}, SIM_OPTIONS, f"'{device}'")
    rig = load_rig(name)
    seed, unit, noise = opts.get("seed", 0), opts.get("unit", 0), opts.get("noise", 1.0)
    plant = make_board(rig, seed=seed, noise=noise, unit=unit).plant
    describe = getattr(plant, "describe", None)
    table = describe() if describe is not None else {}
    if as_json:
        print(json.dumps({"rig": rig.name, "unit": unit, "seed": seed, "noise": noise,
                          "quantities": {k: {"nominal": np.asarray(v[0]).tolist(),
                                             "actual": np.asarray(v[1]).tolist(), "unit": v[2]}
                                         for k, v in table.items()}}, indent=2))
        return
    out.print(f"[bold]{rig.name}[/bold] unit {unit} (seed {seed}: the run's noise; noise "
              f"{noise:g})")
    if not table:
        out.print(f"the {rig.simulator} simulator draws no unit-to-unit errors")
        return
    t = Table(title="this unit against its rig file (the estimators read the nominal values)")
    for col in ("quantity", "unit", "nominal", "this unit", "error"):
        t.add_column(col, justify="left" if col == "quantity" else "right")
    for key, (nominal, actual, si) in table.items():
        shown, factor = _SHOWN.get(si, (si, 1.0))
        nominal, actual = np.atleast_1d(nominal), np.atleast_1d(actual)
        for i, (a, b) in enumerate(zip(nominal, actual, strict=True)):
            label = key if len(nominal) == 1 else f"{key} {i + 1}"
            t.add_row(label, shown, f"{a * factor:.3f}", f"{b * factor:.4f}",
                      f"{(b - a) * factor:+.4f}")
    out.print(t)


def register(app: typer.Typer) -> None:
    from softlab.commands.record import sim_app

    sim_app.command("describe")(sim_describe)
