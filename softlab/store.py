"""The session file: one HDF5 file per run (``docs/format.md`` is the reference).

Writing is crash-safe by construction: every group, dataset and static attribute is created and
flushed before the first sample; samples are appended in batches to chunked, resizable,
uncompressed datasets; the file is flushed at least once a second and fsynced every few seconds
and on close, then compressed (:data:`COMPRESSION`) by a copy that replaces it in one rename. A
process killed mid-run leaves a file that reads, missing at most the last second. A clean close
writes the stop record (``exit_status``, ``stop_reason``, ``samples``); a file without one is
an incomplete run — readable, flagged, never an error.
"""

from __future__ import annotations

import binascii
import contextlib
import datetime as _dt
import errno
import fcntl
import json
import os
import platform
import re
import shutil
import stat
import time
import zipfile
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

import softlab
from softlab.errors import (
    BadInput,
    DiskFull,
    OutputExists,
    SessionFileError,
    SoftlabError,
)

# The path rules live apart, without HDF5: a command judges its options before h5py is
# imported. Re-exported here (softlab.store.check_output, ...), with the private ones the
# store's writer uses.
from softlab.paths import (  # noqa: F401
    _NOFOLLOW,
    PART_SUFFIX,
    _in_use_error,
    _kind,
    begin_command,
    check_output,
    check_output_dir,
    declare_inputs,
    distinct_inputs,
    in_use,
    partial_path,
    regular_input,
    same_file,
    url_path,
)

FORMAT = "softlab-session"
#: The newest format version this softlab reads (and writes: 2 only where the wire stores
#: its sample lines as rows, :data:`WIRE_LINES_VERSION`).
FORMAT_VERSION = 2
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
#: Lossless filter of the numeric datasets (streams, wire bytes), ``("gzip", 1)``: HDF5's own
#: deflate after the byte shuffle, which MATLAB, HDFView and every HDF5 build read without
#: plugins (level 1: the measured trade-off of docs/format.md, "Compression"); None writes
#: uncompressed files. Applied **at close**, by a copy renamed over the partial file: chunks
#: compressed while recording move at every flush, and a kill then left files unreadable.
COMPRESSION: tuple[str, int | None] | None = ("gzip", 1)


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


_NO_ROOM = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT}


class PartialOutput:
    """An output being written: ``NAME.part`` beside the target, locked, renamed when done.

    The partial file is created exclusively and never through a link (``O_CREAT | O_EXCL |
    O_NOFOLLOW``): a name planted beforehand (a symbolic link to another file, a file of
    another user) is never written through. With ``force`` a stale partial file (one no
    process holds) is removed first; without it, it is refused by :func:`check_output`. The
    lock (``flock`` on the partial file) is what every other softlab process sees: a second
    writer of the same output is refused, even with --force, and a reader says the file is
    in use. Renaming and removing check the name still holds this process's file (its inode),
    so a writer never publishes nor deletes another's work. A process killed mid-write leaves
    the partial file, unlocked and readable. Write it through :attr:`write_path` (the file
    itself, not its name) or :attr:`fd`.
    """

    _FLAGS = os.O_RDWR | os.O_CREAT | os.O_EXCL | _NOFOLLOW | getattr(os, "O_CLOEXEC", 0)

    def __init__(self, target: str | os.PathLike, force: bool = False,
                 inputs: Iterable[str | os.PathLike | None] = ()):
        self.target = check_output(target, force, inputs)
        self.path = partial_path(self.target)
        self.fd: int | None = None
        try:
            fd = os.open(self.path, self._FLAGS, 0o644)
        except FileExistsError:
            if not force:
                raise OutputExists(f"'{self.path}' already exists: pass --force to replace "
                                   "it") from None
            self._remove_stale()
            fd = self._create()
        except OSError as exc:
            raise self._create_error(exc) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise _in_use_error(self.target) from None
        self.fd = fd
        self._id = self._identity(os.fstat(fd))
        if not self._ours():  # replaced between creating and locking: another writer's now
            self.fd = None
            os.close(fd)
            raise _in_use_error(self.target)

    def _create(self) -> int:
        try:
            return os.open(self.path, self._FLAGS, 0o644)
        except FileExistsError:
            raise _in_use_error(self.target) from None
        except OSError as exc:
            raise self._create_error(exc) from None

    def _create_error(self, exc: OSError) -> SoftlabError:
        if exc.errno in _NO_ROOM:
            return DiskFull(f"the disk is full: cannot create '{self.path}'")
        return SessionFileError(f"cannot create '{self.path}': {exc.strerror}")

    def _remove_stale(self) -> None:
        """--force: remove a partial file no softlab process holds (a link itself, never its
        target). One held by a writer is refused, even with --force."""
        try:
            mode = os.lstat(self.path).st_mode
        except FileNotFoundError:
            return
        if stat.S_ISREG(mode):
            try:
                fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK | _NOFOLLOW)
            except FileNotFoundError:
                return
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise _in_use_error(self.target) from None
            else:
                if self._identity(os.fstat(fd)) == self._name_identity():
                    os.unlink(self.path)
            finally:
                os.close(fd)
        elif stat.S_ISLNK(mode):
            os.unlink(self.path)
        else:
            raise OutputExists(f"'{self.path}' is {_kind(mode)}, not a regular file: "
                               "remove it yourself; --force never replaces it")

    @staticmethod
    def _identity(st: os.stat_result) -> tuple[int, int]:
        return (st.st_dev, st.st_ino)

    def _name_identity(self) -> tuple[int, int] | None:
        try:
            st = os.lstat(self.path)
        except OSError:
            return None
        return self._identity(st) if stat.S_ISREG(st.st_mode) else None

    def _ours(self) -> bool:
        """Whether the partial name still holds this writer's file."""
        return self.fd is not None and self._name_identity() == self._id

    @property
    def write_path(self) -> Path:
        """A name that opens this writer's very file (``/proc/self/fd/N`` where the system has
        it), so a library that opens by name (HDF5, matplotlib, skops) never follows a link
        planted after the file was created."""
        if self.fd is not None and os.path.isdir("/proc/self/fd"):
            return Path(f"/proc/self/fd/{self.fd}")
        return self.path

    def sibling(self) -> tuple[Path, int]:
        """A new, locked, exclusively created file beside the target, to be swapped in for
        the partial file by :meth:`replace_with` (or removed): ``.softlab-PID-HEX.tmp``, a
        short name whatever the target's length. Returns its path and descriptor."""
        for _ in range(16):
            temp = self.path.with_name(f".softlab-{os.getpid()}-{os.urandom(4).hex()}.tmp")
            try:
                fd = os.open(temp, self._FLAGS, 0o644)
            except FileExistsError:
                continue
            except OSError as exc:
                raise self._create_error(exc) from None
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return temp, fd
        raise SessionFileError(f"cannot create a temporary file beside '{self.path}'")

    def replace_with(self, temp: Path, fd: int) -> None:
        """Make the file ``temp`` (open and locked as ``fd``, from :meth:`sibling`) the
        partial file, in one rename: the partial name holds the old file or the new one,
        never neither. The old file's descriptor is closed; the lock is the new file's."""
        if not self._ours():
            raise SessionFileError(f"'{self.path}' was replaced or removed while it was "
                                   "written")
        os.fsync(fd)
        os.replace(temp, self.path)
        old, self.fd, self._id = self.fd, fd, self._identity(os.fstat(fd))
        with contextlib.suppress(OSError):
            os.close(old)

    def commit(self) -> Path:
        """Make the partial file the target (fsynced first); the lock goes with it."""
        if not self._ours():
            self.release()
            raise SessionFileError(f"'{self.path}' was replaced or removed while it was written: "
                                   f"'{self.target}' is left as it was")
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
        """Remove the partial file (only this writer's own); the target is untouched."""
        if self._ours():
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
        self.release()

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def reserve(self, nbytes: int) -> None:
        """Allocate ``nbytes`` beyond the file's current end now (``posix_fallocate``): a disk
        (or a file-size limit) without that room is a one-line DiskFull before a library meets
        a failed write half-way; a file system without fallocate is written unguarded. An HDF5
        file gives back what it did not use with :meth:`trim_hdf5`."""
        if self.fd is None or nbytes <= 0:
            return
        size = os.fstat(self.fd).st_size
        try:
            os.posix_fallocate(self.fd, size, int(nbytes))
        except OSError as exc:
            if exc.errno in _NO_ROOM:
                raise DiskFull(f"the disk is full: no room for the {int(nbytes):,} bytes "
                               f"'{self.target}' needs (nothing was published)") from None

    def trim_hdf5(self) -> None:
        """Give back the space reserved beyond an HDF5 file's end (its superblock's EOF)."""
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            head = os.pread(self.fd, 48, 0)
            # Superblock version 0 (the earliest format, which the store writes): the
            # end-of-file address is the third 8-byte address, at offset 40.
            if head[:8] == b"\x89HDF\r\n\x1a\n" and head[8] == 0 and head[13] == 8:
                end = int.from_bytes(head[40:48], "little")
                if 0 < end <= os.fstat(self.fd).st_size:
                    os.ftruncate(self.fd, end)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, *, force: bool = False,
                  inputs: Iterable[str | os.PathLike | None] = ()):
    """Write a whole output file beside its target, then rename it into place.

    Yields a path that opens the partial file (``NAME.part`` in the target's folder, so the
    rename is atomic; :attr:`PartialOutput.write_path`). The target is replaced only when the
    block ends without an exception; otherwise the partial file is removed and the target (if
    any) is untouched. The output rule of :func:`check_output` applies. The partial file is
    locked for the block: open it with HDF5's own file locking off (:func:`create_h5`).
    """
    out = PartialOutput(path, force, inputs)
    try:
        yield out.write_path
    except BaseException:
        out.abort()
        raise
    out.commit()


def _no_room(exc: BaseException) -> bool:
    if isinstance(exc, OSError) and exc.errno in _NO_ROOM:
        return True
    text = str(exc).lower()
    return any(w in text for w in ("errno = 28", "errno = 27", "errno = 122", "no space left",
                                   "file too large", "disk quota"))


def _copy_attrs(src, dst) -> None:
    """Every attribute of ``src`` on ``dst``, with its stored type and shape (HDF5's own
    calls: the high-level ones cost twice as much, a close of a short run's file mostly)."""
    def one(name: bytes, *_) -> None:
        aid = h5py.h5a.open(src.id, name)
        value = np.empty(aid.shape, dtype=aid.dtype)
        aid.read(value)
        h5py.h5a.create(dst.id, name, aid.get_type(), aid.get_space()).write(value)

    h5py.h5a.iterate(src.id, one)


def _deflate_chunk(raw: bytes, itemsize: int, level: int) -> tuple[int, bytes]:
    """One chunk as HDF5's shuffle then deflate filters store it: (filter mask, bytes). The
    shuffle puts the first byte of every value first, then every second byte, ... (HDF5's
    H5Z_filter_shuffle); deflate is zlib's format, as H5Z_filter_deflate writes it. A chunk
    that does not shrink is stored as it is, both filters skipped (mask 0b11)."""
    data = raw
    if itemsize > 1:
        data = np.frombuffer(raw, np.uint8).reshape(-1, itemsize).T.tobytes()
    packed = zlib.compress(data, level)
    return (0, packed) if len(packed) < len(raw) else (0b11, raw)


def _copy_packed_lines(src: h5py.File, obj: h5py.Dataset, dg: h5py.Group, kind: str,
                       opts: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Store the received bytes ``obj`` (``wire/rx_bytes``) as the bytes no stream row
    regenerates plus where each regenerated line goes (:func:`_pack_lines`); returns what
    it wrote (``rx_rest``, ``rx_lines_at``, ``rx_lines_row``; the file then has format
    version 2), or None when no line regenerates."""
    packed = _pack_lines(src, obj)   # read a block at a time
    if packed is None:
        return None
    rest, at, row, spec = packed
    chunk = obj.chunks[0]
    for name, data, rows, unit in (("rx_rest", rest, chunk, "byte"),
                                   ("rx_lines_at", at, STREAM_CHUNK, "byte"),
                                   ("rx_lines_row", row, STREAM_CHUNK, "1")):
        ds = dg.create_dataset(name, data=data, maxshape=(None,), chunks=(rows,),
                               compression=kind, shuffle=True, **opts)
        ds.attrs["units"] = unit
    dg["rx_rest"].attrs["description"] = (
        "the received bytes no stream row regenerates, in order (the sample lines named by "
        "rx_lines_at / rx_lines_row go back between them)")
    dg["rx_lines_at"].attrs["description"] = "offset in rx_rest where each sample line goes"
    dg["rx_lines_row"].attrs["description"] = "the stream row each sample line is written from"
    dg.attrs["rx_lines"] = json.dumps(spec)
    dg.file.attrs["format_version"] = WIRE_LINES_VERSION
    return rest, at, row


#: Chunks compressed and written at a time (8 MB of a stream's column).
_CHUNK_BATCH = 64
#: A stream column's chunks in the compressed copy: this many recorded ones (4,096 rows) each,
#: 16,384 rows: deflate finds more to share in a longer chunk (141.4 -> 137.4 bytes per sample
#: of the lvpcc joint's streams; docs/format.md, "Compression").
_STREAM_GROUPING = 4


def _deflate_chunks(raws: list[bytes], itemsize: int, level: int) -> list[tuple[int, bytes]]:
    return [_deflate_chunk(raw, itemsize, level) for raw in raws]


def compress_copy(src: h5py.File, dst: h5py.File, setting: tuple[str, int | None],
                  threads: int | None = None, lines: bool | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Copy every group, dataset and attribute of ``src`` into the empty ``dst``, each
    chunked numeric dataset compressed with ``setting`` (``("gzip", LEVEL)``: the byte
    shuffle then deflate; ``("lzf", None)`` for comparison) and the same chunks, shape and
    types; any other dataset (the event log's text) copied as it is.

    Deflate is done here, chunk by chunk, in ``threads`` threads (default: one per CPU, at
    most 4; zlib releases the GIL), and each chunk written as HDF5 stores it
    (``write_direct_chunk``); HDF5 reads it back with its own filters.

    With ``lines`` (default :data:`WIRE_LINES`), the received sample lines that the
    streams' rows regenerate bit for bit are stored as those rows (``wire/rx_rest``,
    ``rx_lines_at``, ``rx_lines_row``, format version 2; docs/format.md, "wire"), and
    :func:`wire_bytes` rebuilds the bytes. Returns what ``wire/rx_rest``, ``rx_lines_at``
    and ``rx_lines_row`` were written with (for :func:`same_content`), None if not packed.
    """
    kind, level = setting
    lines = WIRE_LINES if lines is None else lines
    threads = threads or max(1, min(4, os.cpu_count() or 1))
    pool = None   # started for the first dataset with chunks enough to share (a short
    #               run's file has none: no thread is started for it)

    def deflate(raws: list[bytes], size: int) -> list[tuple[int, bytes]]:
        nonlocal pool
        if threads < 2 or len(raws) < 2 * threads:
            return _deflate_chunks(raws, size, level)
        if pool is None:
            from concurrent.futures import ThreadPoolExecutor

            pool = ThreadPoolExecutor(threads)
        share = -(-len(raws) // threads)
        parts = [raws[i:i + share] for i in range(0, len(raws), share)]
        return [c for part in pool.map(_deflate_chunks, parts, [size] * len(parts),
                                       [level] * len(parts)) for c in part]

    opts = {} if level is None else {"compression_opts": level}

    def copy(sg: h5py.Group, dg: h5py.Group) -> None:
        _copy_attrs(sg, dg)
        stream = _s(sg.attrs.get("kind", "")) == "stream"
        for name in sg:
            obj = sg[name]
            if isinstance(obj, h5py.Group):
                copy(obj, dg.create_group(name))
                continue
            if obj.chunks is None or obj.dtype.kind not in "uif" or obj.ndim != 1:
                sg.copy(obj, dg, name=name)
                continue
            if lines and sg.name == "/wire" and name == "rx_bytes":
                wrote.append(_copy_packed_lines(src, obj, dg, kind, opts))
                if wrote[-1] is not None:
                    continue
            rows = obj.chunks[0]
            # a stream column longer than one recorded chunk: four of them in each (one that
            # fits in one keeps it: no chunk of padding to deflate)
            group = (_STREAM_GROUPING if stream and rows == STREAM_CHUNK
                     and obj.shape[0] > rows else 1)
            ds = dg.create_dataset(name, shape=obj.shape, maxshape=obj.maxshape,
                                   dtype=obj.dtype, chunks=(rows * group,), compression=kind,
                                   shuffle=True, **opts)
            _copy_attrs(obj, ds)
            if kind != "gzip" or obj.id.get_create_plist().get_nfilters():
                # HDF5's own filters (lzf; or a source already filtered: its stored chunks
                # are not the values)
                step = obj.chunks[0] * _CHUNK_BATCH
                for lo in range(0, obj.shape[0], step):
                    ds[lo:lo + step] = obj[lo:lo + step]
                continue
            # Each stored chunk: ``group`` recorded chunks one after the other (an unallocated
            # one reads as zeros, HDF5's fill value: the comparison after the copy checks)
            sid = obj.id
            have = {sid.get_chunk_info(i).chunk_offset[0] for i in range(sid.get_num_chunks())}
            blank = bytes(rows * obj.dtype.itemsize)
            starts = range(0, obj.shape[0], rows * group)
            for lo in range(0, len(starts), _CHUNK_BATCH):
                batch = starts[lo:lo + _CHUNK_BATCH]
                raws = [b"".join(sid.read_direct_chunk((at,))[1] if at in have else blank
                                 for at in range(start, start + rows * group, rows))
                        for start in batch]
                for start, (mask, data) in zip(batch, deflate(raws, obj.dtype.itemsize),
                                               strict=True):
                    ds.id.write_direct_chunk((start,), data, mask)

    wrote: list = []
    try:
        copy(src, dst)
    finally:
        if pool is not None:
            pool.shutdown()
    return next((w for w in wrote if w is not None), None)


# --- the wire's sample lines, stored once -------------------------------------------------
#: Format version of a file whose wire stores sample lines as the rows they were decoded from
#: (``wire/rx_rest``, ``rx_lines_at``, ``rx_lines_row``; docs/format.md, "wire"). Written by
#: the compressed copy at close, and only then: every other file is version 1.
WIRE_LINES_VERSION = 2
#: Whether the copy at close stores the wire's regenerable sample lines as rows (the default;
#: False keeps every received byte as it is, the version-1 layout).
WIRE_LINES = True
_NUMBER_FIELD = re.compile(rb"-?[0-9]+(?:\.([0-9]{1,17}))?")
_FIELD_FORMAT = re.compile(r"%d|%\.(?:[0-9]|1[0-7])f")   # 0 to 17 decimals
_WIRE_BLOCK = 1 << 22        # received bytes examined at a time while packing
_LINE_BLOCK = 1 << 15        # lines regenerated at a time
_COUNTER_WRAP = 1 << 32      # the board's sequence number and microsecond clock (protocol.md)


def _field_formats(payload: bytes) -> list[str] | None:
    """The printf format of each field of one sample line's payload (``D`` and its fields,
    no check): ``%d`` for a whole number, ``%.Nf`` for N decimals; None for anything else (an
    exponent, a sign, ``nan``: such lines are kept as they are)."""
    formats = []
    for text in payload[1:].split(b","):
        m = _NUMBER_FIELD.fullmatch(text)
        if m is None:
            return None
        formats.append("%d" if m.group(1) is None else f"%.{len(m.group(1))}f")
    if len(formats) < 2 or formats[:2] != ["%d", "%d"]:
        return None
    return formats


_HEX = np.frombuffer(b"0123456789ABCDEF", dtype=np.uint8)
_POW10 = 10 ** np.arange(19, dtype=np.int64)


#: The four ASCII digits of 0 .. 9999, a row each (computed whole: a Python loop over the
#: 10,000 numbers was ~5 ms of every command's start that imports the store, issue 23).
_QUADS = (np.arange(10000)[:, None] // np.array([1000, 100, 10, 1]) % 10
          + ord("0")).astype(np.uint8)


def _digits(a: np.ndarray, width: int, pad: bool) -> np.ndarray:
    """(n, width) ASCII digits of the non-negative ints ``a`` (below 10**width); with
    ``pad``, the leading zeros (all but the last digit) replaced by 0 bytes (removed by
    :func:`_compact`)."""
    groups = -(-width // 4)
    out = np.empty((len(a), 4 * groups), dtype=np.uint8)
    rest = a.astype(np.int32) if width <= 9 else a   # int32 arithmetic is the faster
    for g in range(groups - 1, 0, -1):
        rest, low = np.divmod(rest, 10000)
        out[:, 4 * g:4 * g + 4] = _QUADS[low]
    out[:, :4] = _QUADS[rest]   # below 10**4 by now
    out = out[:, 4 * groups - width:]
    if pad and width > 1:
        seen = out != ord("0")
        seen[:, -1] = True
        out[~np.logical_or.accumulate(seen, axis=1)] = 0
    return out


def _compact(table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows of a 0-padded byte table, the 0s removed: (all bytes, each row's end)."""
    keep = table != 0
    return table[keep], np.cumsum(np.count_nonzero(keep, axis=1))


class _LineSource:
    """Regenerates sample lines from stream rows (docs/format.md, "wire"): ``D``, then
    comma-separated fields: the row's sequence number modulo 2**32, its board time in whole
    microseconds (``rint(board_time * 1e6)``) modulo 2**32, then each channel's value ``x``
    with the field's D decimals (``%.Df``; ``%d``: none, no point), written from the whole
    number ``k = rint(x * 10**D)`` (IEEE double, ties to even): ``-`` when ``x`` has its sign
    bit set, ``|k| // 10**D``, then ``.`` and ``|k| % 10**D`` in D digits; then, with
    ``check``, ``*`` and the payload's CRC-16/CCITT-FALSE in four upper-case hex digits; then
    a newline. Built with numpy for a block of rows at a time (only the CRC is per line)."""

    def __init__(self, columns: list[h5py.Dataset], formats: list[str], check: bool):
        if len(columns) != len(formats) or len(formats) < 2 \
                or any(_FIELD_FORMAT.fullmatch(f) is None for f in formats) \
                or formats[:2] != ["%d", "%d"]:
            raise ValueError("unusable sample-line format")
        self.columns = columns
        self.rows = min(int(c.shape[0]) for c in columns)
        self.places = [0 if f == "%d" else int(f[2:-1]) for f in formats]
        self.points = [p > 0 for p in self.places]
        self.check = check

    def block(self, rows: np.ndarray) -> tuple[bytes, np.ndarray, np.ndarray]:
        """The lines of ``rows``, newlines included, one after another: (bytes, each line's
        end, whether each row has a line: False where a value is not finite or too large to
        write, its line then meaningless)."""
        rows = np.asarray(rows, dtype=np.int64)
        n = len(rows)
        if not n:
            return b"", np.empty(0, np.int64), np.empty(0, bool)
        lo, hi = int(rows.min()), int(rows.max()) + 1
        if lo < 0 or hi > self.rows:
            raise ValueError("a sample line names a row the streams do not have")
        at = rows - lo
        good = np.ones(n, dtype=bool)
        parts = [np.full((n, 1), ord("D"), dtype=np.uint8)]
        for j, (col, places, point) in enumerate(zip(self.columns, self.places, self.points,
                                                     strict=True)):
            x = np.asarray(col[lo:hi])[at]
            if j == 0:
                k = x.astype(np.int64) % _COUNTER_WRAP
                neg = np.zeros(n, dtype=bool)
            else:
                x = x.astype(np.float64)
                scale = 1e6 if j == 1 else 10.0 ** places
                with np.errstate(invalid="ignore", over="ignore"):
                    whole = np.rint(x * scale)
                    fine = np.abs(whole) < 2.0**53
                good &= fine
                k = np.abs(np.where(fine, whole, 0.0)).astype(np.int64)
                if j == 1:
                    k %= _COUNTER_WRAP
                    neg = np.zeros(n, dtype=bool)
                else:
                    neg = np.signbit(x)
            if j:
                parts.append(np.full((n, 1), ord(","), dtype=np.uint8))
            if neg.any():
                parts.append(np.where(neg, ord("-"), 0).astype(np.uint8)[:, None])
            ip = k // _POW10[places] if point else k
            width = max(1, len(str(int(ip.max()))))
            parts.append(_digits(ip, width, pad=True))
            if point:
                parts.append(np.full((n, 1), ord("."), dtype=np.uint8))
                parts.append(_digits(k % _POW10[places], places, pad=False))
        padded = np.concatenate(parts, axis=1)
        payload, ends = _compact(padded)
        if self.check:
            data = payload.tobytes()
            crc, starts = binascii.crc_hqx, np.r_[0, ends[:-1]].tolist()
            sums = np.fromiter((crc(data[s:e], 0xFFFF)
                                for s, e in zip(starts, ends.tolist(), strict=True)),
                               dtype=np.int64, count=n)
            tail = np.empty((n, 6), dtype=np.uint8)
            tail[:, 0] = ord("*")
            for p in range(4):
                tail[:, 1 + p] = _HEX[(sums >> (12 - 4 * p)) & 15]
        else:
            tail = np.empty((n, 1), dtype=np.uint8)
        tail[:, -1] = ord("\n")
        out, out_ends = _compact(np.concatenate([padded, tail], axis=1))
        return out.tobytes(), out_ends, good

    def lines(self, rows: np.ndarray) -> list[bytes | None]:
        """The line of each row without its newline (None where it has none)."""
        data, ends, good = self.block(rows)
        starts = np.r_[0, ends[:-1]].tolist()
        return [data[s:e - 1] if ok else None
                for s, e, ok in zip(starts, ends.tolist(), good.tolist(), strict=True)]


def _line_columns(f: h5py.File, n_fields: int) -> list[str] | None:
    """The datasets a sample line's fields come from, by path: ``samples/seq``,
    ``samples/board_time``, then each channel the board declared (``channel_units``, in its
    order) in the stream group that holds it row for row with ``samples``; None when a
    channel is in none of them or the count differs from the line's fields."""
    try:
        declared = list(json.loads(_s(f.attrs.get("channel_units", "{}"))))
    except (ValueError, TypeError):
        return None
    if len(declared) + 2 != n_fields or "samples" not in f:
        return None
    where: dict[str, str] = {}
    for group in ("samples", "truth", "simulator"):
        if group not in f or not isinstance(f[group], h5py.Group):
            continue
        g = f[group]
        if group != "samples" and _s(g.attrs.get("clock", "samples")) != "samples":
            continue
        try:
            names = json.loads(_s(g.attrs.get("channels", "[]")))
        except (ValueError, TypeError):
            continue
        for name in names:
            if isinstance(name, str) and name in g:
                where.setdefault(name, f"{group}/{name}")
    if any(name not in where for name in declared):
        return None
    return ["samples/seq", "samples/board_time", *(where[name] for name in declared)]


def _first_formats(data: np.ndarray) -> tuple[list[str], bool] | None:
    """The field formats and check of the first checked sample line of the received bytes
    (or, with no check on any line, the first sample line)."""
    head = data[:1 << 20].tobytes()
    plain = None
    for line in head.split(b"\n")[:-1]:
        if line[:1] != b"D":
            continue
        star = len(line) - 5
        if star > 0 and line[star:star + 1] == b"*":
            payload = line[:star]
            if line[star + 1:] == b"%04X" % binascii.crc_hqx(payload, 0xFFFF):
                formats = _field_formats(payload)
                if formats is not None:
                    return formats, True
        elif plain is None and b"*" not in line:
            plain = _field_formats(line)
    return (plain, False) if plain is not None else None


def _pack_lines(src: h5py.File, data: h5py.Dataset | np.ndarray):
    """Split the received bytes into what the streams regenerate and the rest.

    Returns None when no line regenerates; else ``(rest, at, row, spec)``: ``rest`` the bytes
    kept as they are (every line that does not come back bit for bit from its row, every
    non-sample line, a cut last line), ``at[i]`` the offset in ``rest`` where the ``i``-th
    regenerated line (and its newline) goes back, ``row[i]`` the stream row it comes from,
    ``spec`` the wire group's ``rx_lines`` attribute."""
    found = _first_formats(data)
    if found is None:
        return None
    formats, check = found
    paths = _line_columns(src, len(formats))
    if paths is None:
        return None
    try:
        source = _LineSource([src[p] for p in paths], formats, check)
    except (ValueError, KeyError):
        return None
    seq = np.asarray(src["samples/seq"][:source.rows], dtype=np.int64) % _COUNTER_WRAP
    order = np.argsort(seq, kind="stable")
    sorted_seq = seq[order]
    rest: list[bytes] = []
    rest_len = 0
    ats: list[np.ndarray] = []
    rows_out: list[np.ndarray] = []
    carry = b""
    total = len(data)
    for lo in range(0, total, _WIRE_BLOCK):
        block = carry + data[lo:lo + _WIRE_BLOCK].tobytes()
        lines = block.split(b"\n")
        carry = lines.pop()  # after the last newline: the next block's start (or the tail)
        cand, wanted = [], []
        for i, line in enumerate(lines):
            if line[:1] == b"D":
                comma = line.find(b",", 1)
                text = line[1:comma]
                if 0 < len(text) <= 10 and text.isdigit():
                    cand.append(i)
                    wanted.append(int(text))
        match = np.zeros(len(lines), dtype=np.int64) - 1
        if cand and len(order):
            wanted_a = np.asarray(wanted, dtype=np.int64)
            pos = np.minimum(np.searchsorted(sorted_seq, wanted_a), len(order) - 1)
            hit = sorted_seq[pos] == wanted_a
            cand_a = np.asarray(cand)[hit]
            rows = order[pos[hit]]
            for start in range(0, len(rows), _LINE_BLOCK):
                part = rows[start:start + _LINE_BLOCK]
                which = cand_a[start:start + _LINE_BLOCK]
                made, ends, good = source.block(part)
                if good.all() and made == b"\n".join([lines[i] for i in which.tolist()]) \
                        + b"\n":
                    match[which] = part   # every line of the block, in one comparison
                    continue
                starts = np.r_[0, ends[:-1]].tolist()
                for i, row, a, b, ok in zip(which.tolist(), part.tolist(), starts,
                                            ends.tolist(), good.tolist(), strict=True):
                    if ok and made[a:b - 1] == lines[i]:
                        match[i] = row
        keep: list[bytes] = []
        at_block: list[int] = []
        row_block: list[int] = []
        for line, row in zip(lines, match.tolist(), strict=True):
            if row >= 0:
                if keep:
                    chunk = b"".join(keep)
                    rest.append(chunk)
                    rest_len += len(chunk)
                    keep = []
                at_block.append(rest_len)
                row_block.append(row)
            else:
                keep.append(line + b"\n")
        if keep:
            chunk = b"".join(keep)
            rest.append(chunk)
            rest_len += len(chunk)
        ats.append(np.asarray(at_block, dtype=np.int64))
        rows_out.append(np.asarray(row_block, dtype=np.int64))
    if carry:
        rest.append(carry)
    at = np.concatenate(ats) if ats else np.empty(0, np.int64)
    if not len(at):
        return None
    spec = {"prefix": "D", "fields": formats, "check": "crc16-ccitt" if check else "none",
            "columns": paths}
    return (np.frombuffer(b"".join(rest), dtype=np.uint8), at, np.concatenate(rows_out), spec)


def wire_lines_spec(w: h5py.Group, direction: str = "rx") -> dict | None:
    """The ``<direction>_lines`` attribute of a wire group (what regenerates its sample
    lines), or None when the direction stores every byte (``<direction>_bytes``)."""
    text = w.attrs.get(f"{direction}_lines")
    if text is None:
        return None
    try:
        spec = json.loads(_s(text))
    except (ValueError, TypeError):
        raise ValueError(f"wire/{direction}_lines is not JSON") from None
    if not isinstance(spec, dict) or spec.get("prefix") != "D" \
            or spec.get("check") not in ("crc16-ccitt", "none") \
            or not isinstance(spec.get("fields"), list) \
            or not isinstance(spec.get("columns"), list) \
            or not all(isinstance(c, str) for c in spec["columns"]):
        raise ValueError(f"wire/{direction}_lines does not describe sample lines")
    return spec


def wire_bytes(f: h5py.File, direction: str = "rx", streams: h5py.File | None = None) -> bytes:
    """Every byte one direction of a session's wire carried, in order: ``<dir>_bytes`` as
    stored, or (a file of format version 2) the bytes kept in ``<dir>_rest`` with each sample
    line regenerated from its stream row where ``<dir>_lines_at`` puts it back (the rows
    read from ``streams`` if given: a file with the same streams). Raises ValueError for a
    wire record that does not hold together (a damaged or crafted file)."""
    w = f["wire"]
    spec = wire_lines_spec(w, direction)
    if spec is None:
        return w[f"{direction}_bytes"][:].tobytes()
    rest = w[f"{direction}_rest"][:].tobytes()
    at = np.asarray(w[f"{direction}_lines_at"][:], dtype=np.int64)
    rows = np.asarray(w[f"{direction}_lines_row"][:], dtype=np.int64)
    if len(at) != len(rows) or (len(at) and (at[0] < 0 or at[-1] > len(rest)
                                             or np.any(np.diff(at) < 0))):
        raise ValueError(f"wire/{direction}_lines_at does not fit wire/{direction}_rest")
    try:
        columns = [(f if streams is None else streams)[p] for p in spec["columns"]]
    except KeyError as exc:
        raise ValueError(f"wire/{direction}_lines names a dataset the file lacks "
                         f"({exc})") from None
    if not all(isinstance(c, h5py.Dataset) and c.ndim == 1 and c.dtype.kind in "fiu"
               for c in columns):
        raise ValueError(f"wire/{direction}_lines names a dataset that is not a column")
    source = _LineSource(columns, [str(x) for x in spec["fields"]], spec["check"] != "none")
    parts: list[bytes] = []
    prev = 0
    for lo in range(0, len(rows), _LINE_BLOCK):
        data, ends, good = source.block(rows[lo:lo + _LINE_BLOCK])
        if not good.all():
            raise ValueError(f"wire/{direction}_lines names a row with no line")
        offsets = at[lo:lo + _LINE_BLOCK]
        starts = np.r_[0, ends[:-1]]
        # Lines going back at the same offset of the rest are one run of the block's bytes
        first = np.flatnonzero(np.r_[True, offsets[1:] != offsets[:-1]])
        for i, j in zip(first.tolist(), np.r_[first[1:], len(offsets)].tolist(), strict=True):
            offset = int(offsets[i])
            if offset > prev:
                parts.append(rest[prev:offset])
                prev = offset
            parts.append(data[starts[i]:ends[j - 1]])
    parts.append(rest[prev:])
    return b"".join(parts)


def same_content(a: h5py.Group, b: h5py.Group, attrs: bool = True,
                 packed: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> bool:
    """Whether two files (or groups) hold the same groups and datasets (values bit for bit,
    NaN payloads included, shapes and types) and, with ``attrs``, the same attributes (values
    and types; without, the same names), whatever their storage. A wire whose sample lines
    are stored as rows (in either) is compared by the bytes it carried (:func:`wire_bytes`),
    or, given ``packed`` (what :func:`compress_copy` wrote into ``b``), by ``b``'s
    ``rx_rest``, ``rx_lines_at`` and ``rx_lines_row`` against it, bit for bit (the bytes
    they rebuild were compared line by line when they were made); its ``rx_lines``
    attribute and the file's ``format_version`` are then not compared."""
    names_a, names_b = _plain_names(a), _plain_names(b)
    if names_a != names_b or not _same_attrs(a, b, attrs, _packed(a) or _packed(b)):
        return False
    if packed is not None and _packed(b):
        if not all(np.array_equal(b[name][()], want)
                   for name, want in zip(_PACKED, packed, strict=True)):
            return False
    elif _packed(a) or _packed(b):
        try:   # the rows from one file (the streams of both are compared bit for bit below)
            if wire_bytes(a.file, "rx") != wire_bytes(b.file, "rx", streams=a.file):
                return False
        except (ValueError, KeyError):
            return False
    for name in names_a:
        if name == "rx_bytes" and (_packed(a) or _packed(b)):
            continue
        x = a[name]
        y = b[name]
        if isinstance(x, h5py.Group) or isinstance(y, h5py.Group):
            if not (isinstance(x, h5py.Group) and isinstance(y, h5py.Group)
                    and same_content(x, y, attrs, packed)):
                return False
            continue
        if x.dtype != y.dtype or x.shape != y.shape or not _same_attrs(x, y, attrs):
            return False
        if not x.shape:
            if not np.array_equal(np.asarray(x[()]), np.asarray(y[()])):
                return False
            continue
        step = (x.chunks[0] if x.chunks else 1 << 16) * 64
        for lo in range(0, x.shape[0], step):
            u, v = x[lo:lo + step], y[lo:lo + step]
            if u.dtype.kind in "uif":
                u, v = u.view(np.uint8), v.view(np.uint8)
            if not np.array_equal(u, v):
                return False
    return True


_PACKED = ("rx_rest", "rx_lines_at", "rx_lines_row")


def _packed(g) -> bool:
    """Whether ``g`` is a wire group storing its received sample lines as rows."""
    return isinstance(g, h5py.Group) and g.name == "/wire" and "rx_lines" in g.attrs


def _plain_names(g) -> set[str]:
    """The member names of ``g``, a packed wire's datasets counted as the ``rx_bytes`` they
    stand for."""
    names = set(g)
    if _packed(g):
        names = (names - set(_PACKED)) | {"rx_bytes"}
    return names


def _same_attrs(a, b, values: bool = True, packed: bool = False) -> bool:
    skip = set()
    if packed:
        skip = {"rx_lines"}
    elif isinstance(a, h5py.File) and isinstance(b, h5py.File) and \
            ("wire" in a and _packed(a["wire"]) or "wire" in b and _packed(b["wire"])):
        skip = {"format_version"}
    keys_a, keys_b = set(a.attrs) - skip, set(b.attrs) - skip
    if not values:
        return keys_a == keys_b
    if keys_a != keys_b:
        return False
    return all(a.attrs.get_id(k).dtype == b.attrs.get_id(k).dtype
               and np.array_equal(np.asarray(a.attrs[k]), np.asarray(b.attrs[k]))
               for k in keys_a)


def _chunk_bytes(ds) -> tuple[int, int]:
    """(rows per chunk, bytes per row) of a 1-D chunked dataset (fixed at creation), kept on
    the dataset object after the first look (h5py's properties cost a call into HDF5 each)."""
    known = getattr(ds, "_softlab_chunk_bytes", None)
    if known is None:
        known = (ds.chunks[0], ds.dtype.itemsize)
        ds._softlab_chunk_bytes = known
    return known


class SessionWriter:
    """Creates a session file and appends to it. Use as a context manager or call close().

    The file is written as ``NAME.h5.part`` beside ``path`` (locked against every other softlab
    process) and renamed to ``path`` by :meth:`close`, whatever the exit status. A writer killed
    with SIGKILL leaves the partial file, which every reader opens as an incomplete run. Disk
    space is reserved ahead of every write (``posix_fallocate``): when the disk (or the
    process's file-size limit) has no more room, :class:`~softlab.errors.DiskFull` is raised
    before HDF5 writes anything, and the file closes with everything written until then.
    Recorded uncompressed; :meth:`close` then compresses it (:data:`COMPRESSION`), keeping the
    uncompressed file if that fails (:attr:`compressed` says which).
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
        #: After close: whether the file was compressed (False: kept as recorded).
        self.compressed = False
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
            self.file = h5py.File(self._out.write_path, "w", locking=False)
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
        except BaseException:  # a stop while HDF5 makes the file (as a SystemError where it
            if hasattr(self, "file"):   # lands in h5py's Cython): nothing recorded, none left
                with contextlib.suppress(Exception):
                    self.file.close()
            self._closed = True
            self._out.abort()
            raise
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
        a["format_version"] = 1  # the recorded layout; the copy at close may write 2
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
        # Uncompressed while recording: a chunk keeps its place in the file as it fills, so a
        # kill leaves every flushed row where the file's index says it is. close() compresses.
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
        """Rows at the end of a 1-D dataset: one extent change and one write.

        Numbers go through HDF5's own calls (``H5Dset_extent``, ``H5Dwrite`` of a hyperslab),
        without h5py's slicing machinery (most of a small append's time); strings through
        h5py's, which converts them.
        """
        values = np.asarray(values)
        n = len(values)
        if n == 0:
            return
        dsid = ds.id
        start = dsid.shape[0]
        dsid.set_extent((start + n,))
        dtype = dsid.dtype
        if dtype.kind not in "uif" or values.ndim != 1:
            ds[start:] = values
            return
        data = np.ascontiguousarray(values, dtype=dtype)
        space = dsid.get_space()
        space.select_hyperslab((start,), (n,))
        dsid.write(h5py.h5s.create_simple((n,)), space, data)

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
        chunk, itemsize = _chunk_bytes(ds)
        n = ds.id.shape[0]
        new_chunks = -(-(n + rows) // chunk) - (-(-n // chunk))
        return new_chunks * chunk * itemsize

    def _pending_bytes(self) -> int:
        """Bytes the queued rows and wire chunks can take on disk, besides metadata."""
        total = 0
        for group, parts in self._pending.items():
            if parts:
                rows = sum(len(next(iter(p.values()))) for p in parts)
                total += sum(self._growth(ds, rows) for ds in self._datasets[group])
        if self.wire:
            w = self._group("wire")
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
                w = self._group("wire")
                for d, chunks in self._wire_pending.items():
                    if not chunks:
                        continue
                    data = np.frombuffer(b"".join(c for _, c in chunks), dtype=np.uint8)
                    ends = w[f"{d}_bytes"].id.shape[0] + np.cumsum([len(c) for _, c in chunks])
                    self._append(w[f"{d}_bytes"], data)
                    self._append(w[f"{d}_t"], np.array([t for t, _ in chunks]))
                    self._append(w[f"{d}_end"], ends)
                    chunks.clear()
        self._last_write = time.monotonic()

    def event(self, t: float, kind: str, **detail: Any) -> None:
        text = json.dumps(detail, default=str)
        with self._writing(4 * len(text) + 65536):
            ev = self._group("events")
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
        """The link's counts as the file's ``lost`` and ``corrupt`` (written when they change:
        the file is created with 0 and 0)."""
        counts = (int(lost), int(corrupt))
        if counts == getattr(self, "_counts_written", (0, 0)):
            return
        with self._writing(4096):
            self.file.attrs["lost"], self.file.attrs["corrupt"] = counts
        self._counts_written = counts

    def _group(self, name: str) -> dict:
        """The datasets of the ``wire`` or ``events`` group by name, looked up once."""
        cache = self.__dict__.setdefault("_group_datasets", {})
        if name not in cache:
            g = self.file[name]
            cache[name] = {key: g[key] for key in g}
        return cache[name]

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
            stop = None
            try:
                if COMPRESSION is not None and not self._broken:
                    self._compress(COMPRESSION)
            except KeyboardInterrupt as exc:  # a stop signal while compressing: the file
                stop = exc                    # is published uncompressed, then the stop
            self._out.commit()
            if stop is not None:
                raise stop

    def _compress(self, setting: tuple[str, int | None]) -> None:
        """Swap the closed, uncompressed partial file for a compressed copy (docs/format.md,
        "Compression"). The copy is written beside it, read back and compared with it whole,
        and renamed over the partial file in one step; if anything fails (a full disk, a
        signal), the copy is removed and the uncompressed file is kept as it is."""
        temp, fd = self._out.sibling()
        copy_path = f"/proc/self/fd/{fd}" if os.path.isdir("/proc/self/fd") else temp
        try:
            with h5py.File(self._out.write_path, "r", locking=False) as src:
                with h5py.File(copy_path, "w", locking=False) as dst:
                    packed = compress_copy(src, dst, setting)
                # Every value read back through HDF5's filters (the copy reopened: nothing
                # from the chunk cache) and compared, bit for bit, the wire's sample lines
                # stored as rows by what was written (each line was compared with the
                # received bytes when it was made); the attributes by name (their values
                # and types: tests/test_compression.py)
                with h5py.File(copy_path, "r", locking=False) as dst:
                    if not same_content(src, dst, attrs=False, packed=packed):
                        raise SessionFileError("the compressed copy differs from the file")
            self._out.replace_with(temp, fd)
            self.compressed = True
        except BaseException as exc:
            os.close(fd)
            with contextlib.suppress(OSError):
                temp.unlink()
            if not isinstance(exc, Exception):
                raise  # a stop signal: after the copy is gone

    def _trim(self) -> None:
        """Give back the space reserved beyond the file's end (its superblock's EOF address)."""
        if self._reserved_to:
            self._out.trim_hdf5()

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

    Raises a one-line SessionFileError when neither exists, when it is not a regular file (a
    FIFO or a device is never opened), or when another softlab process is still writing it (it
    is in use, not corrupt).
    """
    path = Path(path)
    part = partial_path(path)
    if not path.exists():
        if not part.exists():
            raise SessionFileError(f"'{path}' does not exist")
        regular_input(part)
        if in_use(part):
            raise SessionFileError(f"'{path}' is in use: another softlab process is writing it "
                                   f"(as '{part}'); it appears when that run ends")
        return part  # a run killed before it could close: read what it wrote
    if path.is_dir():
        raise SessionFileError(f"'{path}' is a directory, not a session file")
    regular_input(path)
    if in_use(path):
        raise SessionFileError(f"'{path}' is in use: another softlab process is writing it; "
                               "read it when that run ends")
    return path


#: A softlab file is shallow: groups nest at most this deep (sessions use 3, estimates 4).
MAX_DEPTH = 16
#: ... and holds at most this many objects (a session holds a few dozen).
MAX_OBJECTS = 100_000
#: Longest name of a group, dataset or attribute (bytes): names become file names on export.
MAX_NAME_BYTES = 128


def _hdf5_message(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text.split("(")[0].strip().rstrip(",") or type(exc).__name__


@dataclass(frozen=True)
class Entry:
    """One object of a checked file, as :func:`check_self_contained` found it."""

    kind: str                      # "group" or "dataset"
    shape: tuple[int, ...] = ()    # a dataset's
    dtype_kind: str = ""           # a dataset's numpy kind: f, i, u, b, S, O, U, V, ...
    oid: Any = field(default=None, compare=False, repr=False)  # a group's low-level id


#: HDF5 type classes as numpy kinds (what the structure checks compare; cheaper than a dtype).
_H5T_KINDS = {h5py.h5t.INTEGER: "i", h5py.h5t.FLOAT: "f", h5py.h5t.STRING: "S",
              h5py.h5t.ENUM: "b", h5py.h5t.BITFIELD: "u"}


def python_attrs(node) -> dict[str, Any]:
    """The attributes of an HDF5 group or dataset as Python values (str, int, float, list)."""
    out = {}
    for key, value in node.attrs.items():
        if isinstance(value, bytes):
            value = value.decode()
        elif isinstance(value, np.generic):
            value = value.item()
        elif isinstance(value, np.ndarray):
            value = value.tolist()
        out[key] = value
    return out


def check_self_contained(f: h5py.File, path: str | os.PathLike) -> dict[str, Entry]:
    """Refuse (one-line SessionFileError) an HDF5 file that is not self-contained or not
    shaped like a softlab file: an external link, a soft link that does not resolve inside the
    file, a dataset stored outside the file (external storage) or made of other datasets
    (virtual), groups nested deeper than :data:`MAX_DEPTH`, more than :data:`MAX_OBJECTS`
    objects, a name longer than :data:`MAX_NAME_BYTES` bytes or with control characters. Every
    link is looked at without being followed; each group is visited once (hard-link cycles
    end). HDF5 errors met on the way (a damaged file) are refused the same way. Returns every
    object reached by hard links, by path (HDF5's low-level calls: a session's few dozen
    objects take about a millisecond)."""
    where = "/"
    index: dict[str, Entry] = {}
    try:
        seen: set[Any] = set()
        stack: list[tuple[Any, str, int]] = [(f.id, "", 0)]
        while stack:
            gid, prefix, depth = stack.pop()
            links: list[tuple[bytes, int]] = []
            gid.links.iterate(lambda name, info, out=links: out.append((name, info.type)),
                              info=True)
            for raw, kind in links:
                name = raw.decode("utf-8", "surrogateescape")
                where = f"{prefix}/{name}" if prefix else name
                _check_name(name, where, path)
                if kind == h5py.h5l.TYPE_EXTERNAL:
                    target = gid.links.get_val(raw)[0].decode("utf-8", "replace")
                    raise SessionFileError(
                        f"'{path}' links '{where}' to another file ('{target}'): softlab "
                        "files are self-contained; not read")
                if kind == h5py.h5l.TYPE_SOFT:
                    target = gid.links.get_val(raw).decode("utf-8", "replace")
                    try:
                        h5py.h5o.open(gid, raw)
                    except (KeyError, RuntimeError, OSError, ValueError):
                        raise SessionFileError(f"'{path}' has a soft link '{where}' to "
                                               f"'{target}', which is not in the file") from None
                    continue  # the object itself is reached through its hard link
                if kind != h5py.h5l.TYPE_HARD:
                    raise SessionFileError(f"'{path}' has a link '{where}' of a kind softlab "
                                           "files never hold (user-defined): not read")
                obj = h5py.h5o.open(gid, raw)
                if len(index) >= MAX_OBJECTS:
                    raise SessionFileError(f"'{path}' holds more than {MAX_OBJECTS:,} objects: "
                                           "not a softlab file")
                h5py.h5a.iterate(obj, lambda a, where=where: _check_name(
                    a.decode("utf-8", "surrogateescape"), f"{where} (attribute)", path))
                if isinstance(obj, h5py.h5d.DatasetID):
                    dcpl = obj.get_create_plist()
                    if dcpl.get_external_count():
                        raise SessionFileError(
                            f"'{path}' stores the data of '{where}' in another file "
                            "(external storage): softlab files are self-contained; not read")
                    if dcpl.get_layout() == h5py.h5d.VIRTUAL:
                        raise SessionFileError(
                            f"'{path}' has a virtual dataset '{where}' (made of other files' "
                            "data): softlab files are self-contained; not read")
                    space = obj.get_space()
                    index[where] = Entry("dataset", tuple(space.get_simple_extent_dims()),
                                         _H5T_KINDS.get(obj.get_type().get_class(), "V"))
                elif isinstance(obj, h5py.h5g.GroupID):
                    key = h5py.h5o.get_info(obj).addr
                    if key in seen:
                        continue
                    seen.add(key)
                    if depth + 1 >= MAX_DEPTH:
                        raise SessionFileError(f"'{path}' nests groups more than {MAX_DEPTH} "
                                               f"deep (at '{where[:80]}...'): not a softlab file")
                    index[where] = Entry("group", oid=obj)
                    stack.append((obj, where, depth + 1))
    except SessionFileError:
        raise
    except (OSError, RuntimeError, KeyError, ValueError, TypeError) as exc:
        raise SessionFileError(f"'{path}' is damaged: HDF5 cannot read '{where[:80]}' "
                               f"({_hdf5_message(exc)})") from None
    return index


def _check_name(name: str, where: str, path) -> None:
    if len(name.encode("utf-8", "surrogateescape")) > MAX_NAME_BYTES:
        raise SessionFileError(f"'{path}' has a name longer than {MAX_NAME_BYTES} bytes "
                               f"('{where[:60]}...'): not a softlab file")
    if any(ord(c) < 32 or ord(c) == 127 for c in name):
        raise SessionFileError(f"'{path}' has a name with control characters "
                               f"({where!r}): not a softlab file")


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
    it closed) opens that file instead. Only a self-contained file is opened
    (:func:`check_self_contained`).
    """
    return _open_checked(path)[0]


def _open_checked(path: str | os.PathLike) -> tuple[h5py.File, dict[str, Entry]]:
    """:func:`open_h5`, with the objects :func:`check_self_contained` found."""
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
        f = h5py.File(path, "r")
    except OSError as exc:
        msg = _hdf5_message(exc)
        if "unable to lock" in str(exc).lower():
            raise SessionFileError(f"'{path}' is in use by another program that is writing "
                                   "it; read it when that program ends") from None
        if path.suffix == PART_SUFFIX and _killed_creating(path):
            raise SessionFileError(f"'{path}' holds no samples: its writer was killed while it "
                                   "created the file, before its first flush") from None
        raise SessionFileError(f"'{path}' is truncated or corrupt: HDF5 cannot open it "
                               f"({msg})") from None
    try:
        index = check_self_contained(f, path)
    except BaseException:
        f.close()
        raise
    return f, index


def _killed_creating(path: Path) -> bool:
    """Whether a partial file's superblock still has the end-of-file address HDF5 gives a new
    file (a few KB: the superblock and the root group), i.e. the writer never reached the
    flush that ends :class:`SessionWriter`'s creation, which comes before any sample."""
    try:
        with open(path, "rb") as f:
            head = f.read(48)
    except OSError:
        return False
    if head[:8] != b"\x89HDF\r\n\x1a\n" or head[8] != 0 or head[13] != 8:
        return False
    return int.from_bytes(head[40:48], "little") <= 4096


def open_h5_update(path: str | os.PathLike) -> h5py.File:
    """Open an existing HDF5 file to add groups to it (a calibration, calibrated lengths, the
    estimates of a copy), or raise a one-line SessionFileError."""
    open_h5(path).close()  # the same checks and messages as reading
    try:
        return h5py.File(path, "r+")
    except OSError as exc:
        raise SessionFileError(f"cannot write '{path}': {exc}") from None


def update_copy(out: PartialOutput, source: str | os.PathLike) -> h5py.File:
    """Copy the HDF5 file ``source`` into the partial file ``out`` and open the copy to add to
    it (the copy is checked like any file read: :func:`check_self_contained`). The copy is
    written through the partial file's own descriptor, never by name."""
    source = readable_path(source)
    try:
        with open(source, "rb") as src, os.fdopen(os.dup(out.fd), "wb") as dst:
            dst.truncate(0)
            shutil.copyfileobj(src, dst, 1 << 20)
            dst.flush()
    except OSError as exc:
        if exc.errno in _NO_ROOM:
            raise DiskFull(f"the disk is full: cannot write '{out.target}'") from None
        raise SessionFileError(f"cannot write '{out.target}': {exc.strerror}") from None
    try:
        f = h5py.File(out.write_path, "r+", locking=False)
    except OSError as exc:
        raise SessionFileError(f"cannot write '{out.target}': {_hdf5_message(exc)}") from None
    try:
        check_self_contained(f, source)
    except BaseException:
        f.close()
        raise
    return f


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
        self.file, index = _open_checked(self.path)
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
            version = self.file.attrs.get("format_version")
            if isinstance(version, bool | np.bool_) or not isinstance(version, int | np.integer):
                raise SessionFileError(f"'{self.path}' has format_version {_show(version)}: "
                                       "not a whole number; not a softlab session")
            if version > FORMAT_VERSION:
                raise SessionFileError(f"'{self.path}' has format version {version}; this "
                                       f"softlab reads up to {FORMAT_VERSION}: upgrade softlab")
            if version < 1:
                raise SessionFileError(f"'{self.path}' has format version {version}: versions "
                                       "start at 1; not a softlab session")
            self._check_structure(index)
        except SessionFileError:
            self.file.close()
            raise
        except (OSError, RuntimeError, KeyError, ValueError, TypeError) as exc:
            self.file.close()
            raise SessionFileError(f"'{self.path}' is damaged: HDF5 cannot read it "
                                   f"({_hdf5_message(exc)})") from None
        except BaseException:
            self.file.close()
            raise

    def _bad(self, what: str) -> SessionFileError:
        return SessionFileError(f"'{self.path}' is not a valid softlab session: {what}")

    def _column(self, index: dict[str, Entry], gpath: str, name: str, kinds: str) -> None:
        entry = index.get(f"{gpath}/{name}")
        if entry is None:
            raise self._bad(f"the stream '{gpath}' lists the channel '{name}' but has no "
                            "such dataset")
        if entry.kind != "dataset":
            raise self._bad(f"'{gpath}/{name}' is a group, not a dataset")
        if len(entry.shape) != 1:
            raise self._bad(f"'{gpath}/{name}' has shape {entry.shape}, not one value per row")
        if entry.dtype_kind not in kinds:
            raise self._bad(f"'{gpath}/{name}' holds values of kind '{entry.dtype_kind}', "
                            "not numbers")

    def _check_structure(self, index: dict[str, Entry]) -> None:
        """The structure every reader relies on (docs/format.md): stream groups, their
        ``channels`` attribute and columns, the event log and the wire bytes."""
        for name in ("samples", "truth", "events", "wire", "estimates"):
            if name in index and index[name].kind != "group":
                raise self._bad(f"'{name}' is a dataset, not a group")
        groups = [(p, h5py.Group(e.oid)) for p, e in index.items() if e.kind == "group"]
        for gpath, g in groups:
            if _s(g.attrs.get("kind", "")) != "stream":
                continue
            if gpath == "events" or gpath == "wire":
                raise self._bad(f"'{gpath}' is marked as a stream; the name is the "
                                f"{'event log' if gpath == 'events' else 'wire record'}'s")
            raw = g.attrs.get("channels")
            try:
                channels = json.loads(_s(raw)) if raw is not None else None
            except ValueError:
                channels = None
            if not isinstance(channels, list) or not all(isinstance(c, str) for c in channels):
                raise self._bad(f"the 'channels' attribute of '{gpath}' is {_show(raw)}, not a "
                                "JSON list of channel names")
            if len(set(channels)) != len(channels):
                raise self._bad(f"the 'channels' attribute of '{gpath}' names a channel twice")
            for name in channels:
                if name in STREAM_INDEX:
                    raise self._bad(f"the stream '{gpath}' lists '{name}' as a channel; it "
                                    "is an index column")
            self._column(index, gpath, "t", "f")
            self._column(index, gpath, "seq", "iu")
            self._column(index, gpath, "board_time", "fiu")
            self._column(index, gpath, "host_time", "fiu")
            for name in channels:
                self._column(index, gpath, name, "fiub")
        if "events" in index:
            for name, kinds in (("t", "fiu"), ("kind", "OSU"), ("detail", "OSU")):
                entry = index.get(f"events/{name}")
                if entry is None or entry.kind != "dataset":
                    raise self._bad(f"the event log has no '{name}' dataset")
                if len(entry.shape) != 1 or entry.dtype_kind not in kinds:
                    raise self._bad(f"the event log's '{name}' has shape {entry.shape} and "
                                    f"kind '{entry.dtype_kind}', not one "
                                    f"{'time' if name == 't' else 'text'} per event")
        for d in ("rx", "tx"):
            for part in ("bytes", "t", "end", "rest", "lines_at", "lines_row"):
                entry = index.get(f"wire/{d}_{part}")
                if entry is not None and (entry.kind != "dataset" or len(entry.shape) != 1
                                          or entry.dtype_kind not in "fiu"):
                    raise self._bad(f"'wire/{d}_{part}' is not a column of numbers")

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
        """The rig stored in the file, parsed once per reader (a frozen :class:`Rig`)."""
        cached = self.__dict__.get("_rig")
        if cached is None:
            from softlab.rigs import rig_from_text

            cached = self._rig = rig_from_text(self.attr("rig", ""),
                                               source=f"{self.path} (stored rig)")
        return cached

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

    def truth_rows(self) -> int:
        """How many of the samples have truth beside them: all of them for a tracker's own
        stream (interpolated, NaN where it has no frames), else the rows both groups hold."""
        n = self.stream_length("samples")
        if not self.has_stream("truth"):
            return 0
        if _s(self.file["truth"].attrs.get("clock", "samples")) == "tracker":
            return n
        return min(n, self.stream_length("truth"))

    def truth_on_samples(self, columns: Iterable[str] | None = None, stop: int | None = None,
                         start: int = 0) -> dict[str, np.ndarray]:
        """Truth channels at the board's sample times (samples ``start`` to ``stop``).

        The one place truth meets the samples. A ``truth`` group kept row for row with the
        samples (a twin's truth on the side: ``clock = "samples"`` or no clock) is sliced; a
        tracker's own stream (``clock = "tracker"``) is interpolated linearly at each sample's
        ``t``, NaN outside the frames' span and across a gap of more than 3 frame periods; its
        frames' times are then the tracker's own clock plus the offset measured over the whole
        run (``clock_offset_s``), where the file has one.
        """
        if not self.has_stream("truth"):
            raise SessionFileError(f"'{self.path}' has no 'truth' stream")
        stored = self.channel_names("truth")
        only_sim = set(self.rig().simulator_truth_names)
        if columns is None:  # what a lab's tracker gives: never a simulator-only channel
            names = [c for c in stored if c not in only_sim]
        else:
            names = list(columns)
            sim = [c for c in names if c in only_sim]
            if sim:
                raise BadInput(f"'{sim[0]}' is a channel only the simulator has (source = "
                               "\"simulator\" in the rig): no analysis reads it; it is for "
                               "scoring in tests")
        n = self.stream_length("samples")
        stop = n if stop is None else min(stop, n)
        if _s(self.file["truth"].attrs.get("clock", "samples")) != "tracker":
            stop = min(stop, self.stream_length("truth"))
            return self.stream("truth", names, start=min(start, stop), stop=stop)
        t = self.file["samples"]["t"][start:stop]
        truth = self.stream("truth", ["t", "board_time", *names])
        offset = self.file["truth"].attrs.get("clock_offset_s", np.nan)
        frame_t = truth["board_time"] + offset if np.isfinite(offset) else truth["t"]
        at = interpolate_frames(frame_t, {k: truth[k] for k in names}, t)
        return {k: at[k] for k in names}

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
        return python_attrs(self.file[path])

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
        try:
            data = wire_bytes(self.file, direction)
        except ValueError as exc:
            raise self._bad(f"its wire record does not hold together: {exc}") from None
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


def copy_with_truth(session: str | os.PathLike, output: str | os.PathLike, t: np.ndarray,
                    frame: np.ndarray, tracker_time: np.ndarray,
                    channels: dict[str, np.ndarray], units: dict[str, str],
                    info: dict[str, Any], *, force: bool = False,
                    inputs: Iterable[str | os.PathLike | None] = ()) -> Path:
    """Write ``output``: a copy of ``session`` whose ``truth`` stream is a tracker's frames
    (``t`` on the session's clock, ``seq`` its frame numbers, ``board_time`` its own clock,
    no host times: a file has none), with ``info`` as the group's attributes. A ``truth`` the
    session already had is kept beside it as ``truth_replaced``. The session is never
    modified; the output appears whole or not at all (:func:`atomic_output`)."""
    import shutil

    source = readable_path(session)
    with atomic_output(output, force=force, inputs=[session, *inputs]) as part:
        shutil.copyfile(source, part)
        try:
            f = h5py.File(part, "r+", locking=False)
        except OSError as exc:
            raise SessionFileError(f"cannot write '{output}': {exc}") from None
        with f:
            if "wire" in f and _packed(f["wire"]):
                # Its lines may come from the truth this replaces: the bytes whole again
                # (unless the streams they came from were already removed by hand: then
                # the wire stays as it is, as unreadable as it was)
                with contextlib.suppress(ValueError):
                    _unpack_lines(f)
            if "truth" in f:
                if "truth_replaced" in f:
                    del f["truth_replaced"]
                f.move("truth", "truth_replaced")
            g = f.create_group("truth")
            g.attrs["kind"] = "stream"
            n = len(t)
            host = np.full(n, np.nan)
            for name, values in (("t", t), ("seq", frame), ("board_time", tracker_time),
                                 ("host_time", host)):
                unit, desc = STREAM_INDEX[name]
                ds = g.create_dataset(name, data=np.asarray(values,
                                                            "i8" if name == "seq" else "f8"),
                                      maxshape=(None,), chunks=(min(max(n, 1), STREAM_CHUNK),))
                ds.attrs["units"] = unit
                ds.attrs["description"] = desc
            for name, values in channels.items():
                ds = g.create_dataset(name, data=np.asarray(values, "f8"), maxshape=(None,),
                                      chunks=(min(max(n, 1), STREAM_CHUNK),))
                ds.attrs["units"] = units.get(name, "")
                ds.attrs["kind"] = "position"
            g.attrs["channels"] = json.dumps(list(channels))
            for key, value in info.items():
                g.attrs[key] = json.dumps(value) if isinstance(value, dict | list) else value
    return Path(output)


def _unpack_lines(f: h5py.File) -> None:
    """Store a packed wire's received bytes whole again (``rx_bytes``, as while recording),
    before a change to the streams its sample lines are regenerated from."""
    w = f["wire"]
    data = np.frombuffer(wire_bytes(f, "rx"), dtype=np.uint8)
    chunk = w["rx_rest"].chunks[0]
    for name in _PACKED:
        del w[name]
    del w.attrs["rx_lines"]
    ds = w.create_dataset("rx_bytes", data=data, maxshape=(None,), chunks=(chunk,),
                          compression="gzip", shuffle=True, compression_opts=1)
    ds.attrs["units"] = "byte"

def interpolate_frames(frame_t: np.ndarray, values: dict[str, np.ndarray], t: np.ndarray,
                       max_gap_periods: float = 3.0) -> dict[str, np.ndarray]:
    """Tracker frames (times ``frame_t``, s) at times ``t`` (s): linear, NaN outside the
    frames' span or inside a gap longer than ``max_gap_periods`` median frame periods. The
    returned dict also has ``t``."""
    frame_t = np.asarray(frame_t, float)
    t = np.asarray(t, float)
    out: dict[str, np.ndarray] = {"t": t}
    keep = np.isfinite(frame_t)
    frame_t = frame_t[keep]
    if len(frame_t) < 2:
        return {**out, **{k: np.full(len(t), np.nan) for k in values}}
    order = np.argsort(frame_t, kind="stable")
    frame_t = frame_t[order]
    period = float(np.median(np.diff(frame_t)))
    right = np.clip(np.searchsorted(frame_t, t), 1, len(frame_t) - 1)
    gap = frame_t[right] - frame_t[right - 1]
    bad = (t < frame_t[0]) | (t > frame_t[-1]) | (gap > max_gap_periods * max(period, 0.0))
    for name, v in values.items():
        v = np.asarray(v, float)[keep][order]
        ok = np.isfinite(v)
        col = (np.interp(t, frame_t[ok], v[ok]) if ok.sum() >= 2
               else np.full(len(t), np.nan))
        col[bad] = np.nan
        out[name] = col
    return out


def _s(value: Any) -> str:
    return value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)


def _show(value: Any) -> str:
    """A short, printable rendering of an attribute value for an error message."""
    text = repr(value.decode("utf-8", "replace") if isinstance(value, bytes) else value)
    return text if len(text) <= 40 else text[:37] + "..."


def _guarded(method):
    """A reader method whose HDF5 errors (a damaged file) become one SessionFileError."""
    import functools

    @functools.wraps(method)
    def run(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except SoftlabError:
            raise
        except (OSError, RuntimeError, KeyError, ValueError, TypeError) as exc:
            raise SessionFileError(f"'{self.path}' is damaged: HDF5 cannot read it "
                                   f"({_hdf5_message(exc)})") from None
    return run


for _name in ("attr", "json_attr", "channel_names", "stream_length", "stream", "stream_groups",
              "attrs", "units", "events", "wire_chunks", "summary", "rig"):
    setattr(SessionReader, _name, _guarded(getattr(SessionReader, _name)))
