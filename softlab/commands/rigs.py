"""``softlab rigs``: list the rig descriptions, or show one."""

from __future__ import annotations

import json
from typing import Annotated

import typer

from softlab.commands.ui import Table, out

rigs_app = typer.Typer(help="List the rig descriptions, or show one.", invoke_without_command=True,
                       no_args_is_help=False)


@rigs_app.callback()
def rigs_list(ctx: typer.Context) -> None:
    """List the built-in rigs (``softlab rigs show NAME`` prints one)."""
    if ctx.invoked_subcommand is not None:
        return
    from softlab.rigs import builtin_rig_names, load_rig

    table = Table(title="Built-in rigs", show_lines=False)
    for col in ("name", "title", "channels", "truth", "actuators", "simulated"):
        table.add_column(col)
    from softlab.device.sim import has_simulator

    for name in builtin_rig_names():
        rig = load_rig(name)
        table.add_row(rig.name, rig.title, str(len(rig.channels)), str(len(rig.truth)),
                      str(len(rig.actuators)), "yes" if has_simulator(rig) else "no")
    out.print(table)
    out.print("Any rig option also takes the path of your own rig file (docs/rigs.md).")


@rigs_app.command("show")
def rigs_show(
    name: Annotated[str, typer.Argument(help="Built-in rig name or path of a .toml rig file.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print as JSON.")] = False,
) -> None:
    """Print one rig description: geometry, channels, actuators and limits."""
    from dataclasses import asdict

    from softlab.rigs import load_rig

    rig = load_rig(name)
    if as_json:
        data = asdict(rig)
        data.pop("text")
        data["path"] = str(rig.path)
        print(json.dumps(data, indent=2, default=str))
        return
    out.print(f"[bold]{rig.name}[/bold] — {rig.title}")
    out.print(f"source: {rig.source}")
    if rig.description:
        out.print(rig.description)
    geo = Table(title="geometry (SI)")
    geo.add_column("key")
    geo.add_column("value")
    for k, v in rig.geometry.items():
        geo.add_row(k, ", ".join(f"{x:g}" for x in v) if isinstance(v, tuple) else f"{v:g}")
    out.print(geo)
    for title, chans in (("channels", rig.channels), ("ground truth", rig.truth)):
        if not chans:
            continue
        t = Table(title=title)
        for col in ("name", "kind", "unit", "where", "conversion"):
            t.add_column(col)
        for c in chans:
            where = []
            if c.angle_rad is not None:
                where.append(f"{c.angle_rad * 180 / 3.141592653589793:.0f}°")
            if c.radius_m is not None:
                where.append(f"r={c.radius_m * 1000:g} mm")
            conv = ""
            if c.conversion:
                conv = c.conversion["type"] + " " + ", ".join(
                    f"{k}={v}" for k, v in c.conversion.items() if k != "type" and v is not None)
            t.add_row(c.name, c.kind, c.unit, " ".join(where), conv)
        out.print(t)
    if rig.actuators:
        t = Table(title="actuators")
        for col in ("name", "kind", "limits", "parameters"):
            t.add_column(col)
        for a in rig.actuators:
            limits = ", ".join(f"{k} [{lo:g}, {hi:g}]" for k, (lo, hi) in a.limits.items())
            params = ", ".join(f"{k}={v:g}" for k, v in (a.parameters or {}).items()
                               if isinstance(v, float))
            t.add_row(a.name, a.kind, limits, params)
        out.print(t)
    s = rig.serial
    out.print(f"serial: {s.baudrate} baud, board '{s.board}', reset on open: "
              f"{'yes' if s.reset_on_open else 'no'}, watchdog {s.watchdog_s:g} s")


def register(app: typer.Typer) -> None:
    app.add_typer(rigs_app, name="rigs")
