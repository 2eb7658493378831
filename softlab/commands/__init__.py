"""CLI commands of each area, one module per area.

Each module defines ``register(app: typer.Typer) -> None`` (adds its commands) and may define
``demo_step(ctx: DemoContext) -> None`` (its step of ``softlab demo``, run in this order; the
steps that need nothing before them, ``commands.record.INDEPENDENT_STEPS``, run in a second
process where there are two cores, their output shown at their turn). ``softlab.cli`` imports
the modules listed in :data:`COMMAND_MODULES` that exist, in that order, and registers them on
``softlab.cli.commands``, from which each command is built only when it is asked for. What
they share (the consoles, the live display, the run summary) is in :mod:`softlab.commands.ui`;
no command imports ``softlab.cli``.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType

from rich.console import Console

COMMAND_MODULES = (
    "softlab.commands.rigs",        # softlab rigs, softlab rigs show
    "softlab.commands.record",      # softlab sim serve, inspect, record, demo
    "softlab.commands.sim",         # softlab sim describe (a simulated unit's own geometry)
    "softlab.commands.estimate",    # softlab estimate (shape estimation)
    "softlab.commands.calibrate",   # softlab calibrate
    "softlab.commands.contact",     # softlab record-contact, train-contact, detect-contact
    "softlab.commands.motion",      # softlab move, softlab control
    "softlab.commands.export",      # softlab export (CSV, MATLAB)
    "softlab.commands.plot",        # softlab plot (any session over time)
    "softlab.commands.configuration_errors",  # configuration-errors (Sorensen & Killpack Fig. 6)
    "softlab.commands.growing",     # softlab steer, softlab fit (the growing-robot paper)
    "softlab.commands.photocells",  # softlab fit-photocells (Squishy eqs 7-10)
    "softlab.commands.isupport",    # softlab pattern-errors, generalize (Maselli et al.)
    "softlab.commands.tracking",    # softlab tracking (Sperling 2018 Figs. 6.4-6.5)
    "softlab.commands.watch",       # softlab watch (channels drawn live)
    "softlab.commands.trackers",    # softlab attach-truth (C3D, CSV tracker exports)
    "softlab.commands.firmware",    # softlab firmware export (the sketch, from the package)
)


def available_modules() -> list[ModuleType]:
    """The command modules that exist in this checkout (an area not built yet is skipped)."""
    modules = []
    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name) is not None:
            modules.append(importlib.import_module(name))
    return modules


@dataclass
class DemoContext:
    """What ``softlab demo`` hands each step: where files go, the console, earlier results."""

    output_dir: Path
    clock: str
    console: Console
    files: dict[str, Path] = field(default_factory=dict)  # e.g. {"record": .../record.h5}
