"""Export a session file to CSV or MATLAB, for analysis without softlab (``softlab export``).

* **CSV**: one file per stream group (``samples.csv``, ``truth.csv``, ``move.csv``, ...; a
  nested group ``a/b`` becomes ``a__b.csv``; a name another group took already gets ``~2``:
  :func:`csv_names`) and ``events.csv``, in a folder. The header row names
  every column with its unit in brackets (``t [s]``, ``stretch1 [ohm]``); values are SI, written
  as the shortest text that reads back to the same float64 (``repr``), ``nan`` where unknown.
  ``pandas.read_csv(path)`` or MATLAB's ``readtable`` read them with no options.
* **MATLAB** (``.mat``, version 5, via ``scipy.io.savemat``): one struct per stream group, named
  after it (``samples``, ``truth``, ``a_b`` for ``a/b``), with fields ``data`` (one column
  vector per column), ``units`` (one string per column), ``columns`` (each column's HDF5
  attributes: ``name`` as stored, ``units``, ``kind``, ``description``) and ``attributes`` (the
  group's HDF5 attributes); ``events`` likewise (``data.t``, ``data.kind``, ``data.detail`` as
  cell arrays of strings), and ``session``: the file's root attributes. MATLAB names allow
  ``[A-Za-z0-9_]``, start with a letter and have at most 63 characters: other names are
  rewritten (``columns.<field>.name`` keeps the stored one).

* **Other groups** (``estimates/<model>``, ``estimates/<model>/params``, ``calibration/points/
  <sensor>``, …): every group holding datasets of one row count is a table too, written the same
  way (``estimates__cc.csv``; the struct ``estimates_cc``); an ``(n, k)`` dataset gives ``k``
  columns (``tip_x``, ``tip_y``, ``tip_z``; ``points_<point>_<axis>`` by the group's
  ``point_names``), and a table with a session's row count starts with its ``t [s]``. A
  calibration file (``softlab calibrate -o``) exports the same way (no events, ``file``: its root
  attributes). Group attributes go into the MATLAB file only.

What is left out is said (:func:`left_out`): the raw ``wire`` bytes, and in CSV the attributes.
Every output is written beside its target and renamed when complete
(:func:`softlab.store.atomic_output`); the input is never an output.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from softlab.errors import BadInput, SessionFileError
from softlab.store import FORMAT, SessionReader, atomic_output, check_output, file_format, open_h5

FORMATS = ("csv", "mat")
CSV_BLOCK_ROWS = 1 << 15
MATLAB_NAME_MAX = 63


def default_output(path: str | os.PathLike, fmt: str) -> Path:
    """``run.h5`` -> ``run-csv/`` (a folder) or ``run.mat``, beside the input."""
    path = Path(path)
    return path.with_name(f"{path.stem}-csv") if fmt == "csv" else path.with_suffix(".mat")


def csv_name(group: str) -> str:
    """A stream group's CSV file name: ``samples.csv``; a nested ``a/b`` gives ``a__b.csv``."""
    return group.replace("/", "__") + ".csv"


#: Longest CSV file name written (bytes; file systems allow 255).
CSV_NAME_MAX = 200


def csv_names(groups: list[str]) -> list[str]:
    """One distinct file name per group, in order: :func:`csv_name`, except that a name taken
    already (``a/b`` and ``a__b`` both give ``a__b.csv``; ``events.csv`` is the events'; names
    differing only in case clash on some file systems) gets ``~2``, ``~3``, ... before
    ``.csv``, and a name longer than :data:`CSV_NAME_MAX` bytes is cut (then numbered the same
    way). No group is ever lost to another's file."""
    taken = {"events.csv"}
    out = []
    for group in groups:
        stem = csv_name(group)[:-4]
        while len(stem.encode("utf-8")) > CSV_NAME_MAX - 12:
            stem = stem[:-1]
        name, k = f"{stem}.csv", 2
        while name.lower() in taken:
            name, k = f"{stem}~{k}.csv", k + 1
        taken.add(name.lower())
        out.append(name)
    return out


def csv_header(names, units) -> str:
    """``t [s],seq [1],...``: each column with its unit in brackets (no unit: the bare name)."""
    cells = [f"{n} [{units[n]}]" if units.get(n) else n for n in names]
    return ",".join(_csv_cell(c) for c in cells)


def _csv_cell(text: str) -> str:
    if any(ch in text for ch in ',"\n\r'):
        return '"' + text.replace('"', '""') + '"'
    return text


def _format_rows(columns: list[np.ndarray]) -> str:
    """Rows of equal-length columns as CSV text: integers as integers, floats by ``repr``."""
    cells = []
    for col in columns:
        if col.dtype.kind in "iub":
            cells.append(col.astype(np.int64).tolist())
        else:
            cells.append([repr(v) for v in col.astype(np.float64).tolist()])
    fmt = ",".join(["%s"] * len(columns)) + "\n"
    return "".join(fmt % row for row in zip(*cells, strict=True))


def matlab_name(name: str, taken: set[str]) -> str:
    """A valid, unused MATLAB identifier for ``name`` (added to ``taken``)."""
    base = re.sub(r"\W", "_", name, flags=re.ASCII) or "x"
    if not base[0].isalpha():
        base = "x" + base
    base = base[:MATLAB_NAME_MAX]
    out, k = base, 1
    while out in taken:
        suffix = f"_{k}"
        out, k = base[:MATLAB_NAME_MAX - len(suffix)] + suffix, k + 1
    taken.add(out)
    return out


def _mat_value(value: Any) -> Any:
    """An attribute value savemat can store (lists of strings become cell arrays)."""
    if isinstance(value, list | tuple):
        if all(isinstance(v, str) for v in value):
            return np.array(value, dtype=object)
        return np.asarray(value)
    return value


def _mat_struct(mapping: dict[str, Any]) -> dict[str, Any]:
    taken: set[str] = set()
    return {matlab_name(k, taken): _mat_value(v) for k, v in mapping.items()}


def _events(reader: SessionReader) -> dict[str, np.ndarray]:
    events = reader.events()
    return {"t": np.array([e[0] for e in events], dtype=float),
            "kind": np.array([e[1] for e in events], dtype=object),
            "detail": np.array([json.dumps(e[2]) for e in events], dtype=object)}


EVENT_UNITS = {"t": "s", "kind": "", "detail": ""}
#: Groups no export writes, and why (``softlab export`` prints it).
NOT_EXPORTED = {"wire": "the raw wire bytes (replay://FILE?level=wire plays them back)"}
AXES = "xyz"


def _attr_text(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _column_names(name: str, shape: tuple[int, ...], point_names: list[str]) -> list[str]:
    """The CSV columns of one dataset of ``shape`` (rows first): ``tip`` (n, 3) gives
    ``tip_x, tip_y, tip_z``; ``points`` (n, M, 3) ``points_<point>_<axis>``."""
    if len(shape) == 1:
        return [name]
    inner = shape[1:]
    if len(inner) == 1 and inner[0] == 3:
        return [f"{name}_{a}" for a in AXES]
    if len(inner) == 2 and inner[1] == 3 and len(point_names) == inner[0]:
        return [f"{name}_{p}_{a}" for p in point_names for a in AXES]
    return [f"{name}_{'_'.join(map(str, idx))}" for idx in np.ndindex(*inner)]


def other_tables(f, streams: list[str], rows_t: np.ndarray | None = None
                 ) -> tuple[list[tuple[str, dict[str, np.ndarray], dict[str, str]]], list[str]]:
    """Every group of the open HDF5 file ``f`` that holds datasets and is not a stream group,
    ``events`` or ``wire``: (path, {column: 1-D array}, {column: unit}) each, in file order, and
    the lines saying what was left out (datasets whose row count differs from the group's).
    ``rows_t``: the session's sample times, prepended as ``t`` to a table of that length."""
    skip = {*streams, "events", *NOT_EXPORTED}
    groups: list[str] = []

    def visit(name: str, obj: Any) -> None:
        top = name.split("/")
        if any(name == s or name.startswith(s + "/") for s in skip) or top[0] in skip:
            return
        if not hasattr(obj, "shape"):
            groups.append(name)

    f.visititems(visit)
    tables, left = [], []
    for path in groups:
        g = f[path]
        data = {k: g[k] for k in g if hasattr(g[k], "shape") and g[k].shape != ()}
        if not data:
            continue
        lengths = [d.shape[0] for d in data.values()]
        n = max(set(lengths), key=lengths.count)
        raw = g.attrs.get("point_names", "[]")
        try:
            points = list(json.loads(_attr_text(raw)))
        except ValueError:
            points = []
        columns: dict[str, np.ndarray] = {}
        units: dict[str, str] = {}
        if rows_t is not None and len(rows_t) == n and "t" not in data:
            columns["t"], units["t"] = np.asarray(rows_t), "s"
        for name, d in data.items():
            if d.shape[0] != n:
                left.append(f"{path}/{name} (its {d.shape[0]} rows are not the group's {n})")
                continue
            if d.dtype.kind not in "iubf":
                left.append(f"{path}/{name} (not numbers)")
                continue
            values = d[()].reshape(n, -1)
            for k, col in enumerate(_column_names(name, d.shape, points)):
                columns[col] = values[:, k]
                units[col] = _attr_text(d.attrs.get("units", ""))
        tables.append((path, columns, units))
    return tables, left


@contextlib.contextmanager
def _source(path: Path):
    """(a SessionReader or None, the open HDF5 file) for a session or another softlab file."""
    kind = file_format(path)
    if kind == FORMAT or kind is None or not kind.startswith("softlab-"):
        with SessionReader(path) as reader:  # a session, or the one-line error saying why not
            yield reader, reader.file
        return
    with open_h5(path) as f:
        yield None, f


def _samples_t(reader: SessionReader | None) -> np.ndarray | None:
    if reader is None or not reader.has_stream("samples"):
        return None
    return reader.stream("samples", ["t"])["t"]


def left_out(path: str | os.PathLike, fmt: str) -> list[str]:
    """What an export of ``path`` in ``fmt`` does not write, one line each (empty: nothing)."""
    with _source(Path(path)) as (reader, f):
        lines = [f"{g}: {why}" for g, why in NOT_EXPORTED.items() if g in f]
        _, skipped = other_tables(f, reader.stream_groups() if reader else [])
        lines += skipped
        if fmt == "csv":
            lines.append("the HDF5 attributes (the rig, protocol parameters, metrics, fits): "
                         "--format mat keeps them")
    return lines


def export_csv(path: str | os.PathLike, folder: str | os.PathLike, *,
               force: bool = False) -> list[Path]:
    """Write every stream group of session ``path`` and its events as CSV files in ``folder``.

    The folder is created if missing (its parent must exist). Refuses (before writing anything)
    a file that exists unless ``force``. Returns the files written.
    """
    path, folder = Path(path), Path(folder)
    if folder.exists() and not folder.is_dir():
        raise BadInput(f"'{folder}' is a file: CSV export writes a folder (one file per group)")
    with _source(path) as (reader, f):
        groups = reader.stream_groups() if reader is not None else []
        tables, _ = other_tables(f, groups, _samples_t(reader))
        if not groups and not tables:
            raise BadInput(f"'{path}' has no stream groups or tables to export as CSV"
                           + ("" if reader is not None else " (--format mat writes its "
                              "attributes)"))
        if not folder.exists():
            if not folder.parent.exists():
                raise BadInput(f"the folder '{folder.parent}' does not exist")
            folder.mkdir()
        names = csv_names([*groups, *(t[0] for t in tables)])  # distinct: none lost
        targets = [folder / name for name in names[:len(groups)]]
        table_targets = [folder / name for name in names[len(groups):]]
        events_target = folder / "events.csv" if reader is not None else None
        for target in [*targets, *table_targets, *([events_target] if events_target else [])]:
            check_output(target, force)
        written = []
        for group, target in zip(groups, targets, strict=True):
            units = reader.units(group)
            names = list(units)
            n = reader.stream_length(group)
            with atomic_output(target, force=force, inputs=[path]) as tmp:
                with open(tmp, "w", newline="") as fh:
                    fh.write(csv_header(names, units) + "\n")
                    for lo in range(0, n, CSV_BLOCK_ROWS):
                        block = reader.stream(group, names, lo, lo + CSV_BLOCK_ROWS)
                        fh.write(_format_rows([block[c] for c in names]))
            written.append(target)
        for (_, columns, units), target in zip(tables, table_targets, strict=True):
            names = list(columns)
            n = len(columns[names[0]]) if names else 0
            with atomic_output(target, force=force, inputs=[path]) as tmp:
                with open(tmp, "w", newline="") as fh:
                    fh.write(csv_header(names, units) + "\n")
                    for lo in range(0, n, CSV_BLOCK_ROWS):
                        fh.write(_format_rows([columns[c][lo:lo + CSV_BLOCK_ROWS]
                                               for c in names]))
            written.append(target)
        events = _events(reader) if reader is not None else None
    if events is None:
        return written
    target = events_target
    with atomic_output(target, force=force, inputs=[path]) as tmp:
        with open(tmp, "w", newline="") as fh:
            fh.write(csv_header(list(events), EVENT_UNITS) + "\n")
            for t, kind, detail in zip(events["t"].tolist(), events["kind"], events["detail"],
                                       strict=True):
                fh.write(f"{t!r},{_csv_cell(kind)},{_csv_cell(detail)}\n")
    written.append(target)
    return written


def mat_contents(path: str | os.PathLike) -> dict[str, Any]:
    """The variables ``export_mat`` writes: {matlab name: struct as a dict}."""
    with _source(Path(path)) as (reader, f):
        groups = reader.stream_groups() if reader is not None else []
        tables, _ = other_tables(f, groups, _samples_t(reader))
        if reader is not None and not groups and not tables:
            raise BadInput(f"'{path}' has no stream groups to export")
        root = "session" if reader is not None else "file"
        taken: set[str] = {root, "events"}
        variables: dict[str, Any] = {root: _mat_struct(_attrs(f, "/"))}
        for group in groups:
            data = reader.stream(group)
            units = reader.units(group)
            fields: set[str] = set()
            names = {c: matlab_name(c, fields) for c in data}
            variables[matlab_name(group, taken)] = {
                "data": {names[c]: v for c, v in data.items()},
                "units": {names[c]: units.get(c, "") for c in data},
                "columns": {names[c]: _mat_struct({"name": c, **reader.attrs(f"{group}/{c}")})
                            for c in data},
                "attributes": _mat_struct({"path": group, **reader.attrs(group)}),
            }
        for group, columns, units in tables:
            fields = set()
            names = {c: matlab_name(c, fields) for c in columns}
            variables[matlab_name(group, taken)] = {
                "data": {names[c]: v for c, v in columns.items()},
                "units": {names[c]: units.get(c, "") for c in columns},
                "attributes": _mat_struct({"path": group, **_attrs(f, group)}),
            }
        # Groups of attributes only (a calibration's fits per sensor): their attributes.
        for group in _attribute_groups(f, {*groups, *(t[0] for t in tables)}):
            variables[matlab_name(group, taken)] = {
                "attributes": _mat_struct({"path": group, **_attrs(f, group)})}
        if reader is None:
            return variables
        events = _events(reader)
        try:
            ev_attrs = reader.attrs("events")
        except SessionFileError:
            ev_attrs = {}
    variables["events"] = {"data": events, "units": dict(EVENT_UNITS),
                           "attributes": _mat_struct(ev_attrs)}
    return variables


def _attrs(f, path: str) -> dict[str, Any]:
    """A group's attributes as Python values (str, int, float, list)."""
    from softlab.store import python_attrs

    return python_attrs(f[path])


def _attribute_groups(f, exported: set[str]) -> list[str]:
    """Groups with attributes that no table holds (not under a stream, events or wire)."""
    found: list[str] = []

    def visit(name: str, obj: Any) -> None:
        if hasattr(obj, "shape") or name in exported or not len(obj.attrs):
            return
        if any(name == e or name.startswith(e + "/") for e in exported):
            return
        if name.split("/")[0] in ("events", *NOT_EXPORTED):
            return
        found.append(name)

    f.visititems(visit)
    return found


def export_mat(path: str | os.PathLike, output: str | os.PathLike, *,
               force: bool = False) -> Path:
    """Write session ``path`` as one MATLAB file ``output`` (see the module's docstring)."""
    from scipy.io import savemat

    path, output = Path(path), Path(output)
    variables = mat_contents(path)
    with atomic_output(output, force=force, inputs=[path]) as tmp:
        with open(tmp, "wb") as fh:
            savemat(fh, variables, long_field_names=True, do_compression=True,
                    oned_as="column")
    return output


def export(path: str | os.PathLike, fmt: str, output: str | os.PathLike | None = None, *,
           force: bool = False) -> list[Path]:
    """``softlab export``: ``fmt`` is ``csv`` (a folder of files) or ``mat`` (one file)."""
    if fmt not in FORMATS:
        raise BadInput(f"--format must be one of {', '.join(FORMATS)}, got '{fmt}'")
    output = Path(output) if output is not None else default_output(path, fmt)
    if fmt == "csv":
        return export_csv(path, output, force=force)
    return [export_mat(path, output, force=force)]


__all__ = ["FORMATS", "NOT_EXPORTED", "csv_header", "csv_name", "csv_names", "default_output",
           "export", "export_csv", "export_mat", "left_out", "mat_contents", "matlab_name",
           "other_tables"]
