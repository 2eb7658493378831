"""``softlab record-protocol``: hold a rig in a series of configurations and record each one.

Sorensen & Killpack's experiment (sec. V): the joint is deflected into 56 random configurations,
each held for two seconds while its sensors stream at about 100 Hz. A *configurations* protocol file
(``protocols/lvpcc-56.toml``) says how many configurations, how long each settles and is held,
the rate, a seed, and the actuators' efforts (the ``s`` command: one value per actuator, each
fixed or drawn uniformly from a ``[min, max]`` range, per configuration)::

    protocol = "configurations"
    title = "56 random loaded configurations of the LVPCC joint"
    rig = "lvpcc-joint"
    device = "sim://lvpcc-joint"      # the default --device
    configurations = 56
    settle_s = 1.0
    hold_s = 2.0
    rate_hz = 100.0
    seed = 56
    [efforts]
    bellows = 0.4
    winch = [0.0, 1.0]
    hand = [-1.0, 1.0]
    [release]                          # efforts after the last configuration (default all 0)
    bellows = 0.4

The plan is a list of runner steps (:mod:`softlab.protocols.runner`): set the efforts, a
``settle`` phase, a ``configuration`` phase (``index``, ``efforts``) held for ``hold_s``, a
checkpoint, and so on; every command of the whole plan is checked against the rig's limits
before anything moves. ``softlab estimate`` reads the ``configuration`` phases back as the hold
windows of its per-configuration metrics.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from softlab.device.base import Device
from softlab.errors import BadInput
from softlab.params import Param
from softlab.params import configurations as declared_params
from softlab.protocols import files as protocol_files
from softlab.protocols.runner import (
    Msg,
    Runner,
    RunResult,
    Subscriber,
    acquire,
    check_limits,
    checkpoint,
    collect,
    command,
    phase,
    stop_stream,
    stream,
)
from softlab.protocols.session import create_session
from softlab.rigs import Rig

KIND = "configurations"


@dataclass(frozen=True)
class ConfigurationsSpec:
    """A parsed configurations protocol file (see the module docstring)."""

    name: str
    rig: str
    configurations: int
    settle_s: float
    hold_s: float
    rate_hz: float
    seed: int
    efforts: dict[str, float | tuple[float, float]]
    release: dict[str, float] = field(default_factory=dict)
    device: str | None = None
    description: str = ""
    path: str = ""

    @property
    def duration_s(self) -> float:
        return self.configurations * (self.settle_s + self.hold_s) + self.settle_s

    def replace(self, **changes: Any) -> ConfigurationsSpec:

        return replace(self, **{k: v for k, v in changes.items() if v is not None})

    def params(self) -> dict[str, Any]:
        return {"file": self.path, "name": self.name, "configurations": self.configurations,
                "settle_s": self.settle_s, "hold_s": self.hold_s, "rate_hz": self.rate_hz,
                "seed": self.seed, "efforts": {k: list(v) if isinstance(v, tuple) else v
                                               for k, v in self.efforts.items()},
                "release": self.release}


#: The configurations protocol, declared: its numbers with their units and ranges and the
#: default device (softlab.params.configurations), and the [efforts] and [release] tables
#: (actuator = effort, named by the rig).
MAX_CONFIGURATIONS = declared_params.MAX_CONFIGURATIONS
CONFIGURATIONS = protocol_files.ProtocolSpec(KIND, declared_params.CONFIGURATIONS, "loaded "
                                             "configurations held and recorded (Sorensen & "
                                             "Killpack, sec. V)", free={
    "efforts": Param("floats", unit="1", doc="actuator = effort held, or [min, max] drawn "
                     "for each configuration", min_items=1, max_items=2,
                     check=lambda v: v[0] <= v[-1], words="a number or a [min, max] pair"),
    "release": Param(float, unit="1", doc="actuator = effort at the end"),
})
NUMBERS = CONFIGURATIONS.params


def load_spec(path: str | os.PathLike, overrides: dict[str, Any] | None = None
              ) -> ConfigurationsSpec:
    """Parse and validate a configurations protocol file (``--set`` in ``overrides``); errors
    name the file and the key."""
    loaded = protocol_files.load(CONFIGURATIONS, path, overrides)
    where, v = loaded.where, loaded.values
    if not loaded.rig:
        raise BadInput(f"{where}: key 'rig': expected a string")
    efforts = loaded.free["efforts"]
    if not efforts:
        raise BadInput(f"{where}: '[efforts]' must be a table of actuator = effort")
    return ConfigurationsSpec(
        name=Path(where).stem, rig=loaded.rig, configurations=v["configurations"],
        settle_s=v["settle_s"], hold_s=v["hold_s"], rate_hz=v["rate_hz"], seed=v["seed"],
        efforts={k: (e[0] if len(e) == 1 else (e[0], e[1])) for k, e in efforts.items()},
        release=loaded.free["release"], device=v["device"],
        description=loaded.header.get("description") or loaded.title, path=where)


def check_spec(spec: ConfigurationsSpec) -> None:
    """The numbers again after CLI overrides (``--configurations``, ``--rate``...)."""
    where = spec.path or spec.name
    for key in ("configurations", "settle_s", "hold_s", "rate_hz"):
        NUMBERS[key].coerce(getattr(spec, key), f"{where}: {key}")


def draw_efforts(spec: ConfigurationsSpec, rig: Rig) -> np.ndarray:
    """The efforts of every configuration, shape (configurations, actuators), rig order."""
    names = [a.name for a in rig.actuators]
    where = spec.path or spec.name
    for table, key in ((spec.efforts, "efforts"), (spec.release, "release")):
        for name in table:
            if name not in names:
                raise BadInput(f"{where}: '{key}.{name}': rig '{rig.name}' has no actuator "
                               f"'{name}' (actuators: {', '.join(names)})")
    missing = [n for n in names if n not in spec.efforts]
    if missing:
        raise BadInput(f"{where}: 'efforts' gives no value for actuator '{missing[0]}'")
    rng = np.random.default_rng(spec.seed)
    out = np.empty((spec.configurations, len(names)))
    for j, name in enumerate(names):  # one draw per actuator over all configurations
        value = spec.efforts[name]
        out[:, j] = rng.uniform(*value, spec.configurations) if isinstance(value, tuple) else value
    return np.round(out, 4)  # the wire carries four decimals: record what is sent


def plan(spec: ConfigurationsSpec, rig: Rig) -> list[Msg]:
    """Every step of the run (see the module docstring)."""
    efforts = draw_efforts(spec, rig)
    release = [spec.release.get(a.name, 0.0) for a in rig.actuators]
    steps = [phase("setup", protocol=spec.name, configurations=spec.configurations),
             stream(spec.rate_hz)]
    for k, row in enumerate(efforts):
        steps += [command("speeds", *row.tolist()), phase("settle", index=k),
                  acquire(spec.settle_s),
                  phase("configuration", index=k, efforts=row.tolist()),
                  acquire(spec.hold_s), checkpoint()]
    steps += [command("speeds", *release), phase("release"), acquire(spec.settle_s),
              stop_stream()]
    return steps


def prepare(spec: ConfigurationsSpec, rig: Rig) -> list[Msg]:
    """The checked plan of ``spec`` on ``rig`` (a dry run stops here)."""
    check_spec(spec)
    if rig.name != spec.rig:
        raise BadInput(f"protocol '{spec.name}' is for rig '{spec.rig}', the device is a "
                       f"'{rig.name}'")
    steps = collect(plan(spec, rig))
    check_limits(steps, rig)
    return steps


def run(device: Device, spec: ConfigurationsSpec, output: str | os.PathLike,
        force: bool = False, wire: bool = True,
        subscribers: Iterable[Subscriber] = ()) -> RunResult:
    """Record ``spec``'s configurations from ``device`` into ``output``."""
    steps = prepare(spec, device.rig)
    session = create_session(device, output, KIND, spec.params(), force=force, wire=wire)
    return Runner(device, session, subscribers).run(steps)


__all__ = ["ConfigurationsSpec", "check_limits", "draw_efforts", "load_spec",
           "plan", "prepare", "run"]


def replay_plan(configurations: int = 4, settle_s: float = 0.4, hold_s: float = 0.4) -> list[Msg]:
    """The plan of the shipped ``data/replays/lvpcc-joint-configs.h5``: the first loads of
    ``protocols/lvpcc-56.toml``, shortened (``softlab/replays.py`` records it)."""
    from softlab.protocols.files import PROTOCOLS_DIR
    from softlab.rigs import load_rig

    spec = load_spec(PROTOCOLS_DIR / "lvpcc-56.toml").replace(
        configurations=configurations, settle_s=settle_s, hold_s=hold_s)
    return prepare(spec, load_rig(spec.rig))
