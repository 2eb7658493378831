"""``softlab watch DEVICE|FILE``: a rig's channels drawn live, as a lab's serial plotter does.

A matplotlib window where there is a display (``--window``), else a PNG rewritten in place
every ``--every`` seconds (``-o``, default ``watch.png``): open it in any viewer that reloads. A
FILE is played back as ``replay://FILE`` (at its recorded pace). Nothing is recorded: ``softlab
record`` keeps the samples.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from softlab.commands.ui import RigOpt


def register(app: typer.Typer) -> None:
    """Add ``watch`` to the softlab CLI."""

    @app.command()
    def watch(
        source: Annotated[str, typer.Argument(
            help="A device URL (sim://RIG, a serial port, ...) or a session file (.h5), "
            "played back.")] = "sim://sperling-arm",
        output: Annotated[Path | None, typer.Option(
            "--output", "-o", help="PNG rewritten in place (default watch.png without a "
            "display).")] = None,
        window: Annotated[bool | None, typer.Option(
            "--window/--no-window", help="Draw in a matplotlib window (default: when there "
            "is a display).")] = None,
        seconds: Annotated[float, typer.Option(
            "--seconds", help="Seconds of history drawn, s.")] = 10.0,
        every: Annotated[float, typer.Option(
            "--every", help="Redraw every this many seconds of the stream, s.")] = 0.5,
        rate: Annotated[float, typer.Option("--rate", help="Sample rate, Hz.")] = 50.0,
        duration: Annotated[float | None, typer.Option(
            "--duration", help="Stop after this many seconds (default: until Ctrl-C or the "
            "end of a file).")] = None,
        rig: RigOpt = None,
    ) -> None:
        """Draw a rig's channels live: a window, or a PNG refreshed in place.

        Example: softlab watch sim://sperling-arm -o live.png --duration 30
        """
        import numpy as np

        from softlab.commands.ui import err
        from softlab.device import open_device
        from softlab.errors import BadInput
        from softlab.plots.live import LivePlot, has_display

        for name, value in (("--seconds", seconds), ("--every", every), ("--rate", rate)):
            if not value > 0:
                raise BadInput(f"{name} must be more than 0, got {value:g}")
        if duration is not None and not duration > 0:
            raise BadInput(f"--duration must be more than 0 s, got {duration:g}")
        url = source
        if "://" not in source and not source.startswith("/dev/"):
            if not Path(source).exists():
                raise BadInput(f"'{source}' is neither a device URL nor an existing file")
            url = f"replay://{source}"
        use_window = has_display() if window is None else window
        if use_window and not has_display():
            raise BadInput("--window: no display here (DISPLAY unset or no GUI toolkit); "
                           "draw a PNG with -o FILE.png")
        png = output if output is not None else (None if use_window else Path("watch.png"))
        if png is not None and not png.parent.exists():
            raise BadInput(f"the folder '{png.parent}' does not exist")
        with open_device(url, rig) as dev:
            channels = dev.info.channels
            plot = LivePlot(channels, f"{dev.rig.name} · {url}", seconds, png, use_window)
            keep = max(2, int(seconds * rate * 1.5))
            t = np.empty(0)
            values = np.empty((0, len(channels)))
            clock = dev.clock
            start = clock.now()
            next_draw = start
            where = f"window{' and ' + str(png) if png else ''}" if use_window else str(png)
            err.print(f"watching {url}: {len(channels)} channels, redrawn every {every:g} s "
                      f"→ {where} (Ctrl-C stops)", highlight=False, soft_wrap=True)
            dev.start_stream(rate)
            try:
                while duration is None or clock.now() - start < duration:
                    batch = dev.read_batch(min(0.1, every))
                    if len(batch):
                        t = np.concatenate([t, batch.host_time])[-keep:]
                        values = np.concatenate([values, batch.values])[-keep:]
                    if clock.now() >= next_draw:
                        plot.draw(t, values)
                        next_draw = clock.now() + every
                    if dev.exhausted:
                        break
            except KeyboardInterrupt:
                pass
            finally:
                dev.stop_stream()
                plot.draw(t, values)
                plot.close()
        err.print(f"drew {plot.draws} frames of {len(t):,} samples"
                  f"{f' → {png}' if png else ''}", highlight=False, soft_wrap=True)
