"""Putting a tracker recording on a session's clock: the lag of a motion both streams see.

A session's board and a tracker exported to a file (C3D, CSV) keep their own clocks. When the
arm moves, both see it at the same moments: the board's sensors change, the tracked points move.
:func:`motion_lag` compares the two *activity* envelopes on one time grid,

* the board's: the sum over its channels of ``|d z_i / dt|``, each channel ``z_i`` scaled by its
  own robust spread (median absolute deviation), so no channel's unit dominates;
* the tracker's: the speed of its points, ``sum_j |d p_j / dt|``,

and finds the lag that maximizes their normalized cross-correlation (by FFT): a coarse lag,
robust to what the channels measure. It is then refined (:func:`refine_lag`) to the lag at
which the board's channels, by least squares, best explain the points' positions, to a fifth
of a grid step. The uncertainty is the standard error of the refined lags of ``segments``
consecutive pieces of the session. Signals are smoothed over ``smooth_s`` first.

When the session's channels and the tracker's points are *the same motion* (a tracked point
the session also holds), the lag is exact to a fraction of a frame. When they are only
related (motor counters lead the tip by the tendons' friction play, stretch sensors lag it by
their viscoelasticity), the lag carries that physical delay: tens of ms on the sperling twin,
which the segments' spread does not show. Align on a common point, or give a sync pair.

Pure numpy; times in seconds, the lag such that ``session time = tracker time + lag``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Lag:
    lag_s: float            # session time = tracker time + lag_s
    uncertainty_s: float    # standard error of the lag, s
    peak: float             # normalized correlation at the lag (1: identical envelopes)
    segment_lags_s: tuple[float, ...]


def activity(t, columns, grid, smooth_s: float, scaled: bool) -> np.ndarray:
    """Summed |d/dt| of ``columns`` (n, C) sampled at ``t`` (n,), on ``grid``, smoothed."""
    t = np.asarray(t, float)
    x = np.asarray(columns, float).reshape(len(t), -1)
    keep = np.isfinite(t) & np.all(np.isfinite(x), axis=1)
    t, x = t[keep], x[keep]
    if len(t) < 3:
        return np.zeros(len(grid))
    if scaled:
        spread = np.median(np.abs(x - np.median(x, axis=0)), axis=0)
        spread[spread == 0] = 1.0
        x = x / spread
    cols = np.column_stack([np.interp(grid, t, x[:, j]) for j in range(x.shape[1])])
    dt = grid[1] - grid[0]
    k = max(1, int(round(smooth_s / dt)))
    kernel = np.ones(k) / k
    cols = np.column_stack([np.convolve(cols[:, j], kernel, mode="same")
                            for j in range(cols.shape[1])])
    if scaled:
        rate = np.sum(np.abs(np.gradient(cols, dt, axis=0)), axis=1)
    else:  # the speed of each point (x, y, z of a point: consecutive columns of three)
        d = np.gradient(cols, dt, axis=0)
        rate = np.sum(np.linalg.norm(d.reshape(len(grid), -1, 3), axis=2), axis=1) \
            if cols.shape[1] % 3 == 0 else np.sum(np.abs(d), axis=1)
    return np.convolve(rate, kernel, mode="same")


def _xcorr_lag(a: np.ndarray, b: np.ndarray, max_shift: int) -> tuple[float, float]:
    """Shift s (fractional samples) maximizing corr(a[i], b[i - s]); and the peak value."""
    a = a - a.mean()
    b = b - b.mean()
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return math.nan, 0.0
    n = len(a) + len(b) - 1
    size = 1 << (n - 1).bit_length()
    c = np.fft.irfft(np.fft.rfft(a, size) * np.conj(np.fft.rfft(b, size)), size)
    shifts = np.r_[np.arange(0, max_shift + 1), np.arange(-max_shift, 0)]
    values = c[shifts % size] / (na * nb)
    i = int(np.argmax(values))
    s, peak = float(shifts[i]), float(values[i])
    left, right = values[i - 1], values[(i + 1) % len(values)]
    denom = left - 2 * values[i] + right
    if abs(shifts[i]) < max_shift and denom < 0:
        s += 0.5 * (left - right) / denom
    return s, peak


def refine_lag(session_t, board, tracker_t, points, lag0: float, half_width_s: float,
               step_s: float, smooth_s: float = 0.05) -> float:
    """The lag near ``lag0`` at which the board's channels explain the tracker's point
    positions best by least squares (a linear map with an intercept), on the stretch of the
    session that every candidate lag covers; parabola-refined. Same quantity on both sides (a
    tracked point the session also has): the exact lag, to a fraction of a frame."""
    session_t = np.asarray(session_t, float)
    tracker_t = np.asarray(tracker_t, float)
    board = np.asarray(board, float).reshape(len(session_t), -1)
    points = np.asarray(points, float).reshape(len(tracker_t), -1)
    lo = max(session_t[0], tracker_t[0] + lag0 + half_width_s)
    hi = min(session_t[-1], tracker_t[-1] + lag0 - half_width_s)
    grid = np.arange(lo, hi, step_s)
    if len(grid) < 20:
        return lag0
    k = max(1, int(round(smooth_s / step_s)))
    kernel = np.ones(k) / k

    def smooth(x):
        return np.column_stack([np.convolve(x[:, j], kernel, mode="same")
                                for j in range(x.shape[1])])

    ok_b = np.all(np.isfinite(board), axis=1)
    bg = smooth(np.column_stack([np.interp(grid, session_t[ok_b], board[ok_b, j])
                                 for j in range(board.shape[1])]))
    design = np.column_stack([bg, np.ones(len(grid))])
    pinv = np.linalg.pinv(design)
    ok_p = np.all(np.isfinite(points), axis=1)
    lags = lag0 + np.arange(-half_width_s, half_width_s + step_s / 10, step_s / 5)
    cost = np.empty(len(lags))
    for i, lag in enumerate(lags):  # a few hundred candidate lags, each one vectorized fit
        pg = smooth(np.column_stack([np.interp(grid - lag, tracker_t[ok_p], points[ok_p, j])
                                     for j in range(points.shape[1])]))
        r = pg - design @ (pinv @ pg)
        cost[i] = float(np.sum(r**2))
    j = int(np.argmin(cost))
    lag = float(lags[j])
    if 0 < j < len(lags) - 1:
        a, b, c = cost[j - 1], cost[j], cost[j + 1]
        denom = a - 2 * b + c
        if denom > 0:
            lag += 0.5 * (a - c) / denom * (lags[1] - lags[0])
    return lag


def motion_lag(session_t, board, tracker_t, points, max_lag_s: float = 30.0,
               step_s: float | None = None, smooth_s: float = 0.05,
               segments: int = 4) -> Lag:
    """The lag that puts tracker times onto the session's clock (see the module docstring).

    session_t (n,), board (n, C): the session's times and its sensor channels;
    tracker_t (m,), points (m, 3k): the tracker's own times and its points' coordinates, m;
    max_lag_s: the largest |lag| searched beyond the difference of the two starts;
    step_s: the grid step (default: the tracker's median frame period).
    """
    session_t = np.asarray(session_t, float)
    tracker_t = np.asarray(tracker_t, float)
    if step_s is None:
        step_s = float(np.median(np.diff(tracker_t)))
    # Shift the tracker so both start together: the lag searched is then the rest.
    start_gap = float(session_t[0] - tracker_t[0])
    tt = tracker_t + start_gap
    lo = min(session_t[0], tt[0]) - max_lag_s
    hi = max(session_t[-1], tt[-1]) + max_lag_s
    grid = np.arange(lo, hi, step_s)
    inside_b = (grid >= session_t[0]) & (grid <= session_t[-1])
    inside_m = (grid >= tt[0]) & (grid <= tt[-1])
    a = activity(session_t, board, grid, smooth_s, scaled=True) * inside_b
    b = activity(tt, points, grid, smooth_s, scaled=False) * inside_m
    max_shift = int(math.ceil(max_lag_s / step_s))
    s, peak = _xcorr_lag(a, b, max_shift)
    lag = start_gap + s * step_s
    # the same on consecutive pieces of the session, for the spread
    pieces = []
    span = np.flatnonzero(inside_b)
    for part in np.array_split(span, max(segments, 1)):
        if len(part) < 10:
            continue
        mask = np.zeros(len(grid), bool)
        mask[part] = True
        sp, pk = _xcorr_lag(a * mask, b, max_shift)
        if np.isfinite(sp) and pk > 0.3:
            pieces.append(start_gap + sp * step_s)
    coarse = (float(np.std(pieces, ddof=1)) / math.sqrt(len(pieces))
              if len(pieces) >= 2 else math.inf)
    # Then the lag at which the board explains the points' velocities best, in a window of
    # a few coarse errors (at least 5 grid steps, at most 1 s) around it, for the whole run
    # and for each piece (their spread: the uncertainty).
    half = min(max(3 * coarse, 5 * step_s), 1.0) if np.isfinite(coarse) else 1.0
    lag = refine_lag(session_t, board, tracker_t, points, lag, half, step_s, smooth_s)
    fine = []
    bounds = np.array_split(np.arange(len(session_t)), max(segments, 1))
    for part in bounds:
        if len(part) < 50:
            continue
        fine.append(refine_lag(session_t[part], np.asarray(board)[part], tracker_t, points,
                               lag, min(half, 0.2), step_s, smooth_s))
    floor = step_s / math.sqrt(12) / 5
    spread = (float(np.std(fine, ddof=1)) / math.sqrt(len(fine))
              if len(fine) >= 2 else math.inf)
    return Lag(float(lag), max(floor, spread), peak, tuple(fine))
