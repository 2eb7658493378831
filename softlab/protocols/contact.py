"""Contact campaigns on Squishy (seed 001, sec. IV): record them, train on them, detect live.

``record-contact`` runs ``protocols/squishy-contact.toml``: a free-space sweep (the paper's
validation motion), then for every pressure a settle and a free-space reference (the bounding
sphere's centre) and every label x trial, in a seeded random order: a push held and released.
On a simulator the pusher is commanded through the ``t`` command (docs/contact.md); on a real rig
the operator is told where to push and the bounding-sphere detector confirms each event.

Labels live in the session's ``events`` as ``phase`` events (docs/contact.md): ``trial`` (trial
id, label, disc, direction, pressure, depth), ``contact`` (the push starts, or the detector saw
it), ``release``, ``skipped``; ``reference`` windows hold the free-space tip. The labelled samples
of a trial are those between its ``contact`` and ``release`` events whose tip lies outside the
bounding sphere (:func:`load_campaign` recomputes it, so a file needs nothing else).

The model file is a skops file (data, never code) holding a dict: the fitted Pipeline, its
feature list, label names, rig, bounding spheres, evaluation and training-data provenance.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

import softlab
from softlab.device.base import Device, SampleBatch, rig_has_pusher
from softlab.errors import BadInput, LimitError
from softlab.formats.contact_model import (
    MODEL_FORMAT,
    MODEL_FORMAT_VERSION,
    load_model,
    save_model,
)
from softlab.numerics import contact
from softlab.numerics import contact_features as cf
from softlab.params import STREAM_RATE, Param
from softlab.protocols import files as protocol_files
from softlab.protocols.runner import (
    Msg,
    Reading,
    Runner,
    RunResult,
    RunState,
    Subscriber,
    acquire,
    collect,
    command,
    phase,
    stop_stream,
    stream,
)
from softlab.protocols.runner import label as label_step
from softlab.protocols.session import create_session
from softlab.rigs import Rig
from softlab.store import SessionReader

PROTOCOL = "record-contact"
DETECT_PROTOCOL = "detect-contact"
DEFAULT_PROTOCOL = protocol_files.PROTOCOLS_DIR / "squishy-contact.toml"
POLL_S = 0.2   # the operator loop's step
SETTLE_STEP_PA = 400.0  # the detector pauses while the pressure changes by more per sample ...
SETTLE_S = 2.0          # ... and this long after


# --- protocol parameters -------------------------------------------------------------------
def _pos(unit: str, doc: str, max: float, default: float, section: str, key: str = "") -> Param:
    return Param(float, default, unit=unit, doc=doc, min=0, min_open=True, max=max,
                 section=section, key=key)


#: The contact campaign, declared: each parameter with its default, unit, range and section of
#: ``protocols/squishy-contact.toml``; [pusher] holds ``discN_depth_m = [min, max]``.
CONTACT = protocol_files.ProtocolSpec(PROTOCOL, {
    "rate_hz": replace(STREAM_RATE, default=5.0, max=200, section="campaign",
                       words="a whole number of Hz from 1 to 200"),
    "pressures_pa": Param("floats", [6894.757, 10342.136, 13789.514, 17236.893, 20684.271],
                          unit="Pa", doc="chamber pressures of the campaign", min=0,
                          min_open=True, max=1e7, min_items=1, max_items=100,
                          section="campaign"),
    "discs": Param("ints", [2, 3, 4], unit="1", doc="discs pushed", min=min(contact.DISCS),
                   max=max(contact.DISCS), min_items=1, max_items=len(contact.DISCS),
                   section="campaign"),
    "directions": Param("strings", ["E", "W", "S", "N"], doc="directions pushed from (E, W, "
                        "S, N)", min_items=1, max_items=4,
                        check=lambda v: all(k in contact.DIRECTION_ANGLES for k in v),
                        words="among E, W, S, N", section="campaign"),
    "trials": Param(int, 10, unit="1", doc="trials per label and pressure", min=1, max=1000,
                    section="campaign"),
    "order": Param(("shuffled", "sequential"), "shuffled", doc="labels and trials in a random "
                   "order at each pressure, or as listed", section="campaign"),
    "seed": Param(int, 0, unit="1", doc="seed of the order and the depths", min=0,
                  max=2**63 - 1, section="campaign"),
    "settle_s": _pos("s", "wait after a pressure change", 3600, 2.0, "timing"),
    "reference_s": _pos("s", "free-space reference window", 3600, 2.0, "timing"),
    "before_s": _pos("s", "free window before a push", 3600, 0.6, "timing"),
    "hold_s": _pos("s", "push held", 3600, 2.4, "timing"),
    "after_s": _pos("s", "free window after a push", 3600, 1.8, "timing"),
    "sweep": Param(bool, True, doc="the free-space validation sweep first", section="sweep",
                   key="enabled"),
    "sweep_duration_s": _pos("s", "length of the sweep", 86400, 60.0, "sweep", "duration_s"),
    "sweep_low_pa": _pos("Pa", "lowest pressure of the sweep", 1e7, 6894.757, "sweep",
                         "low_pa"),
    "sweep_high_pa": _pos("Pa", "highest pressure of the sweep", 1e7, 20684.271, "sweep",
                          "high_pa"),
    "sweep_step_s": _pos("s", "time between the sweep's targets", 3600, 0.2, "sweep",
                         "step_s"),
    "sphere_radius_m": _pos("m", "bounding sphere radius (tracker)", 1, 0.008, "detector"),
    "estimate_sphere_radius_m": _pos("m", "bounding sphere radius (estimated tip)", 1, 0.018,
                                     "detector"),
    "operator_timeout_s": _pos("s", "how long to wait for an operator's push", 86400, 30.0,
                               "operator", "timeout_s"),
}, "contact campaign of the Squishy robot (seed 001, sec. IV)", free={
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


class TipMonitor:
    """The campaign plan's view of the tip: free-space references and the sphere test.

    The plan feeds it the samples each acquiring step replies with (:meth:`see`) and drives it:
    :meth:`begin_reference` / :meth:`end_reference` around a free-space window,
    :meth:`begin_contact` / :meth:`end_contact` around a push; ``outside_now`` says whether the
    latest tip lies outside the bounding sphere.
    """

    def __init__(self, rig: Rig, channel_names: list[str], params: ContactParams,
                 prompt: Callable[[str], None] | None = None):
        self.rig = rig
        self.names = list(channel_names)
        self.source = "tracker" if tracker_columns(self.names) else "estimate"
        self.radius = sphere_radius(params, self.source)
        self.prompt = prompt or (lambda text: None)
        self._level: float | None = None
        self._ref_p: list[np.ndarray] = []
        self._ref_tip: list[np.ndarray] = []
        self._levels: list[float] = []
        self.sphere: contact.BoundingSphere | None = None
        self.outside_now = False
        self._counting = False
        self.outside_samples = 0
        self.done = 0        # trials run, of total (for the operator's prompts)
        self.total = 0
        self.detected = 0

    def see(self, reading: Reading | None) -> None:
        """The samples of one acquiring step (None in a dry run: nothing was read)."""
        batch = None if reading is None else reading.batch
        if batch is None or not len(batch):
            return
        cols = {n: batch.values[:, i] for i, n in enumerate(self.names)}
        tip = tip_positions(self.rig, cols, self.source)
        pressure = cols["chamber_pressure"]
        if self._level is not None:
            self._ref_p.append(pressure)
            self._ref_tip.append(tip)
        if self.sphere is not None:
            known = np.all(np.isfinite(tip), axis=1)
            out = self.sphere.outside(tip, pressure)
            if np.any(known):
                self.outside_now = bool(out[known][-1])
            if self._counting:
                self.outside_samples += int(np.count_nonzero(out))

    def begin_reference(self, level: float) -> None:
        self._level = level
        self._levels.append(level)

    def end_reference(self) -> None:
        self._level = None
        if self._ref_p:
            self.sphere = contact.BoundingSphere.from_reference(
                np.concatenate(self._ref_p), np.concatenate(self._ref_tip), self._levels,
                self.radius)

    def begin_contact(self) -> None:
        self._counting = True
        self.outside_samples = 0

    def end_contact(self) -> int:
        self._counting = False
        if self.outside_samples:
            self.detected += 1
        return self.outside_samples


# --- plans ---------------------------------------------------------------------------------
def _cases(params: ContactParams, rng: np.random.Generator) -> list[tuple[str, int]]:
    cases = [(label, k) for k in range(params.trials) for label in params.labels]
    if params.order == "shuffled":
        cases = [cases[i] for i in rng.permutation(len(cases))]
    return cases


def sweep_plan(rig: Rig, params: ContactParams) -> Iterator[Msg]:
    """The free-space validation motion: low -> high -> low pressure, a target every step."""
    yield command("targets", *wire_targets(rig, params.sweep_low_pa))
    yield phase("settle", pressure_pa=params.sweep_low_pa)
    yield acquire(params.settle_s)
    yield phase("sweep", low_pa=params.sweep_low_pa, high_pa=params.sweep_high_pa,
                duration_s=params.sweep_duration_s)
    steps = max(1, int(round(params.sweep_duration_s / params.sweep_step_s)))
    for k in range(1, steps + 1):
        frac = 1.0 - abs(2.0 * k / steps - 1.0)
        p = params.sweep_low_pa + frac * (params.sweep_high_pa - params.sweep_low_pa)
        yield command("targets", *wire_targets(rig, p))
        yield acquire(params.sweep_duration_s / steps)


def _watch(monitor: TipMonitor, duration_s: float) -> Iterator[Msg]:
    """Acquire, and hand the step's samples to the monitor (the plan reacts to them)."""
    monitor.see((yield acquire(duration_s, samples=True)))


def campaign_plan(rig: Rig, params: ContactParams, mode: str, sweep_only: bool = False, *,
                  channel_names: list[str],
                  prompt: Callable[[str], None] | None = None) -> Iterator[Msg]:
    """The whole campaign as plan steps; ``mode`` "pusher" (simulator) or "operator".

    The plan keeps its own :class:`TipMonitor` over the device's ``channel_names`` and feeds it
    the samples its acquiring steps reply with; ``prompt`` tells an operator what to do.
    """
    monitor = TipMonitor(rig, channel_names, params, prompt)
    rng = np.random.default_rng(params.seed)
    monitor.total = 0 if sweep_only else params.n_trials
    yield phase("campaign", mode=mode, trials=monitor.total, labels=params.labels,
                tip_source=monitor.source)
    yield stream(params.rate_hz)
    if params.sweep or sweep_only:
        yield from sweep_plan(rig, params)
    if sweep_only:
        yield stop_stream()
        return
    trial = 0
    for pressure in params.pressures_pa:
        free = wire_targets(rig, pressure)
        yield command("targets", *free)
        yield phase("settle", pressure_pa=pressure)
        yield from _watch(monitor, params.settle_s)
        monitor.begin_reference(pressure)
        yield phase("reference", pressure_pa=pressure)
        yield from _watch(monitor, params.reference_s)
        monitor.end_reference()
        yield from _watch(monitor, params.before_s)
        for label, repeat in _cases(params, rng):
            disc, direction = contact.parse_label(label)
            angle = contact.DIRECTION_ANGLES[direction]
            lo, hi = params.depth_m[disc]
            depth = float(rng.uniform(lo, hi))
            info = {"trial": trial, "label": label, "disc": disc, "direction": direction,
                    "repeat": repeat, "pressure_pa": pressure, "angle_rad": angle}
            if mode == "pusher":
                # One event per trial (each phase costs a flush): the push starts with it, and
                # its window runs to the next phase event; the sphere picks the contact samples.
                yield command("targets", *wire_targets(rig, pressure, disc, angle, depth))
                monitor.begin_contact()
                yield phase("trial", **info, depth_m=depth)
                yield from _watch(monitor, params.hold_s)
                yield command("targets", *free)
                yield from _watch(monitor, params.after_s)
                monitor.end_contact()
            else:
                yield from _operator_trial(params, monitor, info, trial)
            monitor.done += 1
            trial += 1
    yield phase("done", trials=trial, detected=monitor.detected)
    yield command("targets", *wire_targets(rig, params.pressures_pa[0]))
    yield from _watch(monitor, params.settle_s)
    yield stop_stream()


def _operator_trial(params: ContactParams, monitor: TipMonitor, info: dict,
                    trial: int) -> Iterator[Msg]:
    """A real rig: ask for the push, wait for the sphere to see it, hold, ask for release."""
    where = contact.DIRECTION_NAMES[info["direction"]]
    yield phase("trial", **info)
    yield from _watch(monitor, params.before_s)
    monitor.prompt(f"trial {monitor.done + 1}/{monitor.total}: push disc {info['disc']} from "
                   f"the {where} toward its centre, and hold")
    monitor.begin_contact()
    waited = 0.0
    while not monitor.outside_now and waited < params.operator_timeout_s:
        yield from _watch(monitor, POLL_S)
        waited += POLL_S
    if not monitor.outside_now:
        monitor.end_contact()
        monitor.prompt(f"no contact seen within {params.operator_timeout_s:g} s: trial skipped")
        yield phase("skipped", trial=trial, reason="no contact seen")
        return
    yield phase("contact", trial=trial)
    yield from _watch(monitor, params.hold_s)
    monitor.prompt("release")
    seen = monitor.end_contact()
    yield phase("release", trial=trial, outside_samples=seen)
    waited = 0.0
    while monitor.outside_now and waited < params.operator_timeout_s:
        yield from _watch(monitor, POLL_S)
        waited += POLL_S
    yield from _watch(monitor, params.after_s)


def campaign_mode(device: Device) -> str:
    """``pusher`` where the device pushes the plant itself, else ``operator`` (prompted)."""
    if device.source_file is not None:
        raise BadInput("record-contact needs a rig or a simulator, not a replay (to classify "
                       "a recording: softlab detect-contact --device replay://FILE.h5)")
    return "pusher" if device.can_push else "operator"


def record_contact(device: Device, output: str | os.PathLike, params: ContactParams,
                   force: bool = False, sweep_only: bool = False,
                   subscribers: Iterable[Subscriber] = (),
                   prompt: Callable[[str], None] | None = None) -> RunResult:
    """Run a contact campaign on ``device`` into the session file ``output``."""
    rig = device.rig
    mode = campaign_mode(device)
    check_against_rig(rig, params)
    names = device.channel_names
    if mode == "pusher":  # a static plan: check every step before anything moves
        collect(campaign_plan(rig, params, mode, sweep_only, channel_names=names))
    info = {**params.to_dict(), "mode": mode, "sweep_only": sweep_only}
    session = create_session(device, output, PROTOCOL, info, force=force)
    runner = Runner(device, session, subscribers)
    return runner.run(campaign_plan(rig, params, mode, sweep_only, channel_names=names,
                                    prompt=prompt))


# --- reading campaigns ---------------------------------------------------------------------
@dataclass
class Campaign:
    """The labelled contact samples of one or more campaign files."""

    X: np.ndarray                 # (n, F) features
    y: np.ndarray                 # (n,) labels
    groups: np.ndarray            # (n,) trial keys "file-index:trial"
    rig_name: str
    tip_source: str
    spheres: dict[str, dict | None]
    files: list[dict]
    trials: list[dict]
    features: tuple[str, ...] = contact.FEATURES

    @property
    def n_trials(self) -> int:
        return len(np.unique(self.groups))


def _phases(events) -> list[tuple[float, dict]]:
    return [(t, info) for t, kind, info in events if kind == "phase" and "name" in info]


def _windows(phases, name: str) -> list[tuple[float, float, dict]]:
    """(start, end, info) of each phase ``name``: it lasts until the next phase event."""
    out = []
    for k, (t, info) in enumerate(phases):
        if info.get("name") == name:
            end = phases[k + 1][0] if k + 1 < len(phases) else math.inf
            out.append((t, end, info))
    return out


def trial_windows(phases, mode: str) -> list[tuple[int, float, float, dict]]:
    """(trial, start, end, trial info) of every trial that had a contact.

    The window starts at the trial's ``contact`` phase (operator mode) or at its ``trial``
    phase (pusher mode: the push starts with it) and ends at the next phase event.
    """
    out = []
    index = {}
    skipped = set()
    for k, (_t, info) in enumerate(phases):
        name = info.get("name")
        if name in ("trial", "contact") and "trial" in info:
            index.setdefault(int(info["trial"]), {})[name] = k
        elif name == "skipped" and "trial" in info:
            skipped.add(int(info["trial"]))
    for trial, where in index.items():
        if trial in skipped or "trial" not in where:
            continue
        k = where.get("contact")
        if k is None:
            if mode == "operator":
                continue  # the run stopped before the operator's push was seen
            k = where["trial"]
        end = phases[k + 1][0] if k + 1 < len(phases) else math.inf
        out.append((trial, phases[k][0], end, phases[where["trial"]][1]))
    return out


def _read_campaign_file(path: Path, index: int):
    with SessionReader(path) as reader:
        protocol = reader.attr("protocol")
        if protocol != PROTOCOL:
            raise BadInput(f"'{path}' is not a contact campaign (its protocol is "
                           f"'{protocol}'): record one with softlab record-contact")
        rig = reader.rig()
        params = reader.json_attr("protocol_params", {}) or {}
        n = reader.stream_length("samples")
        samples = reader.stream("samples", stop=n)
        truth = {}
        if reader.has_stream("truth"):
            n = min(n, reader.stream_length("truth"))
            truth = reader.stream("truth", columns=reader.channel_names("truth"), stop=n)
            samples = {k: v[:n] for k, v in samples.items()}
        events = reader.events()
        summary = reader.summary()
    return rig, params, samples, truth, events, summary


def load_campaign(paths: Iterable[str | os.PathLike]) -> Campaign:
    """The labelled samples of campaign files, checked: same rig, known labels."""
    X_parts, y_parts, g_parts, files, trials = [], [], [], [], []
    rig_name = None
    source = None
    spheres: dict[str, dict | None] = {}
    paths = [Path(p) for p in paths]
    if not paths:
        raise BadInput("no campaign files given")
    for index, path in enumerate(paths):
        rig, params, samples, truth, events, summary = _read_campaign_file(path, index)
        if rig_name is None:
            rig_name = rig.name
        elif rig.name != rig_name:
            raise BadInput(f"'{path}' was recorded on rig '{rig.name}', the other files on "
                           f"'{rig_name}': train one rig at a time")
        columns = {**samples, **truth}
        file_source = "tracker" if tracker_columns(truth) and np.isfinite(
            truth["disc4_x"]).any() else "estimate"
        if source is None:
            source = file_source
        elif file_source != source:
            source = "estimate"
        tips = {"tracker": tip_positions(rig, columns, "tracker") if file_source == "tracker"
                else None, "estimate": tip_positions(rig, columns, "estimate")}
        pressure = np.asarray(samples["chamber_pressure"], dtype=float)
        t = np.asarray(samples["t"], dtype=float)
        phases = _phases(events)
        default = ContactParams()
        radii = {"tracker": float(params.get("sphere_radius_m", default.sphere_radius_m)),
                 "estimate": float(params.get("estimate_sphere_radius_m",
                                              default.estimate_sphere_radius_m))}
        refs = _windows(phases, "reference")
        if not refs:
            raise BadInput(f"'{path}' has no free-space reference: not a complete campaign "
                           "(was it recorded with --sweep-only?)")
        in_ref = np.zeros(len(t), bool)
        for start, end, _info in refs:
            in_ref |= (t >= start) & (t < end)
        levels = [float(info["pressure_pa"]) for _s, _e, info in refs]
        file_spheres = {}
        for name, tip in tips.items():
            file_spheres[name] = None if tip is None else contact.BoundingSphere.from_reference(
                pressure[in_ref], tip[in_ref], levels, radii[name])
        for name, sphere in file_spheres.items():
            if sphere is not None and name not in spheres:
                spheres[name] = sphere.to_dict()
        sphere = file_spheres[file_source]
        outside = sphere.outside(tips[file_source], pressure)
        features = contact.feature_matrix(samples)
        usable = np.all(np.isfinite(features), axis=1)
        file_trials = 0
        file_samples = 0
        for trial, start, end, info in trial_windows(phases, params.get("mode", "pusher")):
            label = str(info.get("label", ""))
            if label not in contact.LABELS:
                raise BadInput(f"'{path}' trial {trial} has the unknown label '{label}' "
                               f"(labels: {', '.join(contact.LABELS)})")
            rows = (t >= start) & (t < end) & outside & usable
            count = int(np.count_nonzero(rows))
            trials.append({"file": str(path), "trial": trial, "label": label,
                           "pressure_pa": info.get("pressure_pa"), "samples": count})
            if not count:
                continue
            X_parts.append(features[rows])
            y_parts.append(np.full(count, label, dtype=object))
            g_parts.append(np.full(count, f"{index}:{trial}", dtype=object))
            file_trials += 1
            file_samples += count
        files.append({"path": str(path), "created_utc": summary.get("created_utc"),
                      "samples": summary.get("samples"), "complete": summary.get("complete"),
                      "labelled_samples": file_samples, "trials": file_trials})
    if not X_parts:
        raise BadInput("the campaign files hold no labelled contact samples (no push left the "
                       "bounding sphere)")
    return Campaign(np.concatenate(X_parts), np.concatenate(y_parts).astype(str),
                    np.concatenate(g_parts).astype(str), rig_name or "", source or "estimate",
                    spheres, files, trials)


# --- training and the model file -----------------------------------------------------------
@dataclass
class TrainResult:
    model: dict
    evaluations: list[contact.Evaluation]
    chosen: contact.Evaluation
    campaign: Campaign
    fit_s: float


def _utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def model_dict(pipeline, data, chosen, evaluations, seed: int, features: list[str],
               **extra) -> dict:
    """The contact model file's dict (formats/contact_model.py): the fitted pipeline, what it
    was trained on, its evaluation and provenance; ``extra`` keys (feature sets) are added."""
    return {
        "format": MODEL_FORMAT,
        "format_version": MODEL_FORMAT_VERSION,
        "softlab_version": softlab.__version__,
        "created_utc": _utc_now(),
        "classifier": chosen.classifier,
        "pipeline": pipeline,
        "features": features,
        **extra,
        "labels": [str(c) for c in pipeline.classes_],
        "rig": data.rig_name,
        "tip_source": data.tip_source,
        "spheres": {k: v for k, v in data.spheres.items() if v is not None},
        "evaluation": {
            "grouped_accuracy": chosen.grouped_accuracy,
            "random_split_accuracy": chosen.random_split_accuracy,
            "confusion_labels": list(chosen.labels),
            "confusion": chosen.confusion.tolist(),
            "comparison": {e.classifier: {"grouped_accuracy": e.grouped_accuracy,
                                          "random_split_accuracy": e.random_split_accuracy}
                           for e in evaluations},
            "seed": seed,
        },
        "provenance": {"files": data.files, "samples": int(len(data.y)),
                       "trials": int(data.n_trials), "trained_utc": _utc_now()},
    }


def train(paths: Iterable[str | os.PathLike], classifier: str = "rf", seed: int = 0,
          campaign: Campaign | None = None) -> TrainResult:
    """Evaluate one classifier (or ``all``) on campaign files and fit the model to keep."""
    import time

    names = list(contact.CLASSIFIERS) if classifier == "all" else [classifier]
    for name in names:
        if name not in contact.CLASSIFIERS:
            raise BadInput(f"unknown classifier '{name}' (classifiers: "
                           f"{', '.join(contact.CLASSIFIERS)}, or all)")
    data = campaign if campaign is not None else load_campaign(paths)
    contact.check_dataset(data.y, data.groups)
    evaluations = [contact.evaluate(name, data.X, data.y, data.groups, seed) for name in names]
    # the best grouped accuracy; on a tie the paper's choice, the random forest
    chosen = max(evaluations, key=lambda e: (e.grouped_accuracy, e.classifier == "rf"))
    start = time.perf_counter()
    pipeline = contact.make_pipeline(chosen.classifier, seed, probability=True).fit(data.X,
                                                                                   data.y)
    fit_s = time.perf_counter() - start
    model = model_dict(pipeline, data, chosen, evaluations, seed, list(data.features))
    return TrainResult(model, evaluations, chosen, data, fit_s)


def check_model_rig(model: dict, rig: Rig, channel_names: Iterable[str], where: str) -> None:
    """The model must come from this rig, and the device must report its features."""
    if model.get("rig") != rig.name:
        raise BadInput(f"the model was trained on rig '{model.get('rig')}', but {where} is rig "
                       f"'{rig.name}'")
    missing = [f for f in model["features"] if f not in set(channel_names)]
    if missing:
        raise BadInput(f"{where} does not report the model's feature channel(s) "
                       f"{', '.join(missing)}")


# --- live detection ------------------------------------------------------------------------
@dataclass
class DetectReport:
    events: list[contact.Event]
    labels: list[str]
    tip_source: str
    predict_ms: list[float]

    @property
    def scored(self) -> list[contact.Event]:
        return [e for e in self.events if e.truth]

    @property
    def accuracy(self) -> float | None:
        scored = self.scored
        if not scored:
            return None
        return float(np.mean([e.label(self.labels)[0] == e.truth for e in scored]))


class ContactDetector:
    """Subscriber: bounding-sphere events on the stream, each classified by the model.

    ``on_event(kind, event)`` is called with "open" and "close"; the truth that labels events
    for scoring comes from the run (a simulated plan's ``label(truth=...)`` step, seen in
    ``RunState.labels``) or from a replayed campaign's trial windows.
    """

    def __init__(self, model: dict, rig: Rig, channel_names: list[str],
                 on_event: Callable[[str, contact.Event], None] | None = None,
                 session=None, time_offset: float = 0.0):
        self.model = model
        self.rig = rig
        self.names = list(channel_names)
        spheres = model["spheres"]
        if tracker_columns(self.names) and "tracker" in spheres:
            self.source = "tracker"
        else:
            self.source = "estimate"
        if self.source not in spheres:
            raise BadInput("the model has no bounding sphere for tips estimated from the "
                           "photocells, and the device has no tracker")
        sphere = contact.BoundingSphere.from_dict(spheres[self.source])
        pipeline = model["pipeline"]
        self.classes = [str(c) for c in pipeline.classes_]
        self.tracker = contact.EventTracker(sphere, pipeline.predict_proba, self.classes)
        self.on_event = on_event or (lambda kind, event: None)
        self.session = session
        self.time_offset = time_offset
        self.truth: str | None = None          # the run's label(truth=...), batch by batch
        self.truth_windows: list[tuple[float, float, str]] = []  # from a replayed campaign
        self.last_t = 0.0

    def _truth_at(self, t: float) -> str | None:
        if self.truth is not None:
            return self.truth
        for start, end, label in self.truth_windows:
            if start <= t < end:
                return label
        return None

    def __call__(self, batch: SampleBatch, state: RunState | None) -> None:
        if state is not None:
            self.truth = state.labels.get("truth")
        if not len(batch):
            return
        cols = {n: batch.values[:, i] for i, n in enumerate(self.names)}
        tip = tip_positions(self.rig, cols, self.source)
        if self.source == "tracker":  # between tracker frames: hold the last reading
            tip = _hold(tip)
        X = contact.feature_matrix(cols, self.model["features"])
        t = batch.board_time + self.time_offset
        self.last_t = float(t[-1])
        usable = np.all(np.isfinite(X), axis=1) & self._settled(t, cols["chamber_pressure"])
        opened, closed = self.tracker.update(t[usable], tip[usable],
                                             cols["chamber_pressure"][usable], X[usable])
        for event in opened:
            event.truth = self._truth_at(event.start_t)
            self.on_event("open", event)
        for event in closed:
            self._closed(event)

    def _settled(self, t: np.ndarray, pressure: np.ndarray) -> np.ndarray:
        """False while the pressure moves, and for SETTLE_S after: the free-space tip moves
        with it (and the photocells lag behind the wall), so the sphere does not apply."""
        jumps = np.abs(np.diff(pressure, prepend=self._last_pressure)) > SETTLE_STEP_PA
        self._last_pressure = float(pressure[-1])
        since = np.where(jumps, t, -np.inf)
        since = np.maximum.accumulate(np.maximum(since, self._moved_t))
        self._moved_t = float(since[-1])
        return t - since > SETTLE_S

    _last_pressure = math.nan
    _moved_t = -math.inf

    def _closed(self, event: contact.Event) -> None:
        label, confidence = event.label(self.classes)
        if self.session is not None:
            self.session.event(event.end_t or event.start_t, "contact_detected",
                               start_t=event.start_t, end_t=event.end_t, label=label,
                               confidence=confidence, samples=event.samples,
                               truth=event.truth, pressure_pa=event.pressure,
                               predict_ms=event.predict_ms)
        self.on_event("close", event)

    def finish(self) -> None:
        event = self.tracker.finish(self.last_t)
        if event is not None:
            self._closed(event)

    def report(self) -> DetectReport:
        events = self.tracker.events
        return DetectReport(events, self.classes, self.source, [e.predict_ms for e in events])


def _hold(tip: np.ndarray) -> np.ndarray:
    """Fill NaN rows with the previous finite row (the tracker's last frame)."""
    ok = np.all(np.isfinite(tip), axis=1)
    if ok.all() or not ok.any():
        return tip
    index = np.where(ok, np.arange(len(tip)), 0)
    np.maximum.accumulate(index, out=index)
    out = tip[index]
    out[: np.argmax(ok)] = np.nan
    return out


def push_plan(rig: Rig, model: dict, pushes: int, seed: int,
              params: ContactParams) -> Iterator[Msg]:
    """Simulator: ``pushes`` random contacts at the model's pressures, for the detector."""
    rng = np.random.default_rng([seed, 0xD7])
    sphere = model["spheres"].get("tracker") or model["spheres"]["estimate"]
    pressures = list(sphere["pressures_pa"])
    labels = [label for label in model["labels"] if label in contact.LABELS]
    yield phase("detect", pushes=pushes, mode="pusher")
    yield stream(params.rate_hz)
    current = None
    for k in range(pushes):
        pressure = float(pressures[int(rng.integers(len(pressures)))])
        label = labels[int(rng.integers(len(labels)))]
        disc, direction = contact.parse_label(label)
        lo, hi = params.depth_m.get(disc, (0.01, 0.02))
        depth = float(rng.uniform(lo, hi))
        free = wire_targets(rig, pressure)
        if pressure != current:
            yield command("targets", *free)
            yield acquire(params.settle_s)
            current = pressure
        yield phase("push", index=k, label=label, pressure_pa=pressure, depth_m=depth)
        yield acquire(params.before_s)
        yield command("targets", *wire_targets(rig, pressure, disc,
                                               contact.DIRECTION_ANGLES[direction], depth))
        yield label_step(truth=label)
        yield acquire(params.hold_s)
        yield command("targets", *free)
        yield acquire(params.after_s)
        yield label_step()
    yield stop_stream()


def passive_plan(rate_hz: float, duration_s: float | None) -> Iterator[Msg]:
    yield phase("detect", mode="passive")
    yield stream(rate_hz)
    yield acquire(math.inf if duration_s is None else duration_s)
    yield stop_stream()


def replay_truth(path: str | os.PathLike) -> tuple[list[tuple[float, float, str]], float]:
    """A replayed campaign's trial windows (start, end, label) in board time, or none."""
    try:
        with SessionReader(path) as reader:
            if reader.attr("protocol") != PROTOCOL:
                return [], 0.0
            events = reader.events()
            reader_params = reader.json_attr("protocol_params", {})
            n = min(1, reader.stream_length("samples"))
            s = reader.stream("samples", columns=["t", "board_time"], stop=n)
    except BadInput:
        return [], 0.0
    offset = float(s["t"][0] - s["board_time"][0]) if n else 0.0
    mode = (reader_params or {}).get("mode", "pusher")
    windows = [(start - offset, end - offset, str(info.get("label")))
               for _k, start, end, info in trial_windows(_phases(events), mode)]
    return windows, offset


def check_detect(device: Device, model: dict, pushes: int | None,
                 params: ContactParams | None = None) -> None:
    """Everything detect-contact can check before it starts (BadInput, exit 2)."""
    rig = device.rig
    check_model_rig(model, rig, device.channel_names, f"the device {device.url}")
    if pushes is not None and not device.can_push:
        raise BadInput("--pushes needs a simulated rig with a pusher (sim://squishy)")
    if pushes is not None and pushes < 1:
        raise BadInput(f"--pushes must be at least 1, got {pushes}")
    if pushes is not None:
        params = params or load_protocol()
        check_against_rig(rig, replace(params, pressures_pa=tuple(
            (model["spheres"].get("tracker") or model["spheres"]["estimate"])["pressures_pa"])))


def detect_contact(device: Device, model: dict, output: str | os.PathLike, force: bool = False,
                   duration_s: float | None = None, pushes: int | None = None, seed: int = 0,
                   params: ContactParams | None = None,
                   on_event: Callable[[str, contact.Event], None] | None = None,
                   subscribers: Iterable[Subscriber] = ()) -> tuple[RunResult, DetectReport]:
    """Classify every bounding-sphere event of a device's stream (simulator: ``pushes`` random
    contacts; a replay: its recording; a real rig: whatever the operator does)."""
    rig = device.rig
    params = params or load_protocol()
    check_detect(device, model, pushes, params)
    windows: list[tuple[float, float, str]] = []
    if device.source_file is not None:
        windows, _offset = replay_truth(device.source_file)
    session = create_session(device, output, DETECT_PROTOCOL,
                             {"model_rig": model.get("rig"), "classifier": model["classifier"],
                              "pushes": pushes, "duration_s": duration_s, "seed": seed},
                             force=force)
    detector = ContactDetector(model, rig, device.channel_names, on_event, session)
    detector.truth_windows = windows
    if pushes is not None:
        plan = push_plan(rig, model, pushes, seed, params)
    else:
        plan = passive_plan(params.rate_hz, duration_s)
    runner = Runner(device, session, [detector, *subscribers])
    result = runner.run(plan)
    detector.session = None  # closed: an event still open at the end is reported, not stored
    detector.finish()
    return result, detector.report()


# --- training by feature set (softlab train-contact --features/--ablation/--importances) ----
@dataclass
class FeatureTrainResult:
    """``TrainResult``'s fields, plus what :func:`train_features` adds."""

    model: dict
    evaluations: list[contact.Evaluation]
    chosen: contact.Evaluation
    campaign: Any
    fit_s: float
    feature_set: str = "all"
    preprocess: str = "auto"
    saved_because: str = ""
    ablation: list[cf.Ablation] = field(default_factory=list)
    importances: dict[str, tuple[float, float]] | None = None


def train_features(paths, classifier: str = "rf", seed: int = 0, features: str = "all",
                   preprocess: str = "auto", save: str | None = None,
                   with_ablation: bool = False, with_importances: bool = False,
                   campaign=None) -> FeatureTrainResult:
    """Evaluate ``classifier`` (or ``all``) on a feature set, fit and describe the model to save.

    save : a classifier code, ``best`` (the best grouped accuracy) or None: the named classifier,
        or with ``all`` the random forest (the paper's).
    """
    import time

    names = list(contact.CLASSIFIERS) if classifier == "all" else [classifier]
    for name in names:
        if name not in contact.CLASSIFIERS:
            raise BadInput(f"unknown classifier '{name}' (classifiers: "
                           f"{', '.join(contact.CLASSIFIERS)}, or all)")
    if save is not None and save != "best" and save not in names:
        raise BadInput(f"--save {save}: not among the classifiers trained "
                       f"({', '.join(names)}); name one of them, or best")
    if preprocess not in cf.PREPROCESS:
        raise BadInput(f"--preprocess must be one of {', '.join(cf.PREPROCESS)}, got "
                       f"'{preprocess}'")
    chosen_features = cf.feature_set(features)
    data = campaign if campaign is not None else load_campaign(paths)
    contact.check_dataset(data.y, data.groups)
    evaluations = [cf.evaluate(n, data.X, data.y, data.groups, seed, chosen_features,
                               preprocess) for n in names]
    if save == "best":
        chosen = max(evaluations, key=lambda e: (e.grouped_accuracy, e.classifier == "rf"))
        because = "best grouped accuracy (--save best)"
    else:
        pick = save or (names[0] if len(names) == 1 else "rf")
        chosen = next(e for e in evaluations if e.classifier == pick)
        because = ("named (--save)" if save else "named (--classifier)" if len(names) == 1
                   else "the paper's random forest (default with --classifier all; --save "
                        "best saves the best)")
    start = time.perf_counter()
    pipeline = cf.make_pipeline(chosen.classifier, seed, chosen_features, preprocess,
                             probability=True).fit(data.X, data.y)
    fit_s = time.perf_counter() - start
    model = model_dict(pipeline, data, chosen, evaluations, seed,
                       list(contact.FEATURES),   # the pipeline's input columns
                       feature_set=features, features_used=list(chosen_features),
                       preprocess=cf.resolve_preprocess(chosen.classifier, preprocess),
                       saved_because=because)
    result = FeatureTrainResult(model, evaluations, chosen, data, fit_s, features,
                                model["preprocess"], because)
    if with_ablation:
        result.ablation = cf.ablation(chosen.classifier, data.X, data.y, data.groups, seed,
                                   preprocess)
        model["evaluation"]["ablation"] = {
            a.feature_set: {"grouped_accuracy": a.evaluation.grouped_accuracy,
                            "random_split_accuracy": a.evaluation.random_split_accuracy}
            for a in result.ablation}
    if with_importances:
        result.importances = cf.permutation_importances(chosen.classifier, data.X, data.y,
                                                     data.groups, seed, chosen_features,
                                                     preprocess)
        model["evaluation"]["permutation_importance"] = {
            f: {"mean": m, "std": s} for f, (m, s) in result.importances.items()}
    return result


# --- seed 001's eqs 7-10 fitted to a free-space sweep (softlab fit-photocells) -----------------
def fit_photocell_session(path: str | os.PathLike, initial_s: float | None = None):
    """Read a recording with photocells 3, 4 and a tracker; fit eqs 7-10
    (:mod:`softlab.numerics.photocell_fit`): a ``PhotocellFit``."""
    from softlab.numerics import photocell_fit as pf
    from softlab.store import SessionReader

    path = Path(path)
    with SessionReader(path) as reader:
        rig = reader.rig()
        names = reader.channel_names("samples")
        truth_names = reader.channel_names("truth")
        if not {"photocell3", "photocell4"} <= set(names):
            raise BadInput(f"'{path}' has no photocell3 and photocell4 channels (a Squishy "
                           "recording has them)")
        n = min(reader.stream_length("samples"), reader.stream_length("truth"))
        samples = reader.stream("samples", ["t", "photocell3", "photocell4"], stop=n)
        disc = int(rig.geometry.get("disc_count", 4))
        tip_cols = [f"disc{disc}_{a}" for a in "xyz"]
        base_cols = [f"disc1_{a}" for a in "xyz"]
        if {"curve_radius", "turning_angle"} <= set(truth_names):
            truth = reader.stream("truth", ["curve_radius", "turning_angle"], stop=n)
            radius, turning = truth["curve_radius"], truth["turning_angle"]
            source = "the truth channels curve_radius, turning_angle"
        elif set(tip_cols) <= set(truth_names):
            truth = reader.stream("truth", tip_cols + [c for c in base_cols
                                                       if c in truth_names], stop=n)
            tip = np.column_stack([truth[c] for c in tip_cols])
            if set(base_cols) <= set(truth_names):
                tip = tip - np.column_stack([truth[c] for c in base_cols])
            radius, turning = pf.pcc_from_tip(tip, float(rig.geometry_value("length_m")))
            source = f"disc {disc}'s tracked centre (eqs 1-2 inverted)"
        else:
            raise BadInput(f"'{path}' has no tracker truth for the tip disc (disc{disc}_x/y/z) "
                           "to fit against")
        phases = [(t, info) for t, kind, info in reader.events() if kind == "phase"]
    return pf.fit_recording(samples, radius, turning, phases, rig.geometry, n, source,
                            initial_s)


def save_photocell_calibration(result, rig_name: str, path: str | os.PathLike,
                                source: str, force: bool = False) -> Path:
    """A calibration file (``softlab.calibration``) whose ``params`` are the fitted constants."""
    from softlab.formats.calibration import save_calibration as save
    from softlab.numerics.calibration import Calibration

    cal = Calibration(rig=rig_name, sensors=[], protocol="photocell-law",
                      params=result.params(), source={"session": str(source)},
                      extras={"photocell_fit": result.to_json()})
    return save(cal, path, force=force)


__all__ = ["Campaign", "ContactParams", "ContactDetector", "DetectReport", "TipMonitor",
           "TrainResult", "campaign_plan", "check_against_rig", "detect_contact",
           "load_campaign", "load_model", "load_protocol", "record_contact", "save_model",
           "FeatureTrainResult", "fit_photocell_session", "save_photocell_calibration", "train",
           "train_features", "wire_targets"]
