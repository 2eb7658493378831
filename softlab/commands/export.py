"""``softlab export``: a session's stream groups as CSV files or one MATLAB file.

Thin: parse, call :func:`softlab.formats.export.export`, print what was written. The formats are
described in :mod:`softlab.formats.export` and ``docs/format.md``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from softlab.commands.ui import JobsOpt, SchedulerOpt, input_argument, output_option


def export_file(path: Path, fmt: str = "csv", force: bool = False) -> dict:
    """One file of ``softlab export A.h5 B.h5 ...`` (in a worker): what it wrote."""
    from softlab.formats.export import export as run_export

    return {"input": str(path), "written": [str(p) for p in run_export(path, fmt, None,
                                                                       force=force)]}


def register(app: typer.Typer) -> None:
    """Add ``export`` to the softlab CLI."""

    @app.command()
    def export(
        files: Annotated[list[Path], input_argument(
            help="Session files (.h5, estimates included) or calibration files; several are "
            "exported in parallel (--jobs), each beside its input.", show_default=False)],
        fmt: Annotated[str, typer.Option(
            "--format", "-f", help="csv (a folder: one file per stream group, units in the "
            "header) or mat (one MATLAB file: a struct per group, attributes kept).")] = "csv",
        output: Annotated[Path | None, output_option(
            "--output", "-o", help="Folder (csv) or .mat file to write; default beside the "
            "input: RUN-csv/ or RUN.mat.")] = None,
        force: Annotated[bool, typer.Option(
            "--force/--no-force", help="Overwrite existing outputs.")]
        = False,
        jobs: JobsOpt = None,
        scheduler: SchedulerOpt = None,
    ) -> None:
        """Export a session or a calibration for analysis without softlab (pandas, MATLAB),
        SI units: every stream group, every table of estimates or calibration points, the
        events; what is not exported (the raw wire bytes; in CSV the attributes) is listed.

        Example: softlab export run1.h5 --format mat -o run1.mat; softlab export day1/*.h5 -j 4
        """
        from rich.markup import escape

        from softlab.commands.ui import err

        if len(files) > 1 or scheduler is not None:
            _export_many(files, fmt, output, force, jobs, scheduler)
            return
        from softlab.formats.export import export as run_export
        from softlab.formats.export import left_out

        written = run_export(files[0], fmt, output, force=force)
        for path in written:
            err.print(f"wrote {escape(str(path))}", highlight=False, soft_wrap=True)
        for line in left_out(files[0], fmt):
            err.print(f"not exported: {escape(line)}", highlight=False, soft_wrap=True)


def _export_many(files, fmt, output, force, jobs, scheduler) -> None:
    from rich.markup import escape
    from rich.table import Table

    from softlab.commands import batch
    from softlab.commands.ui import err, out
    from softlab.errors import BadInput

    if output is not None:
        raise BadInput("--output takes one input file; with several, each is exported beside "
                       "its input")
    results = batch.run_with_progress("export", files, export_file, jobs=jobs,
                                      scheduler=scheduler, fmt=fmt, force=force)
    table = Table(title=f"{len(files)} files exported ({fmt})")
    table.add_column("file", no_wrap=True)
    table.add_column("written")
    table.add_column("s", justify="right")
    for r in results:
        written = "[red]error[/red]" if r.value is None else escape(
            ", ".join(Path(p).name for p in r.value["written"]))
        table.add_row(escape(r.path.name), written, f"{r.seconds:.1f}")
    out.print(table)
    batch.report_errors(results, err)
