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

The raw ``wire`` bytes and the non-stream groups (``estimates/…``, ``calibration/…``) are not
exported. Every output is written beside its target and renamed when complete
(:func:`softlab.store.atomic_output`); the input is never an output.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from softlab.errors import BadInput, SessionFileError
from softlab.store import SessionReader, atomic_output, check_output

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


def export_csv(path: str | os.PathLike, folder: str | os.PathLike, *,
               force: bool = False) -> list[Path]:
    """Write every stream group of session ``path`` and its events as CSV files in ``folder``.

    The folder is created if missing (its parent must exist). Refuses (before writing anything)
    a file that exists unless ``force``. Returns the files written.
    """
    path, folder = Path(path), Path(folder)
    if folder.exists() and not folder.is_dir():
        raise BadInput(f"'{folder}' is a file: CSV export writes a folder (one file per group)")
    with SessionReader(path) as reader:
        groups = reader.stream_groups()
        if not groups:
            raise BadInput(f"'{path}' has no stream groups to export")
        if not folder.exists():
            if not folder.parent.exists():
                raise BadInput(f"the folder '{folder.parent}' does not exist")
            folder.mkdir()
        targets = [folder / name for name in csv_names(groups)] + [folder / "events.csv"]
        for target in targets:
            check_output(target, force)
        written = []
        for group, target in zip(groups, targets, strict=False):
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
        events = _events(reader)
    target = targets[-1]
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
    with SessionReader(path) as reader:
        groups = reader.stream_groups()
        if not groups:
            raise BadInput(f"'{path}' has no stream groups to export")
        taken: set[str] = {"session", "events"}
        variables: dict[str, Any] = {"session": _mat_struct(reader.attrs("/"))}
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
        events = _events(reader)
        try:
            ev_attrs = reader.attrs("events")
        except SessionFileError:
            ev_attrs = {}
    variables["events"] = {"data": events, "units": dict(EVENT_UNITS),
                           "attributes": _mat_struct(ev_attrs)}
    return variables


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


__all__ = ["FORMATS", "csv_header", "csv_name", "csv_names", "default_output", "export",
           "export_csv", "export_mat", "mat_contents", "matlab_name"]
