"""``softlab steer`` and ``softlab fit``: the growing robot's steering and its fit.

Thin: parse, call :mod:`softlab.protocols.growing_steering` /
:mod:`softlab.numerics.growing_fit`, print Table I (percent of L0, the best order per length in
bold), K(L0) and eq. (4).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from softlab.commands.ui import (
    SetOption,
    Table,
    TrackerOpt,
    input_argument,
    output_option,
    param_options,
    protocol_sets,
)
from softlab.params.growing import STEERING


def _orders(text: str) -> tuple[int, ...]:
    from softlab.errors import BadInput

    try:
        if "-" in text:
            lo, hi = (int(v) for v in text.split("-", 1))
            values = tuple(range(lo, hi + 1))
        else:
            values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise BadInput(f"--orders expects 1-5 or 1,2,3, got '{text}'") from None
    if not values or min(values) < 1:
        raise BadInput(f"--orders expects orders >= 1, got '{text}'")
    return values


def table_one(result) -> Table:
    """Table I: error in percent of L0 per length and order, the best per length in bold."""
    t = Table(title="the growing-robot paper Table I: tip error, % of the initial length L0")
    t.add_column("L0 (m)", justify="right")
    for n in result.orders:
        t.add_column(f"n = {n}", justify="right")
    t.add_column("K (mm/rad)\nbest n", justify="right")
    for g in result.groups:
        best = g.best
        cells = [f"{g.length0_measured:.3f}"]
        for n in result.orders:
            text = f"{g.fits[n].percent:.2f} %"
            cells.append(f"[bold]{text}[/bold]" if n == best else text)
        cells.append(f"{g.fits[best].K * 1e3:.1f}")
        t.add_row(*cells)
    means = [result.mean_percent(n) for n in result.orders]
    cells = ["mean"]
    for n, m in zip(result.orders, means, strict=True):
        cells.append(f"[bold]{m:.2f} %[/bold]" if n == result.best_overall else f"{m:.2f} %")
    t.add_row(*cells, "")
    return t


def register(app: typer.Typer) -> None:
    """Add ``steer`` and ``fit`` to the softlab CLI."""

    @app.command()
    @param_options(STEERING)
    def steer(
        protocol: Annotated[Path, input_argument(
            help="A growing-steering protocol: a file or a built-in name (growing-steering).")],
        output: Annotated[Path | None, output_option(
            "--output", "-o", help="Session file to write (.h5).")] = None,
        device: Annotated[str, typer.Option(
            "--device", "-d", help="Device URL: sim://growing-robot[?clock=virtual], a "
            "serial port or a pyserial URL.")] = "sim://growing-robot",
        tracker: TrackerOpt = None,
        force: Annotated[bool, typer.Option(
            "--force/--no-force", help="Overwrite the output.")] = False,
        no_wire: Annotated[bool, typer.Option(
            "--no-wire", help="Do not keep the raw wire traffic.")] = False,
        dry_run: Annotated[bool, typer.Option(
            "--dry-run", help="Check the whole plan against the rig's limits; move nothing.")]
        = False,
        sets: SetOption = None,
        named: dict[str, Any] | None = None,
    ) -> None:
        """Static steering at several everted lengths (the growing-robot paper, sec. IV-B), for
        softlab fit.

        Example: softlab steer growing-steering -o steer.h5
        """
        from softlab.commands.ui import LiveDisplay, err, finish_run, out, print_result
        from softlab.device import open_device
        from softlab.errors import BadInput
        from softlab.protocols import growing_steering as gs
        from softlab.rigs import load_rig
        from softlab.store import check_output

        spec = gs.load_spec(protocol, {**protocol_sets(sets), **(named or {})})
        if dry_run:
            steps = gs.plan(spec, load_rig(spec.rig))
            poses = sum(1 for m in steps if m.kind == "phase" and m.args["name"] == "pose")
            out.print(f"{spec.source}: {len(spec.lengths_m)} lengths x {spec.steps} poses = "
                      f"{poses} poses, {len(steps)} plan steps, at most "
                      f"{gs.expected_duration(steps):.0f} s; all within the rig's limits (dry "
                      "run: nothing sent)")
            return
        if output is None:
            raise BadInput("steer needs --output FILE.h5 (or --dry-run)")
        check_output(output, force)
        with open_device(device, wire_log=not no_wire, tracker=tracker) as dev:
            budget = gs.expected_duration(gs.plan(spec, dev.rig))
            with LiveDisplay(err, budget, f"steering {dev.rig.name} (at most)") as display:
                result = gs.run(dev, spec, output, force=force, wire=not no_wire,
                                subscribers=[display])
        print_result(result, output)
        finish_run(result)

    @app.command()
    def fit(
        file: Annotated[Path, input_argument(help="A growing-steering session (softlab "
                                             "steer).")],
        orders: Annotated[str, typer.Option(
            "--orders", help="Orders n to fit: 1-5 (the paper's search) or 1,2,3.")] = "1-5",
        plot: Annotated[Path | None, output_option(
            "--plot", help="Folder for Fig. 3 and Fig. 4 (PNG).")] = None,
        force: Annotated[bool, typer.Option("--force", help="Overwrite the figures.")] = False,
        as_json: Annotated[bool, typer.Option("--json", help="Print SI values as JSON.")]
        = False,
    ) -> None:
        """The growing robot: fit order n, L0, K, c per everted length; Table I, Fig. 3, eq. (4).

        Also eq. (4)'s cable pull P(L0, theta) over every pose, and K(L0).

        Example: softlab fit steer.h5 --plot figs/
        """
        from softlab.commands.ui import err, out
        from softlab.plots.growing import write_figures
        from softlab.protocols.growing_steering import fit_session

        result = fit_session(file, _orders(orders))
        files = (write_figures(result, plot, force=force, inputs=[file]) if plot is not None
                 else [])
        if as_json:
            print(json.dumps({**result.to_json(), "plots": [str(p) for p in files]}, indent=2))
            return
        out.print(table_one(result))
        k = result.k_poly
        terms = " + ".join(f"{c * 1e3:.4g} L0^{len(k) - 1 - i}" for i, c in enumerate(k))
        out.print(f"best order overall: n = {result.best_overall}; K(L0) = {terms} mm/rad "
                  "(L0 in m)", highlight=False)
        p = result.pull_coefficients
        out.print(f"eq. (4): P(L0, θ) = ({p['a']:.3f} L0² + {p['b']:.3f} L0 + {p['g']:.3f}) θ "
                  f"(rad; RMS {result.pull_rms_rad:.3f} rad); the paper: (-1.079 L0² + "
                  "0.640 L0 + 5.576) θ", highlight=False)
        for note in result.notes:
            out.print(f"note: {note}", highlight=False)
        for path in files:
            err.print(f"plot: {path}", markup=False)
