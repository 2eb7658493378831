"""The calibration file format (HDF5, through the store): a standalone ``cal.h5``, or the
``calibration`` group of a session file, and the ``calibrated`` stream group of lengths that
``record --calibration`` adds to a session. The fits themselves are
:mod:`softlab.numerics.calibration`."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from softlab.errors import BadInput, SessionFileError
from softlab.numerics.calibration import FORMAT, FORMAT_VERSION, Calibration, CalibrationError
from softlab.store import (
    STREAM_INDEX,
    SessionReader,
    atomic_output,
    create_h5,
    open_h5,
    open_h5_update,
)


def write_group(cal: Calibration, parent, name: str = "calibration"):
    """Write this calibration as group ``name`` of an open HDF5 file or group (opened by
    :mod:`softlab.store`).

    The group's ``spec`` attribute (JSON) is what :func:`load_calibration` reads; the
    provenance is repeated as plain attributes, every sensor gets a subgroup with its
    numbers as attributes, and ``points/`` holds the calibration points (SI, ``units``).
    """
    if name in parent:
        del parent[name]
    g = parent.create_group(name)
    spec = cal.to_dict()
    a = g.attrs
    a["format"] = FORMAT
    a["format_version"] = FORMAT_VERSION
    a["spec"] = json.dumps(spec, default=_json_default)
    a["kind"] = cal.kind
    a["rig"] = cal.rig
    a["sensors"] = json.dumps(cal.sensor_names)
    a["protocol"] = cal.protocol
    a["protocol_params"] = json.dumps(cal.params, default=_json_default)
    a["created_utc"] = cal.created_utc
    a["softlab_version"] = cal.softlab_version
    a["quality"] = json.dumps({s.sensor: s.quality for s in cal.sensors},
                              default=_json_default)
    a["range"] = json.dumps({s.sensor: s.range for s in cal.sensors}, default=_json_default)
    for s in cal.sensors:
        sg = g.create_group(s.sensor)
        sg.attrs["kind"] = s.kind
        sg.attrs["reference"] = s.reference or ""
        sg.attrs["coefficients_highest_first"] = json.dumps(s.coefficients())
        for key, value in s.quality.items():
            if isinstance(value, int | float):
                sg.attrs[key] = value
        for key in ("r0_ohm", "rest_length_m", "partner"):
            value = getattr(s, key)
            if value is not None:
                sg.attrs[key] = value
    if cal.points:
        pg = g.create_group("points")
        for sensor, cols in cal.points.items():
            sg = pg.create_group(sensor)
            for col, values in cols.items():
                values = np.asarray(values)
                ds = sg.create_dataset(col, data=values)
                ds.attrs["units"] = _POINT_UNITS.get(col, "1")
    return g

def save_calibration(cal: Calibration, path: str | os.PathLike, force: bool = False) -> Path:
    """Write a standalone calibration file (root attribute ``format = softlab-calibration``),
    beside the target first and renamed into place when complete (store.atomic_output)."""
    path = Path(path)
    try:
        with atomic_output(path, force=force) as tmp, create_h5(tmp) as f:
            f.attrs["format"] = FORMAT
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["created_utc"] = cal.created_utc
            f.attrs["softlab_version"] = cal.softlab_version
            f.attrs["rig_name"] = cal.rig
            write_group(cal, f)
    except OSError as exc:
        raise BadInput(f"cannot write '{path}': {exc}") from None
    cal.path = path
    return path


_POINT_UNITS = {"resistance_ohm": "ohm", "length_m": "m", "cycle": "1", "used": "1",
                "x_ratio": "1", "strain": "1", "direction": "1", "t": "s"}


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


def load_calibration(path: str | os.PathLike) -> Calibration:
    """Read a calibration from a standalone ``cal.h5`` or a session file with a calibration group.

    Raises :class:`CalibrationError` (exit code 2) naming the file when it is missing, not HDF5,
    holds no calibration or a malformed one.
    """

    path = Path(path)
    try:
        f = open_h5(path)
    except SessionFileError as exc:
        raise CalibrationError(str(exc)) from None
    with f:
        g = f.get("calibration")
        if g is None or "spec" not in g.attrs:
            raise CalibrationError(f"'{path}' holds no calibration (no 'calibration' group): "
                                   "make one with softlab calibrate")
        raw = g.attrs["spec"]
        if isinstance(raw, bytes):
            raw = raw.decode()
        try:
            spec = json.loads(raw)
            version = int(spec.get("format_version", 0))
            if version > FORMAT_VERSION:
                raise CalibrationError(f"'{path}' has calibration format version {version}; "
                                       f"this softlab reads up to {FORMAT_VERSION}")
            cal = Calibration.from_dict(spec)
        except CalibrationError:
            raise
        except (ValueError, KeyError, TypeError) as exc:
            raise CalibrationError(f"'{path}': malformed calibration ({exc})") from None
        points: dict[str, dict[str, np.ndarray]] = {}
        if "points" in g:
            for sensor, sg in g["points"].items():
                points[sensor] = {col: ds[()] for col, ds in sg.items()}
        cal.points = points
    cal.path = path
    return cal


CALIBRATED_GROUP = "calibrated"


def add_calibrated_lengths(path: str | os.PathLike, cal: Calibration) -> int:
    """Append the calibrated lengths of a closed session as a ``calibrated`` stream group.

    The group has the ``samples`` index columns (``t``, ``seq``, ``board_time``,
    ``host_time``) and, per sensor, ``<sensor>_length`` (m) and ``<sensor>_in_range`` (1 or 0);
    the calibration itself goes into the session's ``calibration`` group. Returns the rows
    written. Raises BadInput if the calibration does not fit the session's rig.
    """

    with SessionReader(path) as reader:
        cal.check_rig(reader.rig())
        samples = reader.stream("samples")
    res = cal.apply(samples)
    n = len(samples["t"])
    with open_h5_update(path) as f:
        if CALIBRATED_GROUP in f:
            del f[CALIBRATED_GROUP]
        g = f.create_group(CALIBRATED_GROUP)
        g.attrs["kind"] = "stream"
        g.attrs["description"] = f"lengths from the {cal.describe()}"
        names = []
        for col in STREAM_INDEX:
            ds = g.create_dataset(col, data=samples[col], maxshape=(None,),
                                  chunks=(max(1, min(n, 4096)),))
            ds.attrs["units"] = STREAM_INDEX[col][0]
        for s in cal.sensors:
            for suffix, data, unit, kind, text in (
                    ("_length", res.lengths[s.sensor], "m", "length",
                     f"calibrated length of {s.sensor}"),
                    ("_in_range", res.in_range[s.sensor].astype("f8"), "1", "other",
                     f"1 where {s.sensor}'s reading lies in its calibrated range")):
                name = s.sensor + suffix
                ds = g.create_dataset(name, data=data, maxshape=(None,),
                                      chunks=(max(1, min(n, 4096)),))
                ds.attrs["units"] = unit
                ds.attrs["kind"] = kind
                ds.attrs["description"] = text
                names.append(name)
        g.attrs["channels"] = json.dumps(names)
        write_group(cal, f)
    return n


__all__ = ["CALIBRATED_GROUP", "add_calibrated_lengths", "load_calibration", "save_calibration",
           "write_group"]
