"""``detect-contact``: every bounding-sphere event of a device's stream classified live
(simulated pushes, a replay with its recorded labels beside, or whatever the operator does).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace

import numpy as np

from softlab.device.base import Device, SampleBatch
from softlab.errors import BadInput
from softlab.numerics import contact
from softlab.protocols.contact.declared import (
    DETECT_PROTOCOL,
    PROTOCOL,
    SETTLE_S,
    SETTLE_STEP_PA,
    ContactParams,
    check_against_rig,
    load_protocol,
    tip_positions,
    tracker_columns,
    wire_targets,
)
from softlab.protocols.contact.training import _phases, check_model_rig, trial_windows
from softlab.protocols.runner import (
    Msg,
    Runner,
    RunResult,
    RunState,
    Subscriber,
    acquire,
    command,
    phase,
    stop_stream,
    stream,
)
from softlab.protocols.runner import label as label_step
from softlab.protocols.session import create_session
from softlab.rigs import Rig
from softlab.store import SessionReader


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

