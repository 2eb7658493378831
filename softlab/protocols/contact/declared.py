"""The contact campaign's declaration (:data:`CONTACT`, one Param per parameter, the sections of
``protocols/squishy-contact.toml``), its loading and checks, and the rig's side: the pusher's
``t`` values, the bounding spheres, the tracker's columns.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from softlab.device.base import rig_has_pusher
from softlab.errors import BadInput, LimitError
from softlab.numerics import contact
from softlab.params import Param
from softlab.params import contact as declared_params
from softlab.protocols import files as protocol_files
from softlab.rigs import Rig

PROTOCOL = "record-contact"


DETECT_PROTOCOL = "detect-contact"


DEFAULT_PROTOCOL = protocol_files.PROTOCOLS_DIR / "squishy-contact.toml"


POLL_S = 0.2   # the operator loop's step


SETTLE_STEP_PA = 400.0  # the detector pauses while the pressure changes by more per sample ...


SETTLE_S = 2.0          # ... and this long after


# --- protocol parameters (softlab.params.contact) -------------------------------------------
#: The contact campaign, declared: each parameter with its default, unit, range and section of
#: ``protocols/squishy-contact.toml``; [pusher] holds ``discN_depth_m = [min, max]``.
CONTACT = protocol_files.ProtocolSpec(PROTOCOL, declared_params.CONTACT, "contact campaign of "
                                      "the Squishy robot (Squishy, sec. IV)", free={
    "pusher": Param("floats", unit="m", doc="discN_depth_m = [min, max]: push depths drawn",
                    min=0, min_open=True, max=1, min_items=2, max_items=2,
                    check=lambda v: v[0] <= v[1], words="[min, max] with min <= max"),
})


#: Each field of ContactParams with its unit and range (checked in files and after overrides).
FIELDS: dict[str, Param] = dict(CONTACT.params)


_C = CONTACT.params


@dataclass(frozen=True)
class ContactParams:
    """The campaign of ``protocols/squishy-contact.toml`` (SI units); defaults, units and
    ranges: :data:`CONTACT`."""

    rate_hz: float = _C["rate_hz"].default
    pressures_pa: tuple[float, ...] = tuple(_C["pressures_pa"].default)
    discs: tuple[int, ...] = tuple(_C["discs"].default)
    directions: tuple[str, ...] = tuple(_C["directions"].default)
    trials: int = _C["trials"].default
    order: str = _C["order"].default
    seed: int = _C["seed"].default
    settle_s: float = _C["settle_s"].default
    reference_s: float = _C["reference_s"].default
    before_s: float = _C["before_s"].default
    hold_s: float = _C["hold_s"].default
    after_s: float = _C["after_s"].default
    sweep: bool = _C["sweep"].default
    sweep_duration_s: float = _C["sweep_duration_s"].default
    sweep_low_pa: float = _C["sweep_low_pa"].default
    sweep_high_pa: float = _C["sweep_high_pa"].default
    sweep_step_s: float = _C["sweep_step_s"].default
    depth_m: dict[int, tuple[float, float]] = field(default_factory=lambda: {
        2: (0.005, 0.010), 3: (0.008, 0.015), 4: (0.012, 0.022)})
    sphere_radius_m: float = _C["sphere_radius_m"].default
    estimate_sphere_radius_m: float = _C["estimate_sphere_radius_m"].default
    operator_timeout_s: float = _C["operator_timeout_s"].default
    source: str = ""

    @property
    def labels(self) -> list[str]:
        return [f"{d}{k}" for d in self.discs for k in self.directions]

    @property
    def n_trials(self) -> int:
        return len(self.pressures_pa) * len(self.labels) * self.trials

    def duration_s(self, mode: str = "pusher") -> float:
        """Planned length of the campaign (a real rig's operator may take longer)."""
        return ((self.sweep_duration_s + self.settle_s if self.sweep else 0.0)
                + len(self.pressures_pa) * (self.settle_s + self.reference_s + self.before_s)
                + self.n_trials * (self.hold_s + self.after_s) + self.settle_s)

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["depth_m"] = {f"disc{d}": list(v) for d, v in self.depth_m.items()}
        return data


#: At most this many targets in a sweep (duration_s / step_s): the plan is checked whole.
MAX_SWEEP_STEPS = 100_000


def load_protocol(path: str | os.PathLike | None = None, sets: dict[str, Any] | None = None,
                  **overrides: Any) -> ContactParams:
    """Read and check a contact protocol file (the built-in one by default); ``sets`` are
    ``--set`` values by name, ``overrides`` the named CLI options (None: not given); both
    win over the file."""
    loaded = protocol_files.load(CONTACT, path if path is not None else DEFAULT_PROTOCOL,
                                 sets, default_name=PROTOCOL)
    path = loaded.where
    depth = dict(ContactParams().depth_m)
    for key, (lo, hi) in loaded.free["pusher"].items():
        disc = key.removeprefix("disc").removesuffix("_depth_m")
        if not (key.startswith("disc") and key.endswith("_depth_m") and disc.isdigit()):
            raise BadInput(f"{path}: key 'pusher.{key}': expected discN_depth_m = [min, max]")
        depth[int(disc)] = (lo, hi)
    values: dict[str, Any] = {k: v for k, v in loaded.values.items() if k in loaded.given}
    values["depth_m"] = depth
    for name, value in overrides.items():
        if value is not None:
            values[name] = value
    for name in ("pressures_pa", "discs", "directions"):
        if name in values:
            values[name] = tuple(values[name])
    params = ContactParams(**values, source=str(path))
    check_params(params, str(path))
    return params


def check_params(params: ContactParams, where: str = "contact protocol") -> None:
    """Values that make sense on their own (the rig's limits: :func:`check_against_rig`)."""
    p = params
    for name, param in FIELDS.items():
        value = getattr(p, name)
        param.coerce(list(value) if isinstance(value, tuple) else value, f"{where}: {name}")
    for d in p.discs:
        if d not in contact.DISCS:
            raise BadInput(f"{where}: discs must be among {list(contact.DISCS)}, got {d!r}")
        if d not in p.depth_m:
            raise BadInput(f"{where}: no [pusher] disc{d}_depth_m for disc {d}")
    if len(set(p.labels)) != len(p.labels):
        raise BadInput(f"{where}: a disc or a direction is listed twice")
    if p.sweep and not p.sweep_low_pa <= p.sweep_high_pa:
        raise BadInput(f"{where}: [sweep] needs low_pa <= high_pa")
    if p.sweep and p.sweep_duration_s / p.sweep_step_s > MAX_SWEEP_STEPS:
        raise BadInput(f"{where}: [sweep] duration_s / step_s must be at most "
                       f"{MAX_SWEEP_STEPS} targets, got {p.sweep_duration_s / p.sweep_step_s:g}")


# --- the rig's actuators: SI <-> the t command ---------------------------------------------
def has_pusher(rig: Rig) -> bool:
    return rig_has_pusher(rig)


def wire_targets(rig: Rig, pressure_pa: float, disc: int = 0, angle_rad: float = 0.0,
                 depth_m: float = 0.0) -> list[int]:
    """The ``t`` values for a chamber pressure and a push (docs/contact.md), limit-checked.

    Raises LimitError naming the actuator if a value lies outside the rig's limits.
    """
    chamber = rig.actuator("chamber")
    lo, hi = chamber.limits.get("pressure_pa", (0.0, math.inf))
    if not lo <= pressure_pa <= hi:
        raise LimitError(f"pressure {pressure_pa / 1000:.2f} kPa for '{chamber.name}' outside its "
                         f"limits [{lo / 1000:g}, {hi / 1000:g}] kPa")
    step = (chamber.parameters or {}).get("wire_step_pa", 1.0)
    values = [int(round(pressure_pa / step))]
    if not has_pusher(rig):
        if disc:
            raise LimitError(f"rig '{rig.name}' has no pusher actuators: a push cannot be "
                             "commanded (a real rig: the operator pushes)")
        return values
    angle_rad = angle_rad % (2 * math.pi)
    for name, key, step_key, value in (
            ("pusher_disc", "disc_index_count", "wire_step_count", float(disc)),
            ("pusher_angle", "angle_rad", "wire_step_rad", angle_rad),
            ("pusher_depth", "depth_m", "wire_step_m", depth_m)):
        act = rig.actuator(name)
        lo, hi = act.limits.get(key, (-math.inf, math.inf))
        if not lo - 1e-12 <= value <= hi + 1e-12:
            raise LimitError(f"{key.rsplit('_', 1)[0]} {value:g} for '{name}' outside its limits "
                             f"[{lo:g}, {hi:g}]")
        values.append(int(round(value / (act.parameters or {}).get(step_key, 1.0))))
    return values


def check_against_rig(rig: Rig, params: ContactParams) -> None:
    """Every target the campaign can send, against the rig's limits (before anything moves)."""
    if "chamber_pressure" not in rig.channel_names:
        raise BadInput(f"rig '{rig.name}' has no chamber_pressure channel: record-contact is for "
                       "Squishy-like rigs")
    missing = [f for f in contact.FEATURES if f not in rig.channel_names]
    if missing:
        raise BadInput(f"rig '{rig.name}' lacks the feature channel(s) {', '.join(missing)}")
    for p in (*params.pressures_pa, params.sweep_low_pa, params.sweep_high_pa):
        wire_targets(rig, p)
    if has_pusher(rig):
        for disc in params.discs:
            for k in params.directions:
                for depth in params.depth_m[disc]:
                    wire_targets(rig, params.pressures_pa[0], disc,
                                 contact.DIRECTION_ANGLES[k], depth)


# --- the tip and the bounding sphere, live ------------------------------------------------
def sphere_radius(params: ContactParams, source: str) -> float:
    """The bounding sphere's radius for a tip source: the photocell estimate is noisier and
    drifts (eq 10 amplifies the light's drift at large turning), and leaves the PCC shape by
    centimetres under a contact, so its sphere is larger."""
    return params.sphere_radius_m if source == "tracker" else params.estimate_sphere_radius_m


def tracker_columns(names: Iterable[str]) -> list[str] | None:
    """The tip disc's tracker columns if present (disc4_x, disc4_y, disc4_z)."""
    names = set(names)
    wanted = [f"disc4_{a}" for a in "xyz"]
    return wanted if all(w in names for w in wanted) else None


def tip_positions(rig: Rig, columns: Mapping[str, np.ndarray], source: str) -> np.ndarray:
    """Tip (disc 4) centres (n, 3): the tracker's, or the discs model's from the photocells."""
    if source == "tracker":
        return np.column_stack([np.asarray(columns[f"disc4_{a}"], dtype=float) for a in "xyz"])
    from softlab.estimators.discs import estimate

    return estimate(rig, columns).tip

