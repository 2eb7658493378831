"""Per-configuration errors of a configurations session (``softlab configuration-errors``).

:func:`configuration_errors` averages each model's estimates and the markers over every held
configuration (the session's ``configuration`` phase windows) and measures both metrics of
Sorensen & Killpack per configuration: the marker errors and the centre line's distances.
"""

from __future__ import annotations

import os
from pathlib import Path

from softlab.errors import BadInput
from softlab.estimators._rig import truth_points as rig_truth_points
from softlab.numerics import metrics
from softlab.numerics.configurations import (
    DEFAULT_MODELS,
    ConfigurationReport,
    ModelConfigurations,
    dense_centre_line,
)
from softlab.protocols.session import phase_windows


def configuration_errors(path: str | os.PathLike, models=DEFAULT_MODELS,
                         calibration: str | os.PathLike | None = None) -> ConfigurationReport:
    """Both metrics per configuration for each model of a configurations session."""
    from softlab.estimators import get
    from softlab.store import SessionReader

    path = Path(path)
    with SessionReader(path) as reader:
        rig = reader.rig()
        if not reader.has_stream("truth"):
            raise BadInput(f"'{path}' has no ground truth to measure errors against")
        truth = reader.truth_on_samples()  # the tracker's channels at the samples' times
        n = min([reader.stream_length("samples"), *(len(v) for v in truth.values())])
        samples = reader.stream("samples", stop=n)
        truth = {k: v[:n] for k, v in truth.items()}
        events = reader.events()
    windows = phase_windows(events, "configuration")
    if not windows:
        raise BadInput(f"'{path}' holds no configurations (no 'configuration' phases): record "
                       "one with softlab record-protocol")
    labels = metrics.configuration_labels(samples["t"], [(a, b) for a, b, _ in windows])
    count = len(windows)
    cal = None
    if calibration is not None:
        from softlab.formats.calibration import load_calibration

        cal = load_calibration(calibration)
    report = None
    for name in models:
        est = get(name)(rig, samples, cal)
        if est.points is None:
            raise BadInput(f"model '{name}' estimates no points to compare with the markers")
        if report is None:
            report = ConfigurationReport(path, rig.name, count, list(est.point_names))
            report.truth = metrics.window_average(rig_truth_points(rig, est.point_names, truth),
                                                  labels, count)
        points = metrics.window_average(est.points, labels, count)
        params = {k: metrics.window_average(v, labels, count) for k, v in est.params.items()}
        curves, markers, source = dense_centre_line(name, rig, params, points)
        report.models.append(ModelConfigurations(
            name, metrics.point_errors(markers, report.truth),
            metrics.curve_distances(report.truth, curves), source, curves))
    if report is None:
        raise BadInput("no model asked for")
    return report


__all__ = ["configuration_errors"]
