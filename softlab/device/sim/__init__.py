"""Simulated rigs: a :class:`~softlab.device.sim.board.SimBoard` around one plant per rig.

Adding a rig's simulator is one module with a :class:`~softlab.device.sim.board.Plant` subclass
and one line in :data:`PLANTS`.
"""

from __future__ import annotations

import importlib
import importlib.util

from softlab.device.sim.board import Faults, Plant, SimBoard, SimTransport
from softlab.errors import BadInput
from softlab.rigs import Rig

#: simulator name (a rig file's ``simulator`` key) -> "module:Class"
PLANTS = {
    "sperling-arm": "softlab.device.sim.sperling_arm:SperlingArm",
    "isupport": "softlab.device.sim.isupport:ISupport",
    "tensile": "softlab.device.sim.tensile:TensileTester",
    "squishy": "softlab.device.sim.squishy:Squishy",
    "lvpcc-joint": "softlab.device.sim.lvpcc_joint:LVPCCJoint",
    "growing-robot": "softlab.device.sim.growing_robot:GrowingRobot",
    "tendon-rod": "softlab.device.sim.tendon_rod:TendonRod",   # any tendon arm's rig file
}


def _module_exists(name: str) -> bool:
    entry = PLANTS.get(name)
    return entry is not None and importlib.util.find_spec(entry.partition(":")[0]) is not None


def has_simulator(rig: Rig) -> bool:
    return rig.simulator is not None and _module_exists(rig.simulator)


def plant_class(name: str) -> type[Plant]:
    if not _module_exists(name):
        known = ", ".join(sorted(n for n in PLANTS if _module_exists(n)))
        raise BadInput(f"no simulator for '{name}' (simulated rigs: {known})")
    module, _, cls = PLANTS[name].partition(":")
    return getattr(importlib.import_module(module), cls)


def make_board(rig: Rig, seed: int = 0, noise: float = 1.0, faults: Faults | None = None,
               unit: int = 0, protocol: int = 1) -> SimBoard:
    """A booted-on-demand simulated board for ``rig``."""
    import numpy as np

    if rig.simulator is None:
        raise BadInput(f"rig '{rig.name}' has no simulator (its file sets no 'simulator' key)")
    cls = plant_class(rig.simulator)
    rng = np.random.default_rng([seed, 0x51A])
    kwargs = {"unit": unit} if "unit" in cls.__init__.__code__.co_varnames else {}
    plant = cls(rig, rng, noise=noise, **kwargs)
    return SimBoard(plant, faults=faults, seed=seed, watchdog_s=rig.serial.watchdog_s,
                    protocol=protocol)


__all__ = ["Faults", "Plant", "SimBoard", "SimTransport", "PLANTS", "has_simulator",
           "make_board", "plant_class"]
