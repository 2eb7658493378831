"""``softlab estimate``: shape estimates of a recording, and their errors against ground truth.

:func:`estimate_session` reads a session file, applies a calibration when one is given, runs
each requested estimator (:mod:`softlab.estimators`) over every sample, and, where the recording
has ground truth, computes the papers' metrics (:mod:`softlab.numerics.metrics`): error per
marker, the error distribution, mean and median per configuration, RMSE per axis and
normalized RMSE.

With an output path it writes a **copy** of the input with the estimates added under
``estimates/<model>/`` (``docs/estimate.md``); the input itself is never modified, and an
existing output is refused without ``force``. The copy is written to a temporary file beside the
output and renamed into place when complete, so an error leaves no half-written file.

Configurations: a recording made by ``softlab record-protocol`` marks each held configuration
with a ``configuration`` phase; per-sample statistics then cover the samples inside those hold
windows only (the transitions between them are left out), and the per-configuration metrics
average each window's estimates and markers first, as Sorensen & Killpack does. A recording without
such phases is one window: every sample counts.
"""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from softlab.errors import BadInput, SessionFileError
from softlab.estimators import Estimate, available, expect_samples, get
from softlab.estimators._rig import tracked_points
from softlab.estimators._rig import truth_points as rig_truth_points
from softlab.formats.json_values import json_safe
from softlab.numerics import metrics
from softlab.numerics.threads import limit_threads, thread_budget
from softlab.protocols.estimate.configurations import configuration_errors
from softlab.protocols.estimate.output import PARAM_UNITS, _OutputWriter
from softlab.protocols.session import phase_windows
from softlab.store import SessionReader, check_output

#: Samples per block: each block is estimated by every model, scored and written, so the
#: temporaries stay in cache and memory stays bounded however long the recording.
BLOCK_ROWS = 1 << 14
#: Blocks read from the file at once (every column of the samples and of the truth).
READ_BLOCKS = 4
#: Samples kept per model for the overlay plot of a recording without configurations.
PLOT_SAMPLES = 6
#: Threads estimating the models (0, the default: one per core; 1: one model after the other,
#: in the calling thread; never more than :func:`softlab.numerics.threads.thread_budget`).
#: With threads, every model's estimate of the next block runs while
#: the calling thread scores the block before it (the models whose last block took longest
#: start first: the rod, then the others beside it). Each model's estimate of a block depends
#: on that block alone, and the blocks are scored model by model in order, so the report is
#: the same to the bit either way. The environment's ``SOFTLAB_ESTIMATE_THREADS`` sets it for
#: a process (docs/performance.md, round 6: a million samples on two cores).
MODEL_THREADS = int(os.environ.get("SOFTLAB_ESTIMATE_THREADS", "0"))


@dataclass
class ModelResult:
    """One model's metrics and what the plots need, or why it was skipped.

    errors : ndarray (n, M) m or None         per-sample error of each tracked point (kept
                                              when plots are asked for)
    tip : ndarray (n, 3) m or None            estimated tip (kept when plots are asked for)
    window_points : ndarray (K, M, 3) or None window-averaged points per configuration
    picked_points : ndarray (P, M, 3) or None points at ``EstimateReport.picks``
    """

    model: str
    metrics: dict[str, Any] = field(default_factory=dict)
    skipped: str | None = None
    point_names: list[str] = field(default_factory=list)
    errors: np.ndarray | None = None
    tip: np.ndarray | None = None
    window_points: np.ndarray | None = None
    picked_points: np.ndarray | None = None


@dataclass
class EstimateReport:
    """What ``softlab estimate`` prints (``to_json``), and what its plots draw."""

    input: Path
    rig: str
    samples: int
    has_truth: bool
    configurations: int
    calibration: str | None
    output: Path | None
    results: list[ModelResult]
    length_rmse_m: dict[str, float] = field(default_factory=dict)
    plots: list[Path] = field(default_factory=list)
    point_names: list[str] = field(default_factory=list)
    planar: bool = False
    labels: np.ndarray | None = None
    evaluate: np.ndarray | None = None
    picks: np.ndarray | None = None              # sample indices for the overlay
    truth_window_points: np.ndarray | None = None  # (K, M, 3)
    truth_picked_points: np.ndarray | None = None  # (P, M, 3)
    truth_tip: np.ndarray | None = None            # (n, 3)
    times: np.ndarray | None = None

    def to_json(self) -> dict[str, Any]:
        return json_safe({
            "input": str(self.input), "rig": self.rig, "samples": self.samples,
            "ground_truth": self.has_truth, "configurations": self.configurations,
            "calibration": self.calibration,
            "output": str(self.output) if self.output else None,
            "length_rmse_m": self.length_rmse_m or None,
            "models": [r.metrics for r in self.results if r.skipped is None],
            "skipped": [{"model": r.model, "reason": r.skipped}
                        for r in self.results if r.skipped is not None],
            "plots": [str(p) for p in self.plots],
        })


class _Calibrated:
    """A calibration applied once over the whole recording (it may depend on the history of
    each sensor), handed to the estimators block by block."""

    def __init__(self, calibration):
        self.calibration = calibration
        self.result = None

    def prepare(self, samples) -> None:
        self.result = self.calibration.apply(samples)

    def view(self, lo: int, hi: int):
        return _CalibrationView(self, lo, hi)

    def __getattr__(self, name):
        return getattr(self.calibration, name)


class _CalibrationView:
    """What an estimator sees of a calibration for samples ``lo:hi``."""

    def __init__(self, calibrated: _Calibrated, lo: int, hi: int):
        self._calibrated, self._lo, self._hi = calibrated, lo, hi

    def apply(self, samples):
        full, sl = self._calibrated.result, slice(self._lo, self._hi)
        in_range = getattr(full, "in_range", {}) or {}
        return SimpleNamespace(
            lengths={k: np.asarray(v)[sl] for k, v in full.lengths.items()},
            in_range={k: np.asarray(v)[sl] for k, v in in_range.items()},
            reference=dict(getattr(full, "reference", {}) or {}))

    def __getattr__(self, name):
        return getattr(self._calibrated.calibration, name)


def load_calibration(path: str | os.PathLike, rig):
    """The calibration at ``path``, checked against ``rig`` (issue 4's contract)."""
    from softlab.formats.calibration import load_calibration as load

    calibration = load(path)
    calibration.check_rig(rig)
    return calibration


def model_names(model: str) -> list[str]:
    """``all`` (every available estimator) or one checked model name."""
    if model == "all":
        return available()
    get(model)  # a BadInput listing the models if unknown
    return [model]


def _read(reader: SessionReader, whole: bool = True):
    """The samples, the truth's channel names and the common length.

    ``whole``: every column of the samples, whole (a calibration or the output filter needs
    the whole history); else only their times, the rest read block by block as the estimates
    go, like the truth (:func:`_truth`): a long recording's columns never sit in memory all
    at once.
    """
    n = reader.stream_length("samples")
    if n == 0:
        raise SessionFileError(f"'{reader.path}' has no samples to estimate from")
    truth_names: list[str] = []
    if reader.has_stream("truth"):  # the tracker's channels (never a simulator-only one)
        n = min(n, reader.truth_rows())
        truth_names = list(reader.truth_on_samples(stop=0))
    samples = reader.stream("samples", None if whole else ["t"], stop=n)
    return samples, truth_names, n


class _ReadAhead:
    """Rows ``lo:hi`` of a stream's columns (``read(lo, hi)``, a dict of arrays) for blocks
    asked in order, read :data:`READ_BLOCKS` blocks at a time: each call into the store opens
    the columns again (HDF5 then decompresses their chunks again, its chunk cache belonging to
    the open dataset), so four calls a chunk of 65,536 rows cost ~4x the reading."""

    def __init__(self, read, n: int):
        self.read, self.n = read, n
        self.lo = self.hi = 0
        self.columns: dict[str, np.ndarray] = {}

    def __call__(self, lo: int, hi: int) -> dict[str, np.ndarray]:
        if not (self.lo <= lo and hi <= self.hi):
            self.lo, self.hi = lo, min(self.n, max(hi, lo + READ_BLOCKS * BLOCK_ROWS))
            self.columns = self.read(self.lo, self.hi)
        return {k: v[lo - self.lo:hi - self.lo] for k, v in self.columns.items()}


def _truth(reader: SessionReader, names, lo: int, hi: int) -> dict[str, np.ndarray]:
    """Rows ``lo:hi`` of the truth columns ``names`` (those the file has)."""
    return reader.truth_on_samples(list(names), start=lo, stop=hi) if names else {}


def _tip_name(rig) -> str | None:
    """The tracked tip: a point named 'tip', or the point at the rig's full length."""
    points = tracked_points(rig)
    if any(p.name == "tip" for p in points):
        return "tip"
    length = rig.geometry.get("length_m")
    for p in points:
        if length is not None and p.position_m is not None and math.isclose(
                p.position_m, float(length), abs_tol=1e-9):
            return p.name
    return None


def _check_estimate(est: Estimate, n: int) -> None:
    if np.shape(est.tip) != (n, 3):
        raise ValueError(f"estimator '{est.model}' returned tip of shape {np.shape(est.tip)}, "
                         f"expected ({n}, 3)")
    if est.points is not None and (np.ndim(est.points) != 3 or est.points.shape[0] != n
                                   or est.points.shape[2] != 3
                                   or est.points.shape[1] != len(est.point_names)):
        raise ValueError(f"estimator '{est.model}' returned points of shape "
                         f"{np.shape(est.points)} for {len(est.point_names)} point names")


class _ModelRun:
    """Accumulates one model's estimates block by block; :meth:`finish` gives its metrics.

    Means, RMSEs and window averages are running sums over the blocks; the median and 95th
    percentile of the point errors come from :class:`metrics.StreamingQuantiles` (exact), the
    flags are counted block by block, and the per-sample point errors and tips are kept only
    for the plots (float32, ``keep_errors``).
    """

    def __init__(self, name, func, n, count, has_truth, picks, writer, evaluated=None,
                 keep_errors=True):
        self.name, self.func, self.n, self.count = name, func, n, count
        self.has_truth, self.picks, self.writer = has_truth, picks, writer
        # Without the plots the per-sample errors are not kept whole: their median and 95th
        # percentile come exactly from a selection that keeps only what can still hold them.
        self.evaluated_rows = n if evaluated is None else int(evaluated)
        self.keep_errors = keep_errors
        self.first: Estimate | None = None
        self.errors = None
        self.scored = False
        self.picked = None
        self.evaluated = 0
        self.err_max = -np.inf

    def add(self, lo, hi, est: Estimate, truth_block, tip_block, labels_block, evaluate_block,
            scored=None):
        """Score one block's estimate; ``scored``: its tracked points' errors and window sums
        if already computed (``metrics.point_errors`` of the points and ``truth_block``,
        ``metrics.block_window_sums`` of the points)."""
        errors, part = scored if scored is not None else (None, None)
        _check_estimate(est, hi - lo)
        if self.first is None:
            self.first = est
            self.flagged = 0                               # samples with any flag
            self.flag_hits = dict.fromkeys(est.flag_names, 0)   # samples with each bit
            self.tip = (np.empty((self.n, 3), np.float32) if self.keep_errors   # the plots'
                        else None)                                           # (metrics: per block)
            self.tip_sq = np.zeros(3)
            self.tip_count = np.zeros(3)
            if est.points is not None and self.has_truth:
                m = len(est.point_names)
                self.scored = True
                if self.keep_errors:
                    self.errors = np.empty((self.n, m), np.float32)
                self.quantiles = metrics.StreamingQuantiles((0.5, 0.95),
                                                            self.evaluated_rows * m)
                self.err_sum = np.zeros(m)
                self.err_count = np.zeros(m)
                self.sums = np.zeros((self.count, m, 3))
                self.hits = np.zeros((self.count, m, 3))
                self.picked = np.full((len(self.picks), m, 3), np.nan)
        if est.flags is not None:
            flags = np.asarray(est.flags)
            self.flagged += int(np.count_nonzero(flags))
            for bit in self.flag_hits:
                self.flag_hits[bit] += int(np.count_nonzero(flags & bit))
        if self.tip is not None:
            self.tip[lo:hi] = est.tip
        every = bool(evaluate_block.all())
        if tip_block is not None:
            diff = est.tip - tip_block
            if not every:
                diff = diff[evaluate_block]
            ok = np.isfinite(diff)
            self.tip_sq += np.where(ok, diff * diff, 0.0).sum(axis=0)
            self.tip_count += ok.sum(axis=0)
        if self.scored and est.point_names == self.first.point_names:
            if errors is None:
                errors = metrics.point_errors(est.points, truth_block)
            if self.errors is not None:
                self.errors[lo:hi] = errors
            chosen = errors if every else errors[evaluate_block]
            self.quantiles.add(chosen)
            if chosen.size and np.isfinite(chosen.sum()):   # the common case: one pass
                self.err_sum += chosen.sum(axis=0)
                self.err_count += len(chosen)
                self.evaluated += len(chosen)
                self.err_max = max(self.err_max, float(chosen.max()))
            elif chosen.size:
                ok = np.isfinite(chosen)
                self.err_sum += np.where(ok, chosen, 0.0).sum(axis=0)
                self.err_count += ok.sum(axis=0)
                self.evaluated += int(np.count_nonzero(ok.any(axis=1)))
                if ok.any():
                    self.err_max = max(self.err_max, float(chosen[ok].max()))
            if self.count:
                if scored is None:
                    part = metrics.block_window_sums(est.points, labels_block, self.count)
                metrics.add_window_sums((self.sums, self.hits), part)
            inside = (self.picks >= lo) & (self.picks < hi)
            self.picked[inside] = est.points[self.picks[inside] - lo]
        if self.writer is not None:
            self.writer.put(self.name, lo, hi, est, self.n)

    def finish(self, tip_span, truth_windows, evaluate) -> ModelResult:
        est = self.first
        out: dict[str, Any] = {
            "model": self.name, "source": getattr(est, "source", None), "samples": self.n,
            "points": list(est.point_names), "flags": self._flag_counts(),
            "evaluated_samples": 0, "marker_error_mean_m": None, "marker_error_median_m": None,
            "marker_error_p95_m": None, "marker_error_max_m": None,
            "marker_error_per_marker_m": None, "tip_rmse_m": None, "tip_nrmse_percent": None,
        }
        result = ModelResult(self.name, out, point_names=list(est.point_names),
                             errors=self.errors, tip=self.tip, picked_points=self.picked)
        if self.scored and self.err_count.sum() > 0:
            p50, p95 = self.quantiles.result()
            per_marker = np.full(len(self.err_sum), np.nan)
            np.divide(self.err_sum, self.err_count, out=per_marker, where=self.err_count > 0)
            out.update({
                "evaluated_samples": self.evaluated,
                "marker_error_mean_m": float(self.err_sum.sum() / self.err_count.sum()),
                "marker_error_median_m": float(p50), "marker_error_p95_m": float(p95),
                "marker_error_max_m": self.err_max,
                "marker_error_per_marker_m": dict(zip(est.point_names, per_marker.tolist(),
                                                      strict=True)),
            })
        if tip_span is not None and self.tip_count.sum() > 0:
            rmse = np.full(3, np.nan)
            np.divide(self.tip_sq, self.tip_count, out=rmse, where=self.tip_count > 0)
            rmse = np.sqrt(rmse)
            nrmse = np.full(3, np.nan)
            np.divide(100.0 * rmse, tip_span, out=nrmse, where=np.isfinite(tip_span)
                      & (tip_span > 0))
            out["tip_rmse_m"] = dict(zip("xyz", rmse.tolist(), strict=True))
            out["tip_nrmse_percent"] = dict(zip("xyz", nrmse.tolist(), strict=True))
        if self.count and self.scored and truth_windows is not None:
            window = np.full(self.sums.shape, np.nan)
            np.divide(self.sums, self.hits, out=window, where=self.hits > 0)
            result.window_points = window
            errors = metrics.point_errors(window, truth_windows)
            per = metrics.per_configuration_errors(errors)
            samples = self.hits[:, 0, 0].astype(int)
            finite = np.isfinite(per.median)
            any_error = np.isfinite(errors).any()
            out["configurations"] = {
                "count": self.count,
                # Sorensen & Killpack's numbers: window-averaged estimates, then errors per marker
                "window_marker_error_mean_m": float(np.nanmean(errors)) if any_error else None,
                "window_marker_error_median_m": float(np.nanmedian(errors))
                if any_error else None,
                "config_median_mean_m": float(per.median[finite].mean())
                if finite.any() else None,
                "config_median_min_m": float(per.median[finite].min()) if finite.any() else None,
                # Columns, one entry per configuration (pandas.DataFrame(...) reads it as is).
                "per_configuration": {
                    "index": list(range(self.count)), "samples": samples.tolist(),
                    "mean_m": json_safe(np.asarray(per.mean, float)),
                    "median_m": json_safe(np.asarray(per.median, float))},
            }
        if self.writer is not None:
            self.writer.finish(self.name, est, out)
        return result

    def _flag_counts(self) -> dict[str, int]:
        counts = {"nominal": self.n - self.flagged}      # (a sample never given: nominal)
        for bit, name in sorted(self.first.flag_names.items()):
            counts[name] = self.flag_hits[bit]
        return counts


def estimate_session(input_path: str | os.PathLike, model: str = "all",
                     output: str | os.PathLike | None = None, force: bool = False,
                     calibration: str | os.PathLike | None = None,
                     plot_dir: str | os.PathLike | None = None,
                     output_filter_hz: float | None = None) -> EstimateReport:
    """Estimate every sample of a recording with one model or ``all``; see the module docstring.

    Raises BadInput (exit 2) for an unknown model, a model that does not apply to the rig (when
    one model is asked for; ``all`` skips those and says why), a file that is not a session, an
    existing output without ``force``, or an output that is the input.
    """
    input_path = Path(input_path)
    names = model_names(model)
    if plot_dir is not None:  # the figures' output rule before the work, not after it
        from softlab.plots.estimates import REPORT_FIGURES
        from softlab.plots.figures import check_figures

        check_figures(plot_dir, REPORT_FIGURES, force)
    if output is not None:
        output = Path(output)
        if output.exists() and input_path.exists() and output.resolve() == input_path.resolve():
            raise BadInput(f"the output '{output}' is the input file: the input is never "
                           "modified, choose another name")
        check_output(output, force, inputs=[input_path])
    reader = SessionReader(input_path)
    try:
        return _estimate(reader, input_path, names, model, output, force, calibration,
                         plot_dir, output_filter_hz)
    finally:
        expect_samples(0)
        reader.close()


def _estimate(reader, input_path, names, model, output, force, calibration, plot_dir,
              output_filter_hz) -> EstimateReport:
    rig = reader.rig()
    whole = calibration is not None or bool(output_filter_hz)
    samples, truth_names, n = _read(reader, whole)
    expect_samples(n)       # the blocks to come, for an estimator with a start-up cost

    ahead = _ReadAhead(lambda lo, hi: reader.stream("samples", start=lo, stop=hi), n)

    def rows(lo, hi):
        """Samples lo:hi, every column."""
        if whole:
            return {k: v[lo:hi] for k, v in samples.items()}
        return ahead(lo, hi)

    events = reader.events()
    windows = phase_windows(events, "configuration")
    times = np.asarray(samples["t"], dtype=float)
    labels = metrics.configuration_labels(times, [(a, b) for a, b, _ in windows])
    count = len(windows)
    evaluate = labels >= 0 if count else np.ones(n, bool)
    cal = None
    if calibration is not None:
        cal = _Calibrated(load_calibration(calibration, rig))
        cal.prepare(samples)
    has_truth = bool(truth_names)
    picks = np.unique(np.linspace(0, n - 1, min(PLOT_SAMPLES, n)).round().astype(np.int64))
    results: dict[str, ModelResult] = {}
    runs: list[_ModelRun] = []
    writer = _OutputWriter(input_path, output, calibration, force) if output is not None else None
    pool = None
    took: dict[str, float] = {}     # each model's last block, seconds (which to start first)
    try:
        # The output filter (Maselli et al.'s 0.5 Hz step 3) is zero phase: one block, all samples.
        block_rows = n if output_filter_hz else BLOCK_ROWS
        funcs = {}
        for name in names:
            func = get(name)
            if output_filter_hz:
                from softlab.numerics.isupport import filtered_estimator

                func = filtered_estimator(func, times, output_filter_hz)
            funcs[name] = func
        pool = _model_pool(len(names)) if n > block_rows else None

        def estimated(name, block, lo, hi, truth_block=None, point_names=None):
            """A model's estimate of rows lo:hi and, where it gives the tracked points, their
            errors against the truth and their window sums (computed where the estimate ran:
            on a pool's thread)."""
            start = time.perf_counter()
            est = funcs[name](rig, block, cal.view(lo, hi) if cal else None)
            took[name] = time.perf_counter() - start
            scored = None      # the block's scoring that needs nothing but the block
            if truth_block is not None and est.points is not None \
                    and est.point_names == point_names and np.shape(est.points) == np.shape(
                        truth_block):
                scored = (metrics.point_errors(est.points, truth_block),
                          metrics.block_window_sums(est.points, labels[lo:hi], count)
                          if count else None)
            return est, scored

        # Which models apply: each estimator checks the rig (and the channels) on the first
        # block (at once on the pool's threads, the rod's kernel loading beside the others).
        first = rows(0, min(n, block_rows))
        firsts = {name: pool.submit(estimated, name, first, 0, len(first["t"]))
                  for name in names} if pool is not None else {}
        for name in names:
            try:
                est, _ = (firsts[name].result() if name in firsts else
                          estimated(name, first, 0, len(first["t"])))
            except BadInput as exc:
                if model != "all":
                    raise
                results[name] = ModelResult(name, skipped=str(exc))
                continue
            run = _ModelRun(name, funcs[name], n, count, has_truth, picks, writer,
                            int(np.count_nonzero(evaluate)), keep_errors=plot_dir is not None)
            run.pending = est
            runs.append(run)
        if not runs:
            reasons = "; ".join(r.skipped or "" for r in results.values())
            raise BadInput(f"no model applies to rig '{rig.name}' ({reasons})")
        point_names = runs[0].pending.point_names
        tip_name = _tip_name(rig) if has_truth else None
        truth_sums = truth_hits = None
        if has_truth and count:
            truth_sums = np.zeros((count, len(point_names), 3))
            truth_hits = np.zeros_like(truth_sums)
        truth_picked = np.full((len(picks), len(point_names), 3), np.nan)
        tip_truth = None     # the true tip, whole for the plots (else block by block)
        if tip_name and plot_dir is not None:
            tip_columns = [c for c in truth_names if c in {f"{tip_name}_{a}" for a in "xyz"}]
            tip_truth = rig_truth_points(rig, [tip_name], _truth(reader, tip_columns, 0, n),
                                         0, n)[:, 0]
        truth_ahead = _ReadAhead(lambda lo, hi: _truth(reader, truth_names, lo, hi), n)
        # the true tip's span over the evaluated samples (per axis), as the blocks go
        tip_max, tip_min, tip_seen = np.full(3, -np.inf), np.full(3, np.inf), False

        def truth_of(lo, hi):
            """The block's truth (its columns, tracked points and tip), its share of the
            truth's window sums and picks and of the tip's span taken, in block order."""
            nonlocal tip_max, tip_min, tip_seen
            if not has_truth:
                return None, None, None
            truth = truth_ahead(lo, hi)
            tip_block = None
            if tip_name:
                tip_block = (tip_truth[lo:hi] if tip_truth is not None else
                             rig_truth_points(rig, [tip_name], truth, 0, hi - lo)[:, 0])
                chosen = tip_block[evaluate[lo:hi]]
                finite = np.isfinite(chosen)
                if finite.any():
                    tip_seen = True
                    tip_max = np.maximum(tip_max, np.where(finite, chosen, -np.inf).max(0))
                    tip_min = np.minimum(tip_min, np.where(finite, chosen, np.inf).min(0))
            truth_block = rig_truth_points(rig, point_names, truth, 0, hi - lo)
            if count:
                metrics.window_sums(truth_block, labels[lo:hi], count,
                                    into=(truth_sums, truth_hits))
            inside = (picks >= lo) & (picks < hi)
            truth_picked[inside] = truth_block[picks[inside] - lo]
            return truth, truth_block, tip_block

        def submit(lo):
            """The block at ``lo``: its truth, and every model's estimate started on the pool's
            threads (the models whose last block took longest first)."""
            hi = min(n, lo + block_rows)
            block = rows(lo, hi)
            truths = truth_of(lo, hi)
            jobs = {run.name: pool.submit(estimated, run.name, block, lo, hi, truths[1],
                                          point_names)
                    for run in sorted(runs, key=lambda r: -took[r.name])}
            return truths, jobs

        coming: dict[int, tuple] = {}   # the next block, estimated while one is scored
        for lo in range(0, n, block_rows):  # blocks of samples, every model on each
            hi = min(n, lo + block_rows)
            if lo in coming:
                (truth, truth_block, tip_block), jobs = coming.pop(lo)
            else:
                (truth, truth_block, tip_block), jobs = truth_of(lo, hi), {}
            if pool is not None and hi < n:
                coming[hi] = submit(hi)
            block = first if lo == 0 or jobs else rows(lo, hi)
            for run in runs:
                scored = None
                if lo == 0:
                    est = run.pending
                elif run.name in jobs:
                    est, scored = jobs[run.name].result()
                else:
                    est, scored = estimated(run.name, block, lo, hi, truth_block, point_names)
                run.pending = None
                tb = truth_block if est.point_names == point_names or truth_block is None \
                    else rig_truth_points(rig, est.point_names, truth, 0, hi - lo)
                run.add(lo, hi, est, tb, tip_block, labels[lo:hi], evaluate[lo:hi], scored)
        tip_span = tip_max - tip_min if tip_seen else None
        truth_windows = None
        if truth_sums is not None:
            truth_windows = np.full(truth_sums.shape, np.nan)
            np.divide(truth_sums, truth_hits, out=truth_windows, where=truth_hits > 0)
        for run in runs:
            results[run.name] = run.finish(tip_span, truth_windows, evaluate)
        if writer is not None:
            writer.close()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        if pool is not None:    # no model left running, whatever happened
            pool.shutdown(wait=True, cancel_futures=True)
    report = EstimateReport(
        input_path, rig.name, n, has_truth, count,
        str(calibration) if calibration is not None else None, output,
        [results[name] for name in names if name in results], point_names=point_names,
        planar=not any("z" in p.axes for p in tracked_points(rig)), labels=labels,
        evaluate=evaluate, picks=picks, truth_window_points=truth_windows,
        truth_picked_points=truth_picked if has_truth else None, truth_tip=tip_truth,
        times=times)
    if cal is not None and has_truth:
        report.length_rmse_m = _length_rmse(cal.result, _truth(reader, truth_names, 0, n))
        for r in report.results:
            if r.skipped is None:
                r.metrics["length_rmse_m"] = dict(report.length_rmse_m)
    if plot_dir is not None:
        from softlab.plots import estimates as plots

        report.plots = plots.write_report_plots(report, Path(plot_dir),
                                                configuration_errors=configuration_errors,
                                                force=force)
    return report


def _model_pool(count: int):
    """Threads for the models (:data:`MODEL_THREADS`, at most the models and the threads this
    thread may start: the cores, or a ``--jobs`` worker's share), or None for one after the
    other."""
    budget = thread_budget()
    threads = min(MODEL_THREADS or budget, budget, count)
    if threads <= 1:
        return None
    return ThreadPoolExecutor(threads, thread_name_prefix="softlab-estimate",
                              initializer=limit_threads)    # each model on its own core


def _length_rmse(result, truth) -> dict[str, float]:
    out = {}
    for sensor, reference in (getattr(result, "reference", {}) or {}).items():
        if reference and reference in truth and sensor in result.lengths:
            out[sensor] = float(metrics.rmse(np.asarray(result.lengths[sensor], float),
                                             np.asarray(truth[reference], float)))
    return out


__all__ = ["BLOCK_ROWS", "PARAM_UNITS", "EstimateReport", "ModelResult", "configuration_errors",
           "estimate_session", "model_names"]
