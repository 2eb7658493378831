"""``softlab export``: a session's stream groups as CSV files or one MATLAB file.

Thin: parse, call :func:`softlab.formats.export.export`, print what was written. The formats are
described in :mod:`softlab.formats.export` and ``docs/format.md``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    """Add ``export`` to the softlab CLI."""

    @app.command()
    def export(
        file: Annotated[Path, typer.Argument(
            help="A session file (.h5, estimates included) or a calibration file.")],
        fmt: Annotated[str, typer.Option(
            "--format", "-f", help="csv (a folder: one file per stream group, units in the "
            "header) or mat (one MATLAB file: a struct per group, attributes kept).")] = "csv",
        output: Annotated[Path | None, typer.Option(
            "--output", "-o", help="Folder (csv) or .mat file to write; default beside the "
            "input: RUN-csv/ or RUN.mat.")] = None,
        force: Annotated[bool, typer.Option(
            "--force/--no-force", help="Overwrite existing outputs.")]
        = False,
    ) -> None:
        """Export a session or a calibration for analysis without softlab (pandas, MATLAB),
        SI units: every stream group, every table of estimates or calibration points, the
        events; what is not exported (the raw wire bytes; in CSV the attributes) is listed.

        Example: softlab export run1.h5 --format mat -o run1.mat
        """
        from rich.markup import escape

        from softlab.commands.ui import err
        from softlab.formats.export import export as run_export
        from softlab.formats.export import left_out

        written = run_export(file, fmt, output, force=force)
        for path in written:
            err.print(f"wrote {escape(str(path))}", highlight=False, soft_wrap=True)
        for line in left_out(file, fmt):
            err.print(f"not exported: {escape(line)}", highlight=False, soft_wrap=True)
