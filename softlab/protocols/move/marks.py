"""The move protocol's ``mark`` step: one row per target point, and its ``move`` stream group.

:func:`mark` is the plan's step; :class:`PointMarks`, registered on the move's runner
(:meth:`~softlab.protocols.runner.Runner.register`), holds what the step needs (the forward
model, the point names, the dwell's samples and tracker frames) and writes each row: target,
commanded and reached counts, the model's and the tracker's tip, the tracking error.
:func:`move_stream_specs` declares the group's columns.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from softlab.protocols.runner import Msg, Runner
from softlab.store import ColumnSpec, SessionWriter


def add_stream(session: SessionWriter, group: str, specs: list[ColumnSpec]) -> None:
    """Add a stream group to a session before its first sample."""
    session.add_stream(group, specs)


def mark(index: int, label: str, target: Sequence[float], counts: Sequence[int]) -> Msg:
    """Record point ``index`` in the session's ``move`` group: its target, commanded counts,
    the state reached, the errors (replies with the row; :class:`PointMarks`)."""
    return Msg("mark", {"index": int(index), "label": label,
                        "target": [float(v) for v in target],
                        "counts": [int(c) for c in counts]})


class PointMarks:
    """The move protocol's ``mark`` step and its state, registered on one runner.

    It wraps the runner's ``settle`` to keep the last settle record and to start collecting the
    dwell (the samples stored after it, seen as a subscriber); ``mark`` averages the tracker's
    tip over the dwell, evaluates ``forward`` (reached counters (N,) -> the model's tip) and
    appends one row to the session's ``move`` group. ``rows`` holds every point's row.
    """

    def __init__(self, forward: Callable[[np.ndarray], np.ndarray] | None,
                 point_names: Sequence[str]):
        self.forward = forward
        self.point_names = tuple(point_names)
        self.rows: list[dict[str, Any]] = []
        self._settled: dict[str, Any] = {"reached": False, "after_s": 0.0}
        self._dwell: list[np.ndarray] | None = None
        self._frames: list[np.ndarray] | None = None  # the tracker's frames over the dwell

    def install(self, runner: Runner) -> PointMarks:
        settle_step = runner.handlers["settle"]

        def settled(runner: Runner, **args: Any) -> dict[str, Any]:
            info = settle_step(runner, **args)
            self._settled, self._dwell = info, []
            self._frames = [] if runner.tracker is not None else None
            return info

        runner.register("settle", settled)
        runner.register("mark", self.mark)
        runner.subscribers.insert(0, self._collect)
        runner.frame_subscribers.append(self._collect_frames)
        return self

    def _collect(self, batch, _state) -> None:
        if self._dwell is not None and len(batch):
            self._dwell.append(batch.values)

    def _collect_frames(self, values: np.ndarray) -> None:
        if self._frames is not None and len(values):
            self._frames.append(values)

    def mark(self, runner: Runner, index, label, target, counts) -> dict[str, Any]:
        names = runner.device.channel_names
        reached_counts = runner.counts
        settled = self._settled
        # The tracker's tip, averaged over the dwell (the samples since the settle ended).
        held = np.concatenate(self._dwell) if self._dwell else runner.latest[None, :]
        self._dwell = None
        tracked, self._frames = self._frames, None
        tracker = runner.tracker
        point_names = self.point_names
        truth = np.full(len(point_names), np.nan)
        for i, axis in enumerate(point_names):
            name = f"tip_{axis}"
            if tracker is not None and name in tracker.channels:
                if tracked:  # the tracker's frames over the dwell, not the board's twin
                    frames = np.concatenate(tracked)
                    truth[i] = float(np.mean(frames[:, tracker.channels.index(name)]))
            elif name in names:
                truth[i] = float(np.mean(held[:, names.index(name)]))
        model = (np.asarray(self.forward(reached_counts), dtype=float)
                 if self.forward is not None and np.all(np.isfinite(reached_counts))
                 else np.full(len(point_names), np.nan))
        target = np.asarray(target, dtype=float)
        row = {
            "index": index, "label": label, "target": target.tolist(), "counts": counts,
            "reached_counts": reached_counts.tolist(), "reached": bool(settled["reached"]),
            "settle_time_s": float(settled["after_s"]), "truth": truth.tolist(),
            "model": model.tolist(),
            "tracking_error_m": float(np.linalg.norm(truth - target)),
            "model_error_m": float(np.linalg.norm(model - target)),
        }
        self.rows.append(row)
        now = runner.now()
        columns = {"t": [now], "seq": [index], "board_time": [runner.latest_t],
                   "host_time": [now], "reached": [float(row["reached"])],
                   "settle_time": [row["settle_time_s"]], "error": [row["tracking_error_m"]],
                   "model_error": [row["model_error_m"]]}
        for i, axis in enumerate(point_names):
            columns[f"target_{axis}"] = [target[i]]
            columns[f"tip_{axis}"] = [truth[i]]
            columns[f"model_{axis}"] = [model[i]]
        for i, act in enumerate(runner.actuators):
            columns[f"commanded_{act}"] = [float(counts[i])]
            columns[f"reached_{act}"] = [float(reached_counts[i])]
        runner.session.append("move", columns)
        runner.session.event(now, "point", **dict(row))
        return row


def move_stream_specs(point_names: Sequence[str], actuators: Sequence[str]) -> list[ColumnSpec]:
    """Columns of the ``move`` stream group: one row per target point."""
    specs = []
    for axis in point_names:
        specs.append(ColumnSpec(f"target_{axis}", "m", "position", f"target tip {axis}"))
    for axis in point_names:
        specs.append(ColumnSpec(f"tip_{axis}", "m", "position",
                                f"ground-truth tip {axis}, mean over the dwell (NaN without a "
                                "tracker)"))
    for axis in point_names:
        specs.append(ColumnSpec(f"model_{axis}", "m", "position",
                                f"forward model's tip {axis} from the reached counters"))
    for act in actuators:
        specs.append(ColumnSpec(f"commanded_{act}", "count", "count",
                                f"counter target sent to {act}"))
        specs.append(ColumnSpec(f"reached_{act}", "count", "count",
                                f"{act}'s counter when the point was recorded"))
    specs += [
        ColumnSpec("reached", "1", "other", "1 if the counters arrived within the tolerance"),
        ColumnSpec("settle_time", "s", "time", "time the counters took to arrive"),
        ColumnSpec("error", "m", "length", "tracking error |ground-truth tip - target|"),
        ColumnSpec("model_error", "m", "length", "|model tip from the reached counters - target|"),
    ]
    return specs


__all__ = ["PointMarks", "add_stream", "mark", "move_stream_specs"]
