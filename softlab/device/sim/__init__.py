"""Simulated rigs: a :class:`~softlab.device.sim.board.SimBoard` around one plant per rig.

Adding a rig's simulator is one module with a :class:`~softlab.device.sim.board.Plant` subclass
and one line in :data:`PLANTS`.
"""

from __future__ import annotations

import importlib

from softlab.device.sim.board import Faults, Plant, SimBoard, SimTransport
from softlab.errors import BadInput
from softlab.rigs import Rig

#: simulator name (a rig file's ``simulator`` key) -> "module:Class"
PLANTS = {
    "sperling-arm": "softlab.device.sim.sperling_arm:SperlingArm",
}


def plant_class(name: str) -> type[Plant]:
    try:
        module, _, cls = PLANTS[name].partition(":")
    except KeyError:
        known = ", ".join(sorted(PLANTS))
        raise BadInput(f"no simulator for '{name}' (simulated rigs: {known})") from None
    return getattr(importlib.import_module(module), cls)


def make_board(rig: Rig, seed: int = 0, noise: float = 1.0, faults: Faults | None = None,
               unit: int = 0) -> SimBoard:
    """A booted-on-demand simulated board for ``rig``."""
    import numpy as np

    if rig.simulator is None:
        raise BadInput(f"rig '{rig.name}' has no simulator (its file sets no 'simulator' key)")
    cls = plant_class(rig.simulator)
    rng = np.random.default_rng([seed, 0x51A])
    kwargs = {"unit": unit} if "unit" in cls.__init__.__code__.co_varnames else {}
    plant = cls(rig, rng, noise=noise, **kwargs)
    return SimBoard(plant, faults=faults, seed=seed, watchdog_s=rig.serial.watchdog_s)


__all__ = ["Faults", "Plant", "SimBoard", "SimTransport", "PLANTS", "make_board", "plant_class"]
