"""``softlab plot``: any session's channels over time, as a PNG.

Thin: parse, call :func:`softlab.plots.figures.session_timeseries`, print the file written.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from softlab.commands.ui import input_argument, output_option


def register(app: typer.Typer) -> None:
    """Add ``plot`` to the softlab CLI."""

    @app.command()
    def plot(
        file: Annotated[Path, input_argument(help="A session file (.h5).")],
        channels: Annotated[list[str] | None, typer.Argument(
            help="Channels: NAME, GROUP/NAME, a whole GROUP or a glob (stretch*, truth/tip_*); "
            "default every samples and truth channel.")] = None,
        output: Annotated[Path | None, output_option(
            "--output", "-o", help="PNG to write (default RUN-plot.png beside the input).")]
        = None,
        start: Annotated[float | None, typer.Option("--start", help="From this time, s.")]
        = None,
        stop: Annotated[float | None, typer.Option("--stop", help="Up to this time, s.")]
        = None,
        force: Annotated[bool, typer.Option(
            "--force/--no-force", help="Overwrite the output.")] = False,
    ) -> None:
        """Plot a session's channels over time: one panel per unit, the phases marked.

        Lengths are drawn in mm and angles in degrees; everything else in its stored unit.

        Example: softlab plot run1.h5 stretch* truth/tip_z -o run1.png
        """
        from softlab.commands.ui import err
        from softlab.plots.figures import session_timeseries

        path = session_timeseries(file, channels or (), output, force=force, start_s=start,
                                  stop_s=stop)
        err.print(f"wrote {path}", markup=False)
