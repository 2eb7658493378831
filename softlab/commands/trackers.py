"""``softlab attach-truth``: a tracker's export (C3D, CSV) attached to a session afterwards."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from softlab.commands.ui import input_argument, output_option


def register(app: typer.Typer) -> None:
    @app.command("attach-truth")
    def attach_truth(
        session: Annotated[Path, input_argument(help="The session file (.h5); never modified.")],
        tracker_file: Annotated[Path, input_argument(
            help="The tracker's export: .c3d (Vicon Nexus, Motive, Qualisys) or .csv (a time "
            "column in s and BODY_x/y/z columns).")],
        output: Annotated[Path, output_option("--output", "-o",
                                              help="The session with its truth (.h5).")],
        units: Annotated[str | None, typer.Option(
            "--units", help="CSV positions' unit: m (default), cm or mm (C3D says its own).")]
        = None,
        offset: Annotated[float | None, typer.Option(
            "--offset", help="Known offset, s: session time = tracker time + offset.")] = None,
        sync: Annotated[str | None, typer.Option(
            "--sync", help="One moment read in both records: SESSION_S=TRACKER_S.")] = None,
        max_lag: Annotated[float, typer.Option(
            "--max-lag", help="Largest lag searched by cross-correlation, s.")] = 30.0,
        force: Annotated[bool, typer.Option("--force", help="Overwrite the output.")] = False,
        as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")]
        = False,
    ) -> None:
        """Attach a tracker recording to a session: its frames become the session's truth.

        The offset between the clocks is given (--offset), read from a moment both records
        show (--sync), or found by cross-correlating a motion both see: the tracked points
        the session has too, else the board's channels. It is reported with its uncertainty
        and stored in OUT; SESSION and FILE are never modified.

        Example: softlab attach-truth run.h5 vicon.c3d -o run-truth.h5
        """
        from softlab.commands.ui import err, out
        from softlab.errors import BadInput
        from softlab.params import Param, check
        from softlab.trackers.files import attach_truth as attach

        check(max_lag, Param(float, 30.0, unit="s", min=0, min_open=True, max=1e6),
              "--max-lag")
        if offset is not None:
            check(offset, Param(float, 0.0, unit="s", min=-1e9, max=1e9), "--offset")
        pair = None
        if sync is not None:
            a, sep, b = sync.partition("=")
            try:
                pair = (float(a), float(b))
            except ValueError:
                raise BadInput(f"--sync '{sync}': expected SESSION_S=TRACKER_S, e.g. "
                               "--sync 12.5=1034.25") from None
            if not sep or not all(map(lambda v: abs(v) < 1e9, pair)):
                raise BadInput(f"--sync '{sync}': expected SESSION_S=TRACKER_S")
            if offset is not None:
                raise BadInput("give --offset or --sync, not both")
        result = attach(session, tracker_file, output, force=force, units=units,
                        offset_s=offset, sync=pair, max_lag_s=max_lag)
        if as_json:
            print(json.dumps({**result, "output": str(output)}, indent=2))
            return
        out.print(f"{result['frames']:,} frames at {result['rate_hz']:.4g} Hz → truth of "
                  f"{output} ({', '.join(result['channels'])})")
        err.print(f"offset {result['offset_s']:+.4f} s ± {result['uncertainty_s'] * 1000:.2g} "
                  f"ms ({result['method']})", soft_wrap=True)
