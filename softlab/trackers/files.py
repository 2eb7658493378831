"""Tracker recordings exported to files, attached to a session after the fact.

``softlab attach-truth SESSION FILE -o OUT`` reads a tracker export, finds the offset between
its clock and the session's, and writes OUT: a copy of SESSION whose ``truth`` group holds the
tracker's frames at their own times (``clock = "tracker"``), with the offset, its uncertainty
and how it was found. The inputs are never modified.

Files read:

* **C3D** (Vicon Nexus, Motive, Qualisys), with ezc3d: every labelled POINT; units from
  ``POINT:UNITS`` (mm, cm or m); frame times ``(first_frame + k) / POINT:RATE``.
* **CSV**: one header line, a time column (``time``, ``time_s`` or ``t``, seconds) and one
  column per coordinate, named ``BODY_AXIS`` (``tip_x``) or ``BODY.AXIS`` / ``BODY:AXIS``;
  positions in metres (``units="mm"`` for millimetres). Motive's and Nexus's multi-line CSV
  headers are not read: export C3D from them, or reduce the CSV to this form.

The rig's ``[[truth]]`` tables say which point (``body``) and coordinate (``axis``) feeds each
truth channel, as for a live tracker. Alignment: a given offset, a sync pair (a moment read in
both records: ``session_s = tracker_s``), or else the cross-correlation of a motion both see
(:func:`softlab.numerics.alignment.motion_lag`).
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softlab.errors import BadInput
from softlab.rigs import Rig
from softlab.trackers.base import truth_feeds

UNITS_M = {"m": 1.0, "mm": 1e-3, "cm": 1e-2}
TIME_COLUMNS = ("time", "time_s", "t")


@dataclass
class TrackerFile:
    path: Path
    kind: str                       # "c3d" or "csv"
    time: np.ndarray                # (n,) s, the tracker's own clock
    points: dict[str, np.ndarray]   # {body: (n, 3) m}
    rate_hz: float
    units: str


def read_tracker_file(path: str | os.PathLike, units: str | None = None) -> TrackerFile:
    """A C3D or CSV tracker export (by its suffix), positions in metres; or BadInput."""
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"tracker file '{path}' does not exist")
    suffix = path.suffix.lower()
    if suffix == ".c3d":
        return _read_c3d(path)
    if suffix in (".csv", ".tsv", ".txt"):
        return _read_csv(path, units or "m")
    raise BadInput(f"tracker file '{path}': expected a .c3d or .csv export")


def _read_c3d(path: Path) -> TrackerFile:
    try:
        import ezc3d
    except ImportError:  # pragma: no cover - a dependency of softlab
        raise BadInput("reading C3D needs the 'ezc3d' package: pip install ezc3d") from None
    try:
        c = ezc3d.c3d(str(path))
    except Exception as exc:  # noqa: BLE001 - ezc3d raises bare RuntimeErrors
        raise BadInput(f"'{path}' is not a readable C3D file: {exc}") from None
    point = c["parameters"]["POINT"]
    labels = [str(s).strip() for s in point["LABELS"]["value"]]
    unit = str(point["UNITS"]["value"][0]).strip().lower() if "UNITS" in point else "mm"
    if unit not in UNITS_M:
        raise BadInput(f"'{path}': POINT:UNITS is '{unit}' (expected mm, cm or m)")
    rate = float(point["RATE"]["value"][0])
    if not rate > 0:
        raise BadInput(f"'{path}': POINT:RATE is {rate:g} Hz")
    data = np.asarray(c["data"]["points"], float)  # (4, labels, frames): x, y, z, 1
    first = int(c["header"]["points"]["first_frame"])
    n = data.shape[2]
    time = (first + np.arange(n)) / rate
    xyz = data[:3] * UNITS_M[unit]
    points = {lab: xyz[:, i, :].T.copy() for i, lab in enumerate(labels)}
    return TrackerFile(path, "c3d", time, points, rate, unit)


def _read_csv(path: Path, units: str) -> TrackerFile:
    if units not in UNITS_M:
        raise BadInput(f"--units '{units}': expected m, cm or mm")
    with path.open(newline="", encoding="utf-8") as fh:
        sample = fh.read(4096)
        fh.seek(0)
        dialect = csv.Sniffer().sniff(sample, delimiters=",;\t") if sample else csv.excel
        rows = list(csv.reader(fh, dialect))
    if len(rows) < 3:
        raise BadInput(f"'{path}' has fewer than two rows of frames")
    header = [h.strip() for h in rows[0]]
    time_col = next((i for i, h in enumerate(header) if h.lower() in TIME_COLUMNS), None)
    if time_col is None:
        raise BadInput(f"'{path}': no time column (name one of {', '.join(TIME_COLUMNS)}, "
                       "in seconds)")
    try:
        table = np.array([[float(v) if v.strip() else math.nan for v in r] for r in rows[1:]
                          if r], dtype=float)
    except ValueError as exc:
        raise BadInput(f"'{path}': a value is not a number ({exc})") from None
    if table.shape[1] != len(header):
        raise BadInput(f"'{path}': rows have {table.shape[1]} values, the header "
                       f"{len(header)} names")
    coords: dict[str, dict[str, np.ndarray]] = {}
    for i, h in enumerate(header):
        for sep in ("_", ".", ":"):
            body, s, axis = h.rpartition(sep)
            if s and body and axis.lower() in ("x", "y", "z"):
                coords.setdefault(body, {})[axis.lower()] = table[:, i] * UNITS_M[units]
                break
    points = {b: np.column_stack([c.get(a, np.full(len(table), math.nan)) for a in "xyz"])
              for b, c in coords.items()}
    time = table[:, time_col]
    if not np.all(np.diff(time) > 0):
        raise BadInput(f"'{path}': the time column does not increase")
    rate = float(1.0 / np.median(np.diff(time)))
    return TrackerFile(path, "csv", time, points, rate, units)


def truth_feeds_names(rig: Rig) -> list[str]:
    return [name for name, _, _ in truth_feeds(rig)]


def truth_columns(tf: TrackerFile, rig: Rig) -> dict[str, np.ndarray]:
    """{truth channel: (n,) values} of the rig's tracker-fed truth channels from the file."""
    out = {}
    axes = {"x": 0, "y": 1, "z": 2}
    for name, body, axis in truth_feeds(rig):
        if axis not in axes:
            raise BadInput(f"truth channel '{name}' takes '{axis}' of '{body}': a tracker file "
                           "gives point positions (x, y, z) only")
        if body not in tf.points:
            raise BadInput(f"'{tf.path}' has no point '{body}' (truth channel '{name}'; it "
                           f"has: {', '.join(sorted(tf.points)) or 'none'})")
        out[name] = tf.points[body][:, axes[axis]]
    return out


def attach_truth(session: str | os.PathLike, tracker_file: str | os.PathLike,
                 output: str | os.PathLike, *, force: bool = False, units: str | None = None,
                 offset_s: float | None = None, sync: tuple[float, float] | None = None,
                 max_lag_s: float = 30.0) -> dict:
    """Write OUTPUT = SESSION + the tracker file's frames as its ``truth`` (see the module
    docstring); returns what was found (offset, uncertainty, method, frames)."""
    from softlab.numerics.alignment import motion_lag
    from softlab.store import SessionReader, copy_with_truth

    tf = read_tracker_file(tracker_file, units)
    columns = None
    with SessionReader(session) as reader:
        rig = reader.rig()
        samples = reader.stream("samples")
        sensors = [c.name for c in rig.channels if c.name in samples]
        common = []
        if reader.has_stream("truth"):  # a tracked point the session has too: the same motion
            have = reader.truth_on_samples()
            common = [n for n in truth_feeds_names(rig) if n in have and
                      np.isfinite(have[n]).mean() > 0.5]
            if common:
                samples = {**samples, **{n: have[n] for n in common}}
    columns = truth_columns(tf, rig)
    if len(samples["t"]) < 3:
        raise BadInput(f"'{session}' has too few samples to align a tracker to")
    if offset_s is not None:
        method, lag, err, peak = "given offset", float(offset_s), 0.0, math.nan
    elif sync is not None:
        method, lag, err, peak = "sync pair", float(sync[0] - sync[1]), 0.5 / tf.rate_hz, \
            math.nan
    else:
        n = min(len(v) for v in samples.values())
        board = np.column_stack([samples[c][:n] for c in (common or sensors)])
        pts = (np.column_stack([columns[c] for c in common]) if common else
               np.column_stack([tf.points[b] for b in dict.fromkeys(
                   body for _, body, _ in truth_feeds(rig))]))
        found = motion_lag(samples["t"][:n], board, tf.time, pts, max_lag_s=max_lag_s)
        if not np.isfinite(found.lag_s) or found.peak < 0.3:
            raise BadInput(f"no motion both '{session}' and '{tracker_file}' see (correlation "
                           f"{found.peak:.2f}): give --offset or --sync")
        method = ("cross-correlation of the tracked points the session has too ("
                  + ", ".join(common) + ")" if common else
                  "cross-correlation of the board's channels with the tracked motion")
        lag, err, peak = found.lag_s, found.uncertainty_s, found.peak
    info = {"clock": "tracker", "tracker_url": f"file://{Path(tracker_file).resolve()}",
            "tracker_kind": tf.kind, "rate_hz": tf.rate_hz, "clock_offset_s": lag,
            "t_offset_s": lag, "offset_uncertainty_s": err, "alignment": method,
            "correlation_peak": peak, "units_in_file": tf.units, "frames": len(tf.time),
            "feeds": {name: f"{body}.{axis}" for name, body, axis in truth_feeds(rig)},
            "description": "a tracker file's frames at their own times, attached after the "
                           "recording (softlab attach-truth)"}
    frame = np.arange(len(tf.time), dtype=np.int64)
    copy_with_truth(session, output, tf.time + lag, frame, tf.time,
                    {k: columns[k] for k in columns},
                    {k: rig.channel(k).unit for k in columns}, info, force=force,
                    inputs=[tracker_file])
    return {"offset_s": lag, "uncertainty_s": err, "method": method, "peak": peak,
            "frames": len(tf.time), "rate_hz": tf.rate_hz, "channels": list(columns)}
