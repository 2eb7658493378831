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
import errno
import fcntl
import json
import os
import platform
import time
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

import softlab
from softlab.errors import (
    DiskFull,
    OutputExists,
    OutputInUse,
    SessionFileError,
    SoftlabError,
)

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


#: The partial file beside an output while it is written: ``NAME.h5`` -> ``NAME.h5.part``.
PART_SUFFIX = ".part"
_NO_ROOM = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT}
#: Paths the running command reads (declared once per command): never an output, even with
#: --force. :func:`begin_command` resets them; ``replay://`` URLs among the arguments count.
_INPUTS: list[Path] = []


def partial_path(path: str | os.PathLike) -> Path:
    """Where ``path`` is written until it is complete: ``NAME.h5.part`` beside it."""
    path = Path(path)
    return path.with_name(path.name + PART_SUFFIX)


def url_path(text: str) -> Path | None:
    """The file a ``replay://FILE`` device URL reads (None for any other text)."""
    from urllib.parse import unquote, urlsplit

    text = str(text)
    if "replay://" not in text:
        return None
    parts = urlsplit(text[text.index("replay://"):])
    path = unquote(parts.netloc + parts.path)
    return Path(path) if path else None


def declare_inputs(*paths: str | os.PathLike | None) -> None:
    """Name the files the running command reads (a ``replay://`` URL names its file).

    Every output check of this command (:func:`check_output`, :func:`atomic_output`,
    :class:`SessionWriter`) then refuses an output that is one of them, even with --force.
    """
    for p in paths:
        if p is None:
            continue
        path = url_path(str(p)) or Path(p)
        if path not in _INPUTS:
            _INPUTS.append(path)


def begin_command(args: Iterable[str] = ()) -> None:
    """A new command starts: forget the previous one's inputs; its replay:// URLs are inputs."""
    _INPUTS.clear()
    for arg in args:
        if "replay://" in str(arg):
            declare_inputs(str(arg))


def in_use(path: str | os.PathLike) -> bool:
    """Whether another softlab writer holds ``path`` (its lock); False if it does not exist."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)
    return False


def _in_use_error(path: Path) -> OutputInUse:
    return OutputInUse(f"'{path}' is in use by another softlab process (it is being written): "
                       "wait for that run to end or choose another name; --force never "
                       "touches it")


def check_output(path: str | os.PathLike, force: bool,
                 inputs: Iterable[str | os.PathLike | None] = ()) -> Path:
    """The output rule, checked before anything is opened; returns ``path`` as a Path.

    Refused (BadInput, exit 2): an existing file (or an unfinished run's partial file) without
    ``force``; with or without it, a file that is one of the command's ``inputs`` or declared
    inputs (by inode, not by name), and a file another softlab process is writing.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputExists(f"'{path}' is a directory")
    if not path.parent.exists():
        raise SessionFileError(f"the folder '{path.parent}' does not exist")
    for source in [*inputs, *_INPUTS]:
        if source is None:
            continue
        src = Path(url_path(str(source)) or source)
        # A reader of NAME.h5 may be reading NAME.h5.part (a killed run): both names count.
        if any(same_file(a, b) for a in (path, partial_path(path))
               for b in (src, partial_path(src))):
            raise OutputExists(f"'{path}' is also an input of this command: choose another "
                               "output name (--force never replaces an input)")
    part = partial_path(path)
    if in_use(part) or in_use(path):
        raise _in_use_error(path)
    if path.exists() and not force:
        raise OutputExists(f"'{path}' already exists: choose another name or pass --force "
                           "to overwrite it")
    if part.exists() and not force:
        raise OutputExists(f"'{part}' holds the partial file of a run that did not finish: "
                           "inspect or rename it, or pass --force to overwrite it")
    return path


def check_output_dir(folder: str | os.PathLike, force: bool) -> Path:
    """A folder a command fills with several outputs: refused if it holds files, unless force."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise OutputExists(f"'{folder}' exists and is not a folder")
    if folder.is_dir() and any(folder.iterdir()) and not force:
        raise OutputExists(f"the folder '{folder}' is not empty: its files would be "
                           "overwritten; choose another folder or pass --force")
    return folder


def distinct_inputs(paths: Iterable[str | os.PathLike], what: str = "file") -> list[Path]:
    """Input files, refused (BadInput) if one is given twice (by inode, not by name)."""
    out: list[Path] = []
    for p in map(Path, paths):
        for q in out:
            if same_file(p, q) or p == q:
                raise OutputExists(f"the {what} '{p}' is given twice (as '{q}'): each input "
                                   "counts once; name it once")
        out.append(p)
    return out


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether two paths name the same existing file (by device and inode, not by name)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


class PartialOutput:
    """An output being written: ``NAME.part`` beside the target, locked, renamed when done.

    The lock (``flock`` on the partial file) is what every other softlab process sees: a
    second writer of the same output is refused, even with --force, and a reader says the file
    is in use. A process killed mid-write leaves the partial file, unlocked and readable.
    """

    def __init__(self, target: str | os.PathLike, force: bool = False,
                 inputs: Iterable[str | os.PathLike | None] = ()):
        self.target = check_output(target, force, inputs)
        self.path = partial_path(self.target)
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise SessionFileError(f"cannot create '{self.path}': {exc.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise _in_use_error(self.target) from None
        os.ftruncate(fd, 0)
        self.fd: int | None = fd

    def commit(self) -> Path:
        """Make the partial file the target (fsynced first); the lock goes with it."""
        if self.fd is not None:
            with contextlib.suppress(OSError):
                os.fsync(self.fd)
        os.replace(self.path, self.target)
        with contextlib.suppress(OSError):
            dfd = os.open(self.target.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        self.release()
        return self.target

    def abort(self) -> None:
        """Remove the partial file; the target (if any) is untouched."""
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self.release()

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, *, force: bool = False,
                  inputs: Iterable[str | os.PathLike | None] = ()):
    """Write a whole output file beside its target, then rename it into place.

    Yields the partial path to write (``NAME.part`` in the target's folder, so the rename is
    atomic). The target is replaced only when the block ends without an exception; otherwise
    the partial file is removed and the target (if any) is untouched. The output rule of
    :func:`check_output` applies. The partial file is locked for the block: open it with
    HDF5's own file locking off (:func:`create_h5`).
    """
    out = PartialOutput(path, force, inputs)
    try:
        yield out.path
    except BaseException:
        out.abort()
        raise
    if out.path.exists():
        out.commit()
    else:
        out.release()


def _no_room(exc: BaseException) -> bool:
    if isinstance(exc, OSError) and exc.errno in _NO_ROOM:
        return True
    text = str(exc).lower()
    return any(w in text for w in ("errno = 28", "errno = 27", "errno = 122", "no space left",
                                   "file too large", "disk quota"))


class SessionWriter:
    """Creates a session file and appends to it. Use as a context manager or call close().

    The file is written as ``NAME.h5.part`` beside ``path`` (locked against every other softlab
    process) and renamed to ``path`` by :meth:`close`, whatever the exit status. A writer killed
    with SIGKILL leaves the partial file, which every reader opens as an incomplete run. Disk
    space is reserved ahead of every write (``posix_fallocate``): when the disk (or the
    process's file-size limit) has no more room, :class:`~softlab.errors.DiskFull` is raised
    before HDF5 writes anything, and the file closes with everything written until then.
    """

    #: Bytes reserved beyond every batch's own need, so the stop record always fits.
    RESERVE_BYTES = 1 << 19
    FINAL_BYTES = 1 << 16

    def __init__(self, path: str | os.PathLike, *, rig_text: str, rig_name: str,
                 device_url: str, device_info: dict[str, Any], protocol: str,
                 params: dict[str, Any], streams: dict[str, list[ColumnSpec]],
                 force: bool = False, wire: bool = True, calibration: str = "",
                 chunk_rows: int = STREAM_CHUNK,
                 inputs: Iterable[str | os.PathLike | None] = ()):
        self._out = PartialOutput(path, force, inputs)
        self.path = self._out.target
        self.partial_path = self._out.path
        self.chunk_rows = chunk_rows
        self._closed = False
        self._broken: str | None = None   # why writing stopped (disk full, I/O error)
        self._reserved_to = 0
        self._unflushed = 0
        self._can_reserve = True
        try:
            # The default (earliest) file format on purpose: with libver="latest" the superblock
            # carries consistency flags, and a file whose writer crashed then refuses plain
            # opens (h5py, pandas, HDFView) until `h5clear`. This one opens anywhere. HDF5's own
            # lock is off: the partial file's flock (held by self._out) is the lock.
            self.file = h5py.File(self.partial_path, "w", locking=False)
            self._reserve(self.RESERVE_BYTES)
        except DiskFull:
            if hasattr(self, "file"):
                with contextlib.suppress(Exception):
                    self.file.close()
            self._closed = True
            self._out.abort()
            raise DiskFull(f"{self._broken}: cannot create '{self.path}' (nothing was "
                           "recorded)") from None
        except OSError as exc:
            self._closed = True
            self._out.abort()
            raise SessionFileError(f"cannot create '{self.path}': {exc}") from None
        try:
            self._create(rig_text, rig_name, device_url, device_info, protocol, params,
                         streams, wire, calibration)
        except BaseException as exc:
            with contextlib.suppress(Exception):
                self.file.close()
            self._closed = True
            self._out.abort()
            if isinstance(exc, OSError) and _no_room(exc):
                raise DiskFull(f"the disk is full: cannot create '{self.path}'") from None
            raise

    def _create(self, rig_text, rig_name, device_url, device_info, protocol, params, streams,
                wire, calibration) -> None:
        chunk_rows = self.chunk_rows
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
        # Whether the link's lines carried checks (protocol 1) or not (protocol 0: values were
        # only judged by the rig's plausibility limits).
        a["link_check"] = ("crc16-ccitt" if int(device_info.get("protocol", 1) or 0) >= 1
                           else "none: protocol 0 lines carry no check; values were judged "
                           "by the rig's plausibility limits only")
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
        f.flush()
        self._fsync()

    # --- room on the disk --------------------------------------------------------------------
    def _reserve(self, nbytes: int) -> None:
        """Make sure ``nbytes`` (plus the reserve) can be written: allocate them now.

        Raises DiskFull when the file system (or RLIMIT_FSIZE) has no room; HDF5 then never
        meets a failed write, so the file stays whole.
        """
        if not self._can_reserve or self._out.fd is None:
            return
        size = self.file.id.get_filesize() if hasattr(self, "file") else 0
        # Chunks HDF5 still caches get their file space only when flushed: count every byte
        # queued since the last flush, not only this batch's.
        self._unflushed += int(nbytes)
        want = size + self._unflushed + self.RESERVE_BYTES
        if want <= self._reserved_to:
            return
        length = want - size
        try:
            os.posix_fallocate(self._out.fd, size, length)
        except OSError as exc:
            if exc.errno in _NO_ROOM:
                # Room for the stop record: what was reserved before is still allocated.
                raise self._disk_full(exc) from None
            self._can_reserve = False  # a file system without fallocate: write unguarded
            return
        self._reserved_to = size + length

    def _disk_full(self, exc: BaseException) -> DiskFull:
        limit = getattr(exc, "errno", None) == errno.EFBIG or "errno = 27" in str(exc)
        self._broken = "the disk is full" + (" (the file-size limit, ulimit -f, is reached)"
                                             if limit else "")
        return DiskFull(f"{self._broken}: recording stopped; '{self.path}' keeps every sample "
                        f"written before ({self.samples_written:,} samples)")

    def _io_error(self, exc: BaseException) -> SoftlabError:
        if _no_room(exc):
            return self._disk_full(exc)
        self._broken = f"write failed: {exc}"
        return SessionFileError(f"cannot write '{self.path}': {str(exc).splitlines()[0]}")

    @property
    def samples_written(self) -> int:
        datasets = getattr(self, "_datasets", {})
        return datasets["samples"][0].shape[0] if "samples" in datasets else 0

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
        with self._writing(1 << 16):
            self._create_stream(group, specs)
            self.file.flush()

    def set_attrs(self, group: str = "/", **attrs: Any) -> None:
        with self._writing(1 << 16):
            target = self.file[group]
            for key, value in attrs.items():
                target.attrs[key] = json.dumps(value) if isinstance(value, dict | list) else value

    @contextlib.contextmanager
    def _writing(self, nbytes: int):
        """Room for ``nbytes`` reserved, then HDF5 calls; a failed write becomes one error."""
        if self._broken:
            # After a failure only small final writes (the stop event, the last wire bytes
            # with the stop-all) go in, and only into space already allocated, keeping
            # FINAL_BYTES for the stop record.
            size = self.file.id.get_filesize()
            if not self._can_reserve or size + nbytes + self.FINAL_BYTES > self._reserved_to:
                raise DiskFull(f"'{self.path}' takes no more data: {self._broken}")
        else:
            self._reserve(nbytes)
        try:
            yield
        except (OSError, RuntimeError) as exc:
            raise self._io_error(exc) from None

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
                if "truth" in self._columns:
                    return  # its truth rows follow: both reach the file in the same write
        self.maybe_flush()

    @staticmethod
    def _growth(ds, rows: int) -> int:
        """Bytes appending ``rows`` rows to ``ds`` can allocate: the new chunks, whole."""
        if rows <= 0:
            return 0
        chunk, n = ds.chunks[0], ds.shape[0]
        new_chunks = -(-(n + rows) // chunk) - (-(-n // chunk))
        return new_chunks * chunk * ds.dtype.itemsize

    def _pending_bytes(self) -> int:
        """Bytes the queued rows and wire chunks can take on disk, besides metadata."""
        total = 0
        for group, parts in self._pending.items():
            if parts:
                rows = sum(len(next(iter(p.values()))) for p in parts)
                total += sum(self._growth(ds, rows) for ds in self._datasets[group])
        if self.wire:
            w = self.file["wire"]
            for d, chunks in self._wire_pending.items():
                if chunks:
                    total += self._growth(w[f"{d}_bytes"], sum(len(c) for _, c in chunks))
                    total += self._growth(w[f"{d}_t"], len(chunks))
                    total += self._growth(w[f"{d}_end"], len(chunks))
        return total

    def _write_pending(self) -> None:
        if self._broken:  # rows queued after a failure never reach the file
            for parts in self._pending.values():
                parts.clear()
            self._pending_rows = 0
        with self._writing(self._pending_bytes()):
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
        text = json.dumps(detail, default=str)
        with self._writing(4 * len(text) + 65536):
            ev = self.file["events"]
            self._append(ev["t"], [t])
            self._append(ev["kind"], np.array([kind], dtype=object))
            self._append(ev["detail"], np.array([text], dtype=object))

    def append_wire(self, rx: Iterable[tuple[float, bytes]], tx: Iterable[tuple[float, bytes]],
                    t_offset: float = 0.0) -> None:
        """Queue raw wire chunks (time, bytes); times are shifted by ``-t_offset``."""
        if not self.wire:
            return
        for d, chunks in (("rx", rx), ("tx", tx)):
            self._wire_pending[d].extend((t - t_offset, c) for t, c in chunks)

    def update_counters(self, lost: int, corrupt: int) -> None:
        with self._writing(4096):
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
        with self._writing(65536):
            self.file.flush()
        self._unflushed = 0  # every cached chunk has its space now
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
        """Write the stop record, close, and rename the file into place. Safe to call twice.

        Never raises for a full disk: the stop record goes into the space reserved for it, and
        the file is renamed into place whatever the exit status.
        """
        if self._closed:
            return
        if exit_status not in EXIT_STATUSES:
            raise ValueError(f"exit status must be one of {EXIT_STATUSES}")
        self._closed = True
        try:
            with contextlib.suppress(SoftlabError):
                self._write_pending()
            if self._broken:
                reason = reason or self._broken
                self.samples = self.samples_written  # what the file holds
                exit_status = "failed" if exit_status == "ok" else exit_status
            a = self.file.attrs
            a["samples"] = int(self.samples_written)
            a["stop_reason"] = reason
            a["closed_utc"] = _utc_now()
            a["exit_status"] = exit_status  # written last: its presence marks a complete file
            self.file.flush()
            self._fsync()
        except (OSError, RuntimeError):
            pass  # the last flush stands: the file reads as an incomplete run
        finally:
            with contextlib.suppress(Exception):
                self.file.close()
            self._trim()
            self._out.commit()

    def _trim(self) -> None:
        """Give back the space reserved beyond the file's end (its superblock's EOF address)."""
        if self._out.fd is None or not self._reserved_to:
            return
        with contextlib.suppress(OSError):
            head = os.pread(self._out.fd, 48, 0)
            # Superblock version 0 (the earliest format, which this writer uses): the
            # end-of-file address is the third 8-byte address, at offset 40.
            if head[:8] == b"\x89HDF\r\n\x1a\n" and head[8] == 0 and head[13] == 8:
                end = int.from_bytes(head[40:48], "little")
                if 0 < end <= os.fstat(self._out.fd).st_size:
                    os.ftruncate(self._out.fd, end)

    def __del__(self) -> None:
        # A writer dropped without close() (an error between creation and the run): close it
        # as failed, so the file is renamed into place and its lock released.
        out = getattr(self, "_out", None)
        if getattr(self, "_closed", True) is False and out is not None and out.fd is not None:
            with contextlib.suppress(Exception):
                self.close("failed", "the writer was dropped without being closed")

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
def readable_path(path: str | os.PathLike) -> Path:
    """The file to read for ``path``: itself, or the partial file a killed writer left.

    Raises a one-line SessionFileError when neither exists, or when another softlab process is
    still writing it (it is in use, not corrupt).
    """
    path = Path(path)
    part = partial_path(path)
    if not path.exists():
        if not part.exists():
            raise SessionFileError(f"'{path}' does not exist")
        if in_use(part):
            raise SessionFileError(f"'{path}' is in use: another softlab process is writing it "
                                   f"(as '{part}'); it appears when that run ends")
        return part  # a run killed before it could close: read what it wrote
    if path.is_dir():
        raise SessionFileError(f"'{path}' is a directory, not a session file")
    if in_use(path):
        raise SessionFileError(f"'{path}' is in use: another softlab process is writing it; "
                               "read it when that run ends")
    return path


#: The other softlab files by their root ``format`` attribute: what each is and how it is used
#: (the message when one is given where a session is expected).
OTHER_KINDS = {
    "softlab-calibration": ("a calibration file (softlab calibrate)",
                            "give it as --calibration {path} beside a session, e.g. softlab "
                            "estimate RUN.h5 --calibration {path}; softlab inspect {path} "
                            "shows it"),
}


def file_format(path: str | os.PathLike) -> str | None:
    """The root ``format`` attribute of an HDF5 file (``softlab-session``,
    ``softlab-calibration``), None for an HDF5 file without one or a file that is not HDF5;
    a missing file raises the one-line SessionFileError of :func:`readable_path`."""
    path = readable_path(path)
    try:
        if not h5py.is_hdf5(path):
            return None
        with h5py.File(path, "r") as f:
            return _s(f.attrs["format"]) if "format" in f.attrs else None
    except OSError:
        return None


def open_h5(path: str | os.PathLike) -> h5py.File:
    """Open an HDF5 file read-only, or raise a one-line SessionFileError saying why not.

    A missing ``NAME.h5`` whose partial file ``NAME.h5.part`` exists (a writer killed before
    it closed) opens that file instead.
    """
    path = readable_path(path)
    try:
        is_hdf5 = h5py.is_hdf5(path)
    except OSError:
        is_hdf5 = False
    if not is_hdf5:
        if path.suffix == PART_SUFFIX and path.stat().st_size == 0:
            raise SessionFileError(f"'{path}' is empty: its writer was killed before it "
                                   "wrote anything")
        if zipfile.is_zipfile(path):
            raise SessionFileError(f"'{path}' is not an HDF5 file but a zip archive, as a contact "
                                   "model (softlab train-contact) is: use one as softlab "
                                   f"detect-contact --model {path}; softlab inspect {path} "
                                   "shows it")
        raise SessionFileError(f"'{path}' is not an HDF5 file")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        msg = str(exc).split("(")[0].strip().rstrip(",") or "unreadable"
        if "unable to lock" in str(exc).lower():
            raise SessionFileError(f"'{path}' is in use by another program that is writing "
                                   "it; read it when that program ends") from None
        raise SessionFileError(f"'{path}' is truncated or corrupt: HDF5 cannot open it "
                               f"({msg})") from None


def open_h5_update(path: str | os.PathLike) -> h5py.File:
    """Open an existing HDF5 file to add groups to it (a calibration, calibrated lengths, the
    estimates of a copy), or raise a one-line SessionFileError."""
    open_h5(path).close()  # the same checks and messages as reading
    try:
        return h5py.File(path, "r+")
    except OSError as exc:
        raise SessionFileError(f"cannot write '{path}': {exc}") from None


def create_h5(path: str | os.PathLike) -> h5py.File:
    """Create a new HDF5 file at the partial path of :func:`atomic_output`, or raise a
    one-line SessionFileError. HDF5's own file locking is off: :class:`PartialOutput` already
    holds the partial file's lock."""
    try:
        return h5py.File(path, "w", locking=False)
    except OSError as exc:
        raise SessionFileError(f"cannot write '{path}': {exc}") from None


class SessionReader:
    """Read access to a session file, complete or not."""

    def __init__(self, path: str | os.PathLike):
        self.path = readable_path(path)
        self.file = open_h5(self.path)
        try:
            fmt = self.file.attrs.get("format")
            if isinstance(fmt, bytes):
                fmt = fmt.decode()
            if fmt != FORMAT:
                if fmt in OTHER_KINDS:
                    kind, use = OTHER_KINDS[fmt]
                    raise SessionFileError(f"'{self.path}' is {kind}, not a session: "
                                           + use.format(path=self.path))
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
