"""Maselli et al.'s output filter; its Tables II and III: tip RMSE per axis over a
pattern's repeats.

The paper runs patterns 1 and 2 three times each and reports, per pattern, the mean and the
standard deviation over the repeats of ``RMSE_x, RMSE_y, RMSE_z`` (mm) and of eq. (2)'s
normalized ``RMSE_i [%]`` (Table II); the babbling pattern once. Its generalization test
(Table III) repeats them with a new set of strips, keeping the calibration curves.

Here (``softlab pattern-errors``):

* the **repeats** of a session of ``isupport-pattern1``/``-pattern2`` are cut from its
  ``pattern`` phase and the protocol's own schedule (stored in the session's parameters): repeat
  k spans its steps' holds; a babbling session is one window;
* the estimate is the ``cc`` estimator's tip on the calibrated strip lengths, then the paper's
  **output filter** (step 3 of its pipeline: a 50th-order FIR low-pass at 0.01 normalized
  cut-off, i.e. **0.5 Hz** at 100 Hz; :func:`output_filter`, zero phase like MATLAB's filtfilt);
* the **calibration**: each session's own (the ``calibration`` group ``softlab calibrate``
  writes into it) for Table II, or one given calibration for every session — calibrate on one
  set of patterns (or strips), test on another: Table III.

Here the pure part, the output filter on arrays; the repeats, the scoring of a session and the
generalization protocol are :mod:`softlab.protocols.calibrate`'s (``session_errors``,
``generalize``); the tables that ``softlab pattern-errors`` prints,
:mod:`softlab.commands.isupport`'s.
"""

from __future__ import annotations

import math

import numpy as np

from softlab.errors import BadInput

OUTPUT_FILTER_HZ = 0.5
OUTPUT_FILTER_TAPS = 51  # "a 50th order low-pass filter"


def output_filter(values, rate_hz: float, cutoff_hz: float = OUTPUT_FILTER_HZ,
                  numtaps: int = OUTPUT_FILTER_TAPS) -> np.ndarray:
    """Zero-phase FIR low-pass of estimates along time (axis 0), as the paper's step 3.

    values : ndarray, shape (n, ...)   estimates over time (NaN bridged, kept NaN)
    rate_hz : sample rate; cutoff_hz : cut-off (0.5 Hz: 0.01 of the Nyquist rate at 100 Hz)
    returns : ndarray like ``values``; unchanged when too short for the filter
    """
    from softlab.numerics.calibration import zero_phase_lowpass

    cutoff = cutoff_hz / (0.5 * rate_hz)
    if not 0 < cutoff < 1:
        raise BadInput(f"output filter: {cutoff_hz:g} Hz must be above 0 and below half the "
                       f"sample rate ({0.5 * rate_hz:g} Hz)")
    values = np.asarray(values, dtype=float)
    flat = values.reshape(len(values), -1)
    out = np.column_stack([zero_phase_lowpass(flat[:, k], numtaps, cutoff)
                           for k in range(flat.shape[1])]) if flat.size else flat.copy()
    return out.reshape(values.shape)


def filter_estimate(est, rate_hz: float, cutoff_hz: float = OUTPUT_FILTER_HZ,
                    numtaps: int = OUTPUT_FILTER_TAPS):
    """The same Estimate with its tip and points low-passed by :func:`output_filter`."""
    est.tip = output_filter(est.tip, rate_hz, cutoff_hz, numtaps)
    if est.points is not None:
        est.points = output_filter(est.points, rate_hz, cutoff_hz, numtaps)
    est.source = (est.source + f"; output low-passed at {cutoff_hz:g} Hz "
                  f"({numtaps - 1}th-order FIR, zero phase)").lstrip("; ")
    return est


def filtered_estimator(func, times, cutoff_hz: float = OUTPUT_FILTER_HZ,
                       numtaps: int = OUTPUT_FILTER_TAPS):
    """An estimator whose output is low-passed (``softlab estimate --output-filter-hz``).

    ``times`` (n,) s: the recording's sample times, for the rate. Call it on whole recordings:
    a zero-phase filter of a block sees only that block.
    """
    if not (cutoff_hz > 0 and math.isfinite(cutoff_hz)):
        raise BadInput(f"--output-filter-hz must be more than 0, got {cutoff_hz:g}")
    rate = sample_rate(times)

    def run(rig, samples, calibration=None):
        return filter_estimate(func(rig, samples, calibration), rate, cutoff_hz, numtaps)

    return run


def sample_rate(t) -> float:
    dt = np.diff(np.asarray(t, dtype=float))
    dt = dt[np.isfinite(dt) & (dt > 0)]
    if not dt.size:
        raise BadInput("cannot tell the sample rate: fewer than two increasing sample times")
    return float(1.0 / np.median(dt))


__all__ = ["OUTPUT_FILTER_HZ", "OUTPUT_FILTER_TAPS", "filter_estimate", "filtered_estimator",
           "output_filter", "sample_rate"]
