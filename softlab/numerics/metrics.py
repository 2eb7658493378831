"""Accuracy metrics of shape estimates against ground truth: pure numerics, SI units.

The papers' metrics, vectorized over samples:

* error per marker (Sorensen & Killpack Fig. 7): the Euclidean distance of each estimated point from
  its tracked marker, :func:`point_errors`;
* the error distribution (Sorensen & Killpack Fig. 8): :func:`error_summary` over every marker and
  sample;
* distance of each marker from the estimated centre line (Sorensen & Killpack Fig. 6: "the distance
  from each IR marker to the predicted center line"), :func:`curve_distances`: the shortest distance
  to a polyline through the curve, never more than the point-to-point error of a point on it;
* median and mean per configuration (Sorensen & Killpack Fig. 6 and its headline "average median
  error"): :func:`per_configuration`. As the paper does, a configuration's estimates and markers are
  first averaged over its hold window ("the estimated values were averaged across that time"), then
  the per-marker errors of those averages are summarized;
* RMSE per axis and normalized RMSE in percent (Maselli et al. eq 2,
  ``RMSE_i[%] = RMSE_i / disp_max,i * 100``): :func:`rmse_per_axis`,
  :func:`normalized_rmse_percent`. ``disp_max,i`` is read as the peak-to-peak range of the true
  coordinate i over the recording (the paper: "the maximum displacement along coordinate i during
  the overall activation"); a coordinate that does not move (z of a planar rig) has no
  normalized RMSE (NaN).

Samples where an estimate or the truth is not finite are left out of every statistic (and
counted by the caller as flagged); no function divides by zero.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np

__all__ = [
    "ConfigurationErrors",
    "add_window_sums",
    "block_window_sums",
    "configuration_labels",
    "curve_distances",
    "error_summary",
    "normalized_rmse_percent",
    "per_configuration",
    "per_configuration_errors",
    "point_errors",
    "quantiles",
    "rmse",
    "rmse_per_axis",
    "window_average",
    "window_sums",
]


def point_errors(estimated, truth):
    """Euclidean distance between estimated and true points.

    Parameters
    ----------
    estimated, truth : ndarray, shape (n, M, D), metres
        Points (D = 2 or 3); NaN where unknown.

    Returns
    -------
    ndarray, shape (n, M), metres
        NaN where either point is not finite.
    """
    estimated = np.asarray(estimated, dtype=float)
    truth = np.asarray(truth, dtype=float)
    if estimated.shape != truth.shape:
        raise ValueError(f"estimated {estimated.shape} and truth {truth.shape} differ in shape")
    out = np.empty(estimated.shape[:-1])
    flat_e = estimated.reshape(-1, estimated.shape[-1])
    flat_t = truth.reshape(-1, truth.shape[-1])
    flat_o = out.reshape(-1)
    block = 1 << 16
    for lo in range(0, len(flat_o), block):  # blocks of points keep the temporaries in cache
        diff = flat_e[lo:lo + block] - flat_t[lo:lo + block]
        flat_o[lo:lo + block] = np.sqrt(np.einsum("pd,pd->p", diff, diff))
    return out


def error_summary(errors) -> dict[str, float | int]:
    """Mean, median, 95th percentile, maximum and count of the finite values of ``errors``.

    Parameters
    ----------
    errors : ndarray, any shape, metres

    Returns
    -------
    dict with ``mean``, ``median``, ``p95``, ``max`` (metres, NaN when empty) and ``count``.
    """
    values = np.asarray(errors, dtype=float).reshape(-1)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "p95": float("nan"),
                "max": float("nan"), "count": 0}
    p50, p95 = quantiles(values, (0.5, 0.95))
    return {"mean": float(values.mean()), "median": float(p50), "p95": float(p95),
            "max": float(values.max()), "count": int(values.size)}


def quantiles(values, q):
    """Quantiles ``q`` (fractions in [0, 1]) of the finite values, linear interpolation.

    The same numbers as ``np.percentile(values[finite], 100 q)``, from one partial sort of one
    copy (for the tens of millions of errors of a long recording). NaN when nothing is finite.

    Parameters
    ----------
    values : ndarray, any shape
    q : sequence of float

    Returns
    -------
    ndarray (len(q),), float64
    """
    flat = np.asarray(values).reshape(-1)
    if not np.isfinite(flat.sum()):
        flat = flat[np.isfinite(flat)]
    else:
        flat = flat.copy()
    q = np.asarray(q, dtype=float)
    if flat.size == 0:
        return np.full(q.shape, np.nan)
    position = q * (flat.size - 1)
    low = np.floor(position).astype(np.int64)
    high = np.minimum(low + 1, flat.size - 1)
    flat.partition(np.unique(np.concatenate([low, high])))
    a, b = flat[low].astype(float), flat[high].astype(float)
    return a + (b - a) * (position - low)


class StreamingQuantiles:
    """The quantiles of :func:`quantiles` (the same numbers, to the bit) of float32 values
    offered block by block, without keeping all of them.

    Every value is counted in a histogram of 65,536 bins over its float32 bit pattern (ordered
    like the values: a bin is the pattern's high 16 bits); a bin's values are kept until the
    counts prove that no wanted rank can fall inside it, whatever the values still to come:
    with ``below`` values seen in lower bins, ``inside`` in it and ``R`` still to come (at most
    ``total`` minus those seen), the bin holds no rank above ``below + inside + R - 1`` nor
    below ``below``, and the ranks wanted (``floor(q (N - 1))`` and the next) lie between those
    of the values seen so far and those of ``total``. A kept bin has all its values, so the
    ranks are read exactly at the end. One pass cannot select exactly in less than O(n)
    memory: for the median and the 95th percentile about two thirds of the values are kept at
    the worst point (three quarters of the errors of ``softlab estimate``'s 1,000,000-sample
    benchmark), so each block's kept values are stored sorted, as their bins (each once, with
    its count) and the low 16 bits of their patterns: 2 bytes a value instead of 4.

    q : sequence of float, fractions in [0, 1]
    total : int, an upper bound on the count of finite values that :meth:`add` will be given
    """

    BINS = 1 << 16

    def __init__(self, q, total: int):
        self.q = np.asarray(q, dtype=float)
        self.total = int(total)
        self.hist = np.zeros(self.BINS, np.int64)
        self.keep = np.ones(self.BINS, bool)
        # each block's kept values: (its bins ascending, their counts, the low 16 bits, sorted)
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.seen = 0
        self.stored = 0
        self._since = 0

    @staticmethod
    def _keys(values):
        """float32 values as uint32 keys in the values' order (a bin: a key's high 16 bits)."""
        bits = values.view(np.uint32)
        return np.where(bits >> 31 == 1, ~bits, bits | np.uint32(1 << 31))

    def add(self, values) -> None:
        v = np.asarray(values, dtype=np.float32).reshape(-1)
        if not np.isfinite(v.sum(dtype=np.float64)):
            v = v[np.isfinite(v)]
        if v.size == 0:
            return
        if self.seen + v.size > self.total:
            raise ValueError(f"more values ({self.seen + v.size}) than the stated total "
                             f"{self.total}")
        keys = self._keys(v)
        bins = keys >> np.uint32(16)
        counts = np.bincount(bins, minlength=self.BINS)
        self.hist += counts
        self.seen += v.size
        present = np.flatnonzero(counts * self.keep)        # the kept bins this block fills
        if present.size:
            if present.size < np.count_nonzero(counts):
                keys = keys[self.keep[bins]]
            keys.sort()
            self.parts.append((present, counts[present], keys.astype(np.uint16)))
            self.stored += keys.size
        self._since += v.size
        if self._since >= max(self.stored // 8, 1 << 16):
            self._prune()

    def _prune(self) -> None:
        self._since = 0
        rest = self.total - self.seen
        below = np.cumsum(self.hist) - self.hist
        top = below + self.hist + rest - 1
        keep = np.zeros(self.BINS, bool)
        for q in self.q:
            low_now = np.floor(q * max(self.seen - 1, 0))
            high_max = min(np.floor(q * max(self.total - 1, 0)) + 1, self.total - 1)
            keep |= (below <= high_max) & (top >= low_now)
        self.keep &= keep
        parts = []
        for present, counts, low in self.parts:
            mask = self.keep[present]
            if not mask.all():
                present, low = present[mask], low[np.repeat(mask, counts)]
                counts = counts[mask]
            if present.size:
                parts.append((present, counts, low))
        self.parts = parts
        self.stored = sum(p[2].size for p in parts)

    def _bin_values(self, b: int) -> np.ndarray:
        """The kept values of bin ``b``, sorted (float32)."""
        lows = []
        for present, counts, low in self.parts:
            i = int(np.searchsorted(present, b))
            if i < present.size and present[i] == b:
                start = int(counts[:i].sum())
                lows.append(low[start:start + int(counts[i])])
        low = np.sort(np.concatenate(lows)) if lows else np.empty(0, np.uint16)
        keys = (np.uint32(b) << np.uint32(16)) | low.astype(np.uint32)
        bits = np.where(keys >> np.uint32(31) == 1, keys & np.uint32(0x7FFFFFFF), ~keys)
        return bits.astype(np.uint32).view(np.float32)

    def result(self) -> np.ndarray:
        """The quantiles, float64 (len(q),); NaN when no finite value was given."""
        n = self.seen
        if n == 0:
            return np.full(self.q.shape, np.nan)
        position = self.q * (n - 1)
        low = np.floor(position).astype(np.int64)
        high = np.minimum(low + 1, n - 1)
        ends = np.cumsum(self.hist)
        cache: dict[int, np.ndarray] = {}

        def at(rank: int) -> float:
            b = int(np.searchsorted(ends, rank, side="right"))
            if b not in cache:
                values = self._bin_values(b)
                if not self.keep[b] or values.size != self.hist[b]:
                    raise AssertionError("StreamingQuantiles: a bin holding a wanted rank "
                                         "was dropped (the stated total was too small?)")
                cache[b] = values
            return float(cache[b][rank - (ends[b] - self.hist[b])])

        a = np.array([at(int(r)) for r in low])
        b = np.array([at(int(r)) for r in high])
        return a + (b - a) * (position - low)


def rmse(estimated, truth):
    """Root mean square of ``estimated - truth`` over axis 0, ignoring non-finite rows.

    Parameters
    ----------
    estimated, truth : ndarray, shape (n, ...)

    Returns
    -------
    ndarray, shape (...): NaN where no row is finite.
    """
    diff = np.asarray(estimated, dtype=float) - np.asarray(truth, dtype=float)
    ok = np.isfinite(diff)
    count = ok.sum(axis=0)
    total = np.where(ok, diff * diff, 0.0).sum(axis=0)
    out = np.full(np.shape(total), np.nan)
    np.divide(total, count, out=out, where=count > 0)
    return np.sqrt(out)


def rmse_per_axis(estimated, truth):
    """RMSE of each coordinate (Maselli et al.'s RMSE_x, RMSE_y, RMSE_z).

    Parameters
    ----------
    estimated, truth : ndarray, shape (n, D), metres

    Returns
    -------
    ndarray, shape (D,), metres
    """
    return rmse(estimated, truth)


def normalized_rmse_percent(estimated, truth):
    """Normalized RMSE per coordinate, percent of its peak-to-peak range (Maselli et al. eq 2).

    Parameters
    ----------
    estimated, truth : ndarray, shape (n, D), metres

    Returns
    -------
    ndarray, shape (D,), percent: NaN for a coordinate whose true range is 0 (or unknown).
    """
    truth = np.asarray(truth, dtype=float)
    finite = np.isfinite(truth)
    low = np.where(finite, truth, np.inf).min(axis=0)
    high = np.where(finite, truth, -np.inf).max(axis=0)
    span = high - low
    errors = rmse(estimated, truth)
    out = np.full(errors.shape, np.nan)
    np.divide(100.0 * errors, span, out=out, where=np.isfinite(span) & (span > 0))
    return out


def configuration_labels(times, windows):
    """Configuration index of each sample from hold windows.

    Parameters
    ----------
    times : ndarray (n,), s
        Sample times.
    windows : sequence of (start_s, stop_s)
        Hold windows in time order, non-overlapping; ``stop_s`` may be ``inf``.

    Returns
    -------
    ndarray (n,) int: the window's index, -1 outside every window.
    """
    times = np.asarray(times, dtype=float)
    labels = np.full(times.shape, -1, dtype=np.int64)
    if not len(windows):
        return labels
    bounds = np.asarray(windows, dtype=float).reshape(-1, 2)
    index = np.searchsorted(bounds[:, 0], times, side="right") - 1
    inside = (index >= 0) & (times < bounds[np.clip(index, 0, None), 1])
    labels[inside] = index[inside]
    return labels


def window_sums(values, labels, count, into=None):
    """Per-configuration sums and counts of the finite values, for averages over many blocks.

    Parameters
    ----------
    values : ndarray, shape (n, ...)
    labels : ndarray (n,) int
        Configuration of each sample (-1: none).
    count : int
        Number of configurations K.
    into : (sums, hits), optional
        Arrays of shape (K, ...) to add the block's sums and counts to, in place (only the
        rows of the configurations from the block's lowest label to its highest: the same
        bits as adding the returned arrays, without making and adding K rows a block).

    Returns
    -------
    sums, hits : ndarray, shape (K, ...)
        Sum and number of the finite values of each configuration; add the results of
        consecutive blocks of samples, then divide (:func:`window_average` does it at once).
        With ``into``: those arrays, the block added.
    """
    values = np.asarray(values, dtype=float)
    shape = (count,) + values.shape[1:]
    part = block_window_sums(values, labels, count)
    if into is not None:
        return add_window_sums(into, part)
    full_sums, full_hits = np.zeros(shape), np.zeros(shape)
    if part is not None:
        add_window_sums((full_sums, full_hits), part)
    return full_sums, full_hits


def block_window_sums(values, labels, count):
    """A block's share of :func:`window_sums`: ``(first, sums, hits)`` over the rows of the
    configurations ``first`` to ``first + len(sums) - 1`` that the block's labels touch, or
    None when it has no sample of any (:func:`add_window_sums` adds it to running sums; it can
    be made where the block's values are, e.g. on another thread)."""
    values = np.asarray(values, dtype=float)
    labels = np.asarray(labels)
    width = int(np.prod(values.shape[1:], dtype=int))
    keep = labels >= 0
    if count <= 0 or not keep.any():
        return None
    flat = values.reshape(len(values), -1)
    lab = labels
    if not keep.all():
        flat, lab = flat[keep], labels[keep]
    first = int(lab.min())
    span = int(lab.max()) - first + 1      # the rows this block touches: first to first + span
    lab = lab - first
    sums = np.zeros((span, width))
    hits = np.zeros_like(sums)
    all_finite = bool(np.isfinite(flat.sum()))
    ok = None if all_finite else np.isfinite(flat)
    clean = flat if all_finite else np.where(ok, flat, 0.0)
    if np.all(lab[1:] >= lab[:-1]):
        # Time-ordered windows: contiguous runs, one reduceat over the rows.
        starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
        runs = lab[starts]
        sums[runs] += np.add.reduceat(clean, starts, axis=0)
        if all_finite:
            hits[runs] += np.diff(np.r_[starts, len(lab)])[:, None]
        else:
            hits[runs] += np.add.reduceat(ok.astype(float), starts, axis=0)
    else:
        ok = np.isfinite(flat) if ok is None else ok
        for j in range(flat.shape[1]):  # one bincount per column, not per sample
            sums[:, j] += np.bincount(lab, weights=clean[:, j], minlength=span)[:span]
            hits[:, j] += np.bincount(lab, weights=ok[:, j], minlength=span)[:span]
    part = (span,) + values.shape[1:]
    return first, sums.reshape(part), hits.reshape(part)


def add_window_sums(into, part):
    """Add a block's :func:`block_window_sums` (None: nothing) to ``into`` = (sums, hits), in
    place; returns ``into``."""
    if part is not None:
        first, sums, hits = part
        into[0][first:first + len(sums)] += sums
        into[1][first:first + len(hits)] += hits
    return into


def window_average(values, labels, count=None):
    """Mean of ``values`` over the samples of each configuration (non-finite rows ignored).

    Parameters
    ----------
    values : ndarray, shape (n, ...)
    labels : ndarray (n,) int
        Configuration of each sample (-1: none), from :func:`configuration_labels`.
    count : int, optional
        Number of configurations (default ``labels.max() + 1``).

    Returns
    -------
    ndarray, shape (K, ...): NaN for a configuration without finite samples.
    """
    labels = np.asarray(labels)
    count = int(labels.max()) + 1 if count is None else int(count)
    values = np.asarray(values, dtype=float)
    if count <= 0:
        return np.empty((0,) + values.shape[1:])
    sums, hits = window_sums(values, labels, count)
    out = np.full(sums.shape, np.nan)
    np.divide(sums, hits, out=out, where=hits > 0)
    return out


class ConfigurationErrors(NamedTuple):
    """Per-configuration errors of window-averaged estimates (Sorensen & Killpack Figs. 6-8).

    marker_errors : ndarray (K, M), metres   error of each marker's window-averaged estimate
    mean, median : ndarray (K,), metres      over the markers of each configuration
    samples : ndarray (K,) int               samples in each window
    """

    marker_errors: np.ndarray
    mean: np.ndarray
    median: np.ndarray
    samples: np.ndarray


def per_configuration_errors(marker_errors) -> ConfigurationErrors:
    """Mean and median over the markers of each configuration's errors, (K, M) -> (K,) each.

    Non-finite errors are left out; a configuration without any gives NaN. ``samples`` is not
    known here and is returned as zeros.
    """
    errors = np.asarray(marker_errors, dtype=float)
    count = errors.shape[0]
    finite = np.isfinite(errors)
    n_ok = finite.sum(axis=1)
    mean = np.full(count, np.nan)
    np.divide(np.where(finite, errors, 0.0).sum(axis=1), n_ok, out=mean, where=n_ok > 0)
    median = np.full(count, np.nan)
    rows = n_ok > 0
    if rows.any():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            median[rows] = np.nanmedian(errors[rows], axis=1)
    return ConfigurationErrors(errors, mean, median, np.zeros(count, np.int64))


def per_configuration(estimated, truth, labels, count=None) -> ConfigurationErrors:
    """Errors of the window-averaged estimates of each configuration.

    Parameters
    ----------
    estimated, truth : ndarray, shape (n, M, D), metres
        Estimated and true points of every sample.
    labels : ndarray (n,) int
        Configuration of each sample (-1: none).
    count : int, optional
        Number of configurations.

    Returns
    -------
    ConfigurationErrors
    """
    labels = np.asarray(labels)
    count = int(labels.max()) + 1 if count is None else int(count)
    est = window_average(estimated, labels, count)
    tru = window_average(truth, labels, count)
    summary = per_configuration_errors(point_errors(est, tru))
    samples = np.bincount(labels[labels >= 0], minlength=count)[:count]
    return summary._replace(samples=samples)


def curve_distances(points, curve):
    """Shortest distance from each point to a curve given as a polyline.

    Parameters
    ----------
    points : ndarray, shape (..., M, D), metres
        Points (markers), D = 2 or 3.
    curve : ndarray, shape (..., C, D), metres
        C >= 2 vertices along the curve, in order (e.g. a centre line from the base to the tip);
        the leading shapes broadcast with ``points``'.

    Returns
    -------
    ndarray, shape (..., M), metres
        Distance to the nearest point of any segment (ends included). NaN for a point that is
        not finite or a curve without a finite segment; segments with a non-finite vertex are
        skipped. A polyline through a circular arc of radius R with vertices every angle d
        lies within ``R (1 - cos(d / 2))`` of the arc: sample the curve densely enough.
    """
    points = np.asarray(points, dtype=float)
    curve = np.asarray(curve, dtype=float)
    if points.ndim < 2 or curve.ndim < 2 or curve.shape[-2] < 2 \
            or points.shape[-1] != curve.shape[-1]:
        raise ValueError(f"points must be (..., M, D) and curve (..., C >= 2, D) with the same D; "
                         f"got {points.shape} and {curve.shape}")
    lead = np.broadcast_shapes(points.shape[:-2], curve.shape[:-2])
    points = np.broadcast_to(points, lead + points.shape[-2:]).reshape((-1,) + points.shape[-2:])
    curve = np.broadcast_to(curve, lead + curve.shape[-2:]).reshape((-1,) + curve.shape[-2:])
    start, seg = curve[:, :-1], np.diff(curve, axis=1)          # (S, C-1, D)
    seg2 = np.einsum("scd,scd->sc", seg, seg)                    # (S, C-1)
    bad = ~np.isfinite(seg2)
    out = np.empty(points.shape[:2])
    block = max(1, (1 << 20) // max(1, points.shape[1] * seg.shape[1]))
    for lo in range(0, len(points), block):                      # bounded temporaries
        hi = lo + block
        rel = points[lo:hi, :, None, :] - start[lo:hi, None, :, :]   # (b, M, C-1, D)
        with np.errstate(invalid="ignore", divide="ignore"):
            u = np.einsum("bmcd,bcd->bmc", rel, seg[lo:hi]) / seg2[lo:hi, None, :]
        u = np.clip(np.where(np.isfinite(u), u, 0.0), 0.0, 1.0)    # zero-length: the vertex
        diff = rel - u[..., None] * seg[lo:hi, None, :, :]
        d2 = np.einsum("bmcd,bmcd->bmc", diff, diff)
        d2 = np.where(bad[lo:hi, None, :], np.inf, d2)
        d2 = np.where(np.isnan(d2), np.inf, d2)
        best = d2.min(axis=-1)
        out[lo:hi] = np.sqrt(np.where(np.isfinite(best), best, np.nan))
    out[~np.isfinite(points).all(axis=-1)] = np.nan
    return out.reshape(lead + out.shape[-1:])
