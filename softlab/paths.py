"""Output and input paths, checked before anything is opened (no HDF5 here).

The output rule (:func:`check_output`: an existing file needs --force, an input is never an
output, a file another softlab process writes is refused), the partial file's name beside its
target, the inputs a command declares, and what counts as a regular file. :mod:`softlab.store`
writes and reads the files and re-exports these; they live apart so that a command can judge
its options without importing h5py (``softlab record`` imports it while the board boots).
"""

from __future__ import annotations

import fcntl
import os
import stat
from collections.abc import Iterable
from pathlib import Path

from softlab.errors import BadInput, OutputExists, OutputInUse, SessionFileError

#: The partial file beside an output while it is written: ``NAME.h5`` -> ``NAME.h5.part``.
PART_SUFFIX = ".part"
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
    """Whether another softlab writer holds ``path`` (its lock); False if it does not exist.

    Only a regular file (or a link to one) is probed: never a FIFO or a device, whose opening
    can block or act."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):
            return False
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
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


_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_FILE_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
               (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"),
               (stat.S_ISDIR, "a directory"))


def _kind(mode: int) -> str:
    return next((name for test, name in _FILE_KINDS if test(mode)), "not a regular file")


def regular_input(path: str | os.PathLike, what: str = "file") -> Path:
    """``path`` if it is a regular file (a symbolic link to one counts); otherwise a one-line
    SessionFileError. A FIFO or a device is never opened: reading one could block forever."""
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise SessionFileError(f"the {what} '{path}' does not exist") from None
    except OSError as exc:
        raise SessionFileError(f"cannot read the {what} '{path}': {exc.strerror}") from None
    if not stat.S_ISREG(mode):
        raise SessionFileError(f"the {what} '{path}' is {_kind(mode)}, not a regular file: "
                               "softlab reads only regular files")
    return path


def _regular_output(path: Path) -> None:
    """Refuse an existing output name that is neither a regular file nor a symbolic link (a
    link is replaced, never followed): a FIFO, a device node, a socket."""
    try:
        mode = os.lstat(path).st_mode
    except OSError:
        return
    if not (stat.S_ISREG(mode) or stat.S_ISLNK(mode)):
        raise OutputExists(f"'{path}' is {_kind(mode)}, not a regular file: softlab writes only "
                           "regular files (--force never replaces it); choose another name")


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
    longest = _name_max(path.parent)
    if len(os.fsencode(partial_path(path).name)) > longest:
        raise BadInput(f"the output name '{path.name[:40]}...' is too long: with its partial "
                       f"file's '{PART_SUFFIX}' it must fit in {longest} bytes")
    _regular_output(path)
    _regular_output(partial_path(path))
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


def _name_max(folder: Path) -> int:
    """The longest file name the folder's file system takes (bytes; 255 if it does not say)."""
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError):
        return 255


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
