"""``record-contact``: the campaign's plan (the free-space sweep, then every pressure's reference
and every label x trial), pushed by the device where it can push (``Device.can_push``), else by
the operator, prompted, with the bounding sphere confirming each push.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator

import numpy as np

from softlab.device.base import Device
from softlab.errors import BadInput
from softlab.numerics import contact
from softlab.protocols.contact.declared import (
    POLL_S,
    PROTOCOL,
    ContactParams,
    check_against_rig,
    sphere_radius,
    tip_positions,
    tracker_columns,
    wire_targets,
)
from softlab.protocols.runner import (
    Msg,
    Reading,
    Runner,
    RunResult,
    Subscriber,
    acquire,
    collect,
    command,
    phase,
    stop_stream,
    stream,
)
from softlab.protocols.session import create_session
from softlab.rigs import Rig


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

