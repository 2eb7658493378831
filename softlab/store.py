"""The session file: one HDF5 file per run (``docs/format.md`` is the reference).

Writing is crash-safe by construction: every group, dataset and static attribute is created and
flushed before the first sample; samples are appended in batches to chunked, resizable,
uncompressed datasets; the file is flushed at least once a second and fsynced every few seconds
and on close. A process killed mid-run leaves a file that reads, missing at most the last second.
A clean close writes the stop record (``exit_status``, ``stop_reason``, ``samples``); a file
without one is an incomplete run — readable, flagged, never an error.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import platform
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

import softlab
from softlab.errors import OutputExists, SessionFileError

FORMAT = "softlab-session"
FORMAT_VERSION = 1
EXIT_STATUSES = ("ok", "interrupted", "failed")
#: Columns every stream group has besides its channels.
STREAM_INDEX = {
    "t": ("s", "time since the session started: the board's clock, aligned to the host's at "
               "the first batch"),
    "seq": ("1", "sequence number from the board (unwrapped); gaps are lost samples"),
    "board_time": ("s", "the board's clock (unwrapped)"),
    "host_time": ("s", "host clock when the sample arrived, since the session started"),
}
STREAM_CHUNK = 4096
BYTES_CHUNK = 1 << 16
WRITE_INTERVAL_S = 0.1   # buffered rows reach HDF5 at least this often (wall clock) ...
WRITE_ROWS = 16384       # ... or as soon as this many rows are waiting
FLUSH_INTERVAL_S = 0.5   # File.flush() at least this often: a crash loses at most ~0.6 s
FSYNC_INTERVAL_S = 5.0


def _utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _versions() -> dict[str, str]:
    return {
        "softlab": softlab.__version__, "python": platform.python_version(),
        "numpy": np.__version__, "h5py": h5py.__version__, "hdf5": h5py.version.hdf5_version,
    }


@dataclass(frozen=True)
class ColumnSpec:
    """One channel column of a stream group."""

    name: str
    unit: str
    kind: str = ""
    description: str = ""
    dtype: str = "f8"


def check_output(path: str | os.PathLike, force: bool) -> Path:
    """Refuse to overwrite ``path`` unless ``force``; returns it as a Path."""
    path = Path(path)
    if path.exists() and not force:
        raise OutputExists(f"'{path}' already exists: choose another name or pass --force "
                           "to overwrite it")
    if path.is_dir():
        raise OutputExists(f"'{path}' is a directory")
    if not path.parent.exists():
        raise SessionFileError(f"the folder '{path.parent}' does not exist")
    return path


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether two paths name the same existing file (by device and inode, not by name)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, *, force: bool = False,
                  inputs: Iterable[str | os.PathLike] = ()):
    """Write a whole output file beside its target, then rename it into place.

    Yields the temporary path to write (in the target's folder, so the rename is atomic). The
    target is replaced only when the block ends without an exception; otherwise the temporary
    file is removed and the target (if any) is untouched. An output that is one of ``inputs``
    (the same file by inode) is refused even with ``force``.
    """
    target = check_output(path, force)
    for source in inputs:
        if same_file(target, source):
            raise OutputExists(f"'{target}' is also an input of this command: choose another "
                               "output name")
    tmp = target.with_name(f".{target.name}.{os.getpid()}.part")
    try:
        yield tmp
        if tmp.exists():
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            os.replace(tmp, target)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


class SessionWriter:
    """Creates a session file and appends to it. Use as a context manager or call close()."""

    def __init__(self, path: str | os.PathLike, *, rig_text: str, rig_name: str,
                 device_url: str, device_info: dict[str, Any], protocol: str,
                 params: dict[str, Any], streams: dict[str, list[ColumnSpec]],
                 force: bool = False, wire: bool = True, calibration: str = "",
                 chunk_rows: int = STREAM_CHUNK):
        self.path = check_output(path, force)
        self.chunk_rows = chunk_rows
        try:
            # The default (earliest) file format on purpose: with libver="latest" the superblock
            # carries consistency flags, and a file whose writer crashed then refuses plain
            # opens (h5py, pandas, HDFView) until `h5clear`. This one opens anywhere.
            self.file = h5py.File(self.path, "w" if force else "w-")
        except OSError as exc:
            raise SessionFileError(f"cannot create '{self.path}': {exc}") from None
        f = self.file
        a = f.attrs
        a["format"] = FORMAT
        a["format_version"] = FORMAT_VERSION
        a["created_utc"] = _utc_now()
        a["softlab_version"] = softlab.__version__
        a["versions"] = json.dumps(_versions())
        a["rig"] = rig_text
        a["rig_name"] = rig_name
        a["device_url"] = device_url
        a["device"] = json.dumps(device_info)
        a["protocol"] = protocol
        a["protocol_params"] = json.dumps(params, default=str)
        a["calibration"] = calibration
        a["lost"] = 0
        a["corrupt"] = 0
        self._columns: dict[str, list[str]] = {}
        self._datasets: dict[str, list[h5py.Dataset]] = {}
        self._pending: dict[str, list[dict[str, np.ndarray]]] = {}
        self._pending_rows = 0
        for group, specs in streams.items():
            self._create_stream(group, specs)
        ev = f.create_group("events")
        ev.attrs["description"] = "commands sent, phases, warnings and errors"
        str_dt = h5py.string_dtype()
        self._dataset(ev, "t", "f8", "s", 256)
        self._dataset(ev, "kind", str_dt, "", 256)
        self._dataset(ev, "detail", str_dt, "", 256)
        self.wire = wire
        if wire:
            w = f.create_group("wire")
            w.attrs["description"] = ("raw bytes between host and board: '<dir>_bytes' holds them "
                                      "in order, '<dir>_t'/'<dir>_end' time and end offset of "
                                      "each chunk as it was read or written")
            for d in ("rx", "tx"):
                self._dataset(w, f"{d}_bytes", "u1", "byte", max(BYTES_CHUNK * chunk_rows
                                                                  // STREAM_CHUNK, 1024))
                self._dataset(w, f"{d}_t", "f8", "s", min(4096, chunk_rows))
                self._dataset(w, f"{d}_end", "i8", "byte", min(4096, chunk_rows))
        self.samples = 0
        self._wire_pending: dict[str, list[tuple[float, bytes]]] = {"rx": [], "tx": []}
        self._last_write = time.monotonic()
        self._last_flush = time.monotonic()
        self._last_fsync = self._last_flush
        self._closed = False
        f.flush()
        self._fsync()

    # --- creation ---------------------------------------------------------------------------
    def _dataset(self, group, name, dtype, unit, chunk, description=""):
        ds = group.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype,
                                  chunks=(chunk,))
        ds.attrs["units"] = unit
        if description:
            ds.attrs["description"] = description
        return ds

    def _create_stream(self, group: str, specs: list[ColumnSpec]) -> None:
        g = self.file.create_group(group)
        g.attrs["kind"] = "stream"
        for name, (unit, desc) in STREAM_INDEX.items():
            self._dataset(g, name, "i8" if name == "seq" else "f8", unit, self.chunk_rows, desc)
        for spec in specs:
            if spec.name in STREAM_INDEX:
                raise ValueError(f"channel name '{spec.name}' is reserved")
            ds = self._dataset(g, spec.name, spec.dtype, spec.unit, self.chunk_rows,
                               spec.description)
            ds.attrs["kind"] = spec.kind
        g.attrs["channels"] = json.dumps([s.name for s in specs])
        self._columns[group] = [*STREAM_INDEX, *(s.name for s in specs)]
        self._datasets[group] = [g[name] for name in self._columns[group]]
        self._pending[group] = []

    def add_stream(self, group: str, specs: list[ColumnSpec]) -> None:
        """Add a protocol's own stream group (created and flushed before its first row)."""
        self._create_stream(group, specs)
        self.file.flush()

    def set_attrs(self, group: str = "/", **attrs: Any) -> None:
        target = self.file[group]
        for key, value in attrs.items():
            target.attrs[key] = json.dumps(value) if isinstance(value, dict | list) else value

    # --- appending --------------------------------------------------------------------------
    @staticmethod
    def _append(ds, values) -> None:
        values = np.asarray(values)
        n = len(values)
        if n == 0:
            return
        start = ds.shape[0]
        ds.resize((start + n,))
        ds[start:] = values

    def append(self, group: str, columns: dict[str, np.ndarray]) -> None:
        """Queue rows for a stream group: every column of the group, equal lengths.

        Rows reach the file in batches (every ``WRITE_INTERVAL_S`` of wall time or
        ``WRITE_ROWS`` rows), and the file is flushed every ``FLUSH_INTERVAL_S``.
        """
        names = self._columns[group]
        missing = [n for n in names if n not in columns]
        if missing:
            raise ValueError(f"append to '{group}' lacks columns {missing}")
        lengths = {len(columns[n]) for n in names}
        if len(lengths) != 1:
            raise ValueError(f"columns of unequal length appended to '{group}'")
        n = lengths.pop()
        if n:
            self._pending[group].append({name: np.asarray(columns[name]) for name in names})
            self._pending_rows += n
            if group == "samples":
                self.samples += n
        self.maybe_flush()

    def _write_pending(self) -> None:
        for group, parts in self._pending.items():
            if not parts:
                continue
            for name, ds in zip(self._columns[group], self._datasets[group], strict=True):
                self._append(ds, np.concatenate([p[name] for p in parts]))
            parts.clear()
        self._pending_rows = 0
        if self.wire:
            w = self.file["wire"]
            for d, chunks in self._wire_pending.items():
                if not chunks:
                    continue
                data = np.frombuffer(b"".join(c for _, c in chunks), dtype=np.uint8)
                ends = w[f"{d}_bytes"].shape[0] + np.cumsum([len(c) for _, c in chunks])
                self._append(w[f"{d}_bytes"], data)
                self._append(w[f"{d}_t"], np.array([t for t, _ in chunks]))
                self._append(w[f"{d}_end"], ends)
                chunks.clear()
        self._last_write = time.monotonic()

    def event(self, t: float, kind: str, **detail: Any) -> None:
        ev = self.file["events"]
        self._append(ev["t"], [t])
        self._append(ev["kind"], np.array([kind], dtype=object))
        self._append(ev["detail"], np.array([json.dumps(detail, default=str)], dtype=object))

    def append_wire(self, rx: Iterable[tuple[float, bytes]], tx: Iterable[tuple[float, bytes]],
                    t_offset: float = 0.0) -> None:
        """Queue raw wire chunks (time, bytes); times are shifted by ``-t_offset``."""
        if not self.wire:
            return
        for d, chunks in (("rx", rx), ("tx", tx)):
            self._wire_pending[d].extend((t - t_offset, c) for t, c in chunks)

    def update_counters(self, lost: int, corrupt: int) -> None:
        self.file.attrs["lost"] = int(lost)
        self.file.attrs["corrupt"] = int(corrupt)

    def maybe_flush(self) -> None:
        now = time.monotonic()
        if self._pending_rows >= WRITE_ROWS or now - self._last_write >= WRITE_INTERVAL_S:
            self._write_pending()
            if now - self._last_flush >= FLUSH_INTERVAL_S:
                self.flush()

    def flush(self, fsync: bool = False) -> None:
        """Write every queued row and flush the file (and fsync when asked or due)."""
        self._write_pending()
        self.file.flush()
        now = time.monotonic()
        self._last_flush = now
        if fsync or now - self._last_fsync >= FSYNC_INTERVAL_S:
            self._fsync()

    def since_fsync(self) -> float:
        """Wall-clock seconds since the file was last fsynced."""
        return time.monotonic() - self._last_fsync

    def _fsync(self) -> None:
        with contextlib.suppress(OSError, ValueError, TypeError):
            fd = self.file.id.get_vfd_handle()
            os.fsync(fd)
        self._last_fsync = time.monotonic()

    # --- closing ----------------------------------------------------------------------------
    def close(self, exit_status: str = "ok", reason: str = "") -> None:
        """Write the stop record and close. Safe to call twice."""
        if self._closed:
            return
        if exit_status not in EXIT_STATUSES:
            raise ValueError(f"exit status must be one of {EXIT_STATUSES}")
        self._closed = True
        self._write_pending()
        a = self.file.attrs
        a["samples"] = int(self.samples)
        a["stop_reason"] = reason
        a["closed_utc"] = _utc_now()
        a["exit_status"] = exit_status  # written last: its presence marks a complete file
        self.file.flush()
        self._fsync()
        self.file.close()

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close("ok")
        elif issubclass(exc_type, KeyboardInterrupt):
            self.close("interrupted", "interrupted by the user")
        else:
            self.close("failed", str(exc) or exc_type.__name__)


# --- reading --------------------------------------------------------------------------------
def open_h5(path: str | os.PathLike) -> h5py.File:
    """Open an HDF5 file read-only, or raise a one-line SessionFileError saying why not."""
    path = Path(path)
    if not path.exists():
        raise SessionFileError(f"'{path}' does not exist")
    if path.is_dir():
        raise SessionFileError(f"'{path}' is a directory, not a session file")
    try:
        is_hdf5 = h5py.is_hdf5(path)
    except OSError:
        is_hdf5 = False
    if not is_hdf5:
        raise SessionFileError(f"'{path}' is not an HDF5 file")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        msg = str(exc).split("(")[0].strip().rstrip(",") or "unreadable"
        raise SessionFileError(f"'{path}' is truncated or corrupt: HDF5 cannot open it "
                               f"({msg})") from None


class SessionReader:
    """Read access to a session file, complete or not."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.file = open_h5(self.path)
        try:
            fmt = self.file.attrs.get("format")
            if isinstance(fmt, bytes):
                fmt = fmt.decode()
            if fmt != FORMAT:
                raise SessionFileError(f"'{self.path}' is an HDF5 file but not a softlab session "
                                       "(no 'format' attribute saying softlab-session)")
            version = int(self.file.attrs.get("format_version", 0))
            if version > FORMAT_VERSION:
                raise SessionFileError(f"'{self.path}' has format version {version}; this "
                                       f"softlab reads up to {FORMAT_VERSION}: upgrade softlab")
        except Exception:
            self.file.close()
            raise

    def __enter__(self) -> SessionReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.file.close()

    def attr(self, key: str, default: Any = None) -> Any:
        value = self.file.attrs.get(key, default)
        if isinstance(value, bytes):
            value = value.decode()
        if isinstance(value, np.generic):
            value = value.item()
        return value

    def json_attr(self, key: str, default: Any = None) -> Any:
        value = self.attr(key)
        if value is None:
            return default
        try:
            return json.loads(value)
        except (TypeError, ValueError):
            return default

    @property
    def complete(self) -> bool:
        return self.attr("exit_status") in EXIT_STATUSES

    @property
    def exit_status(self) -> str | None:
        return self.attr("exit_status") if self.complete else None

    def rig(self):
        from softlab.rigs import rig_from_text

        return rig_from_text(self.attr("rig", ""), source=f"{self.path} (stored rig)")

    def has_stream(self, group: str) -> bool:
        return group in self.file and self.file[group].attrs.get("kind") == "stream"

    def channel_names(self, group: str = "samples") -> list[str]:
        if not self.has_stream(group):
            return []
        return list(json.loads(self.file[group].attrs["channels"]))

    def stream_length(self, group: str = "samples") -> int:
        """Rows every column of the group has (a crash can leave one column longer)."""
        if not self.has_stream(group):
            return 0
        g = self.file[group]
        return min(g[name].shape[0] for name in (*STREAM_INDEX, *self.channel_names(group)))

    def stream(self, group: str = "samples", columns: Iterable[str] | None = None,
               start: int = 0, stop: int | None = None) -> dict[str, np.ndarray]:
        """Columns of a stream group (all by default), trimmed to their common length."""
        if not self.has_stream(group):
            raise SessionFileError(f"'{self.path}' has no '{group}' stream")
        n = self.stream_length(group)
        stop = n if stop is None else min(stop, n)
        g = self.file[group]
        names = list(columns) if columns is not None else [*STREAM_INDEX,
                                                           *self.channel_names(group)]
        return {name: g[name][start:stop] for name in names}

    def stream_groups(self) -> list[str]:
        """Paths of every stream group in the file (``samples``, ``truth``, ``move``, ...)."""
        found: list[str] = []

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Group) and _s(obj.attrs.get("kind", "")) == "stream":
                found.append(name)

        self.file.visititems(visit)
        return found

    def attrs(self, path: str = "/") -> dict[str, Any]:
        """The attributes of a group or dataset as Python values (str, int, float, list)."""
        if path not in self.file:
            raise SessionFileError(f"'{self.path}' has no '{path}'")
        out = {}
        for key, value in self.file[path].attrs.items():
            if isinstance(value, bytes):
                value = value.decode()
            elif isinstance(value, np.generic):
                value = value.item()
            elif isinstance(value, np.ndarray):
                value = value.tolist()
            out[key] = value
        return out

    def units(self, group: str = "samples") -> dict[str, str]:
        g = self.file[group]
        return {name: _s(g[name].attrs.get("units", "")) for name in
                (*STREAM_INDEX, *self.channel_names(group))}

    def events(self) -> list[tuple[float, str, dict]]:
        if "events" not in self.file:
            return []
        ev = self.file["events"]
        n = min(ev["t"].shape[0], ev["kind"].shape[0], ev["detail"].shape[0])
        out = []
        for t, kind, detail in zip(ev["t"][:n], ev["kind"][:n], ev["detail"][:n], strict=True):
            try:
                info = json.loads(_s(detail))
            except ValueError:
                info = {"raw": _s(detail)}
            out.append((float(t), _s(kind), info))
        return out

    def wire_chunks(self, direction: str = "rx") -> list[tuple[float, bytes]]:
        """The raw bytes of one direction as (time, chunk) pairs, as they crossed the link."""
        if "wire" not in self.file:
            return []
        w = self.file["wire"]
        data = w[f"{direction}_bytes"][:].tobytes()
        times = w[f"{direction}_t"][:]
        ends = w[f"{direction}_end"][:]
        n = min(len(times), len(ends))
        out, start = [], 0
        for t, end in zip(times[:n], ends[:n], strict=True):
            end = min(int(end), len(data))
            out.append((float(t), data[start:end]))
            start = end
        return out

    def summary(self) -> dict[str, Any]:
        """The stable summary ``softlab inspect --json`` prints (keys scripts rely on)."""
        n = self.stream_length("samples")
        duration = 0.0
        if n:
            t = self.file["samples"]["t"]
            duration = float(t[n - 1] - t[0])
        device = self.json_attr("device", {})
        lost = self.attr("lost", 0)
        corrupt = self.attr("corrupt", 0)
        return {
            "format": f"{self.attr('format')}/{self.attr('format_version')}",
            "rig": self.attr("rig_name"),
            "device": self.attr("device_url"),
            "board": device.get("board"),
            "firmware": device.get("firmware"),
            "protocol": self.attr("protocol"),
            "samples": n,
            "duration_s": duration,
            "channels": self.channel_names("samples"),
            "truth": self.channel_names("truth"),
            "lost": int(lost),
            "corrupt": int(corrupt),
            "complete": self.complete,
            "exit_status": self.exit_status,
            "stop_reason": self.attr("stop_reason") if self.complete else None,
            "created_utc": self.attr("created_utc"),
        }


def _s(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)
