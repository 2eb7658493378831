"""What every command shares: the consoles, the one live progress display, the run summary and
the exit code of a run, the device and rig options, and the declarations of the files a command
reads and writes (:func:`input_argument`, :func:`input_option`, :func:`output_option`). The only
module the commands share."""

from __future__ import annotations

import contextlib
import errno
import inspect
import os
import stat
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape

from softlab.errors import BadInput, SoftlabError


def _narrowed(console: Console, table, width: int):
    """``table`` without its last columns, as many as it takes for the rest to print whole in
    ``width`` (names never cut); the caption says what was left out. None: it fits already, or
    not even its first two columns would."""
    import copy

    from rich.measure import Measurement

    wide = console.options.update_width(10_000)
    if Measurement.get(console, wide, table).maximum <= width or len(table.columns) <= 2:
        return None
    for keep in range(len(table.columns) - 1, 1, -1):
        narrow = copy.copy(table)
        narrow.columns = table.columns[:keep]
        if Measurement.get(console, wide, narrow).maximum <= width:
            left = ", ".join(str(c.header).replace("\n", " ") for c in table.columns[keep:])
            note = f"not shown, for the terminal's width: {left} (widen it, or pipe the output)"
            narrow.caption = f"{table.caption}\n{note}" if table.caption else note
            return narrow
    return None


class _Console(Console):
    """A console whose tables are never cut: piped or logged, a table prints at its natural
    width (every name whole), not at the 80 columns rich assumes; in a narrow terminal it drops
    its last columns (and says which) before it would cut a name."""

    def on_broken_pipe(self) -> None:
        # rich would exit 1; the reader went away (``| head -1``): main() ends quietly with 0.
        raise BrokenPipeError

    def print(self, *objects, **kwargs):
        # No table to size where rich.table was never imported (a short record's lines)
        tables = sys.modules.get("rich.table")
        if tables is None or kwargs.get("width") is not None:
            return super().print(*objects, **kwargs)
        Table = tables.Table  # noqa: N806
        if self.is_terminal:
            objects = tuple((_narrowed(self, o, self.width) or o) if isinstance(o, Table)
                            else o for o in objects)
        else:
            from rich.measure import Measurement

            wide = self.options.update_width(10_000)  # measured unclamped
            widths = [Measurement.get(self, wide, o).maximum for o in objects
                      if isinstance(o, Table)]
            if widths and max(widths) > self.width:
                width, self.width = self.width, max(widths)  # print's width= is capped
                try:
                    return super().print(*objects, **kwargs)
                finally:
                    self.width = width
        return super().print(*objects, **kwargs)


def Table(*args, **kwargs):  # noqa: N802 (rich's class, made through this)
    """A :class:`rich.table.Table`, rich's table module imported with the first one made: a
    command that prints no table never imports it (a short record's start, issue 23)."""
    from rich.table import Table as _Table

    return _Table(*args, **kwargs)


out = _Console(emoji=False)   # a name like "run:smile:.h5" prints as it is
err = _Console(stderr=True, emoji=False)


# --- the output streams ---------------------------------------------------------------------
class OutputStreamError(SoftlabError):
    """Standard output cannot take the results (closed, disk full, an I/O error). Exit 3."""

    exit_code = 3


class _Closed:
    """Standard output as a process without one sees it: every write fails."""

    encoding = "utf-8"
    errors = "replace"

    def write(self, text: str) -> int:
        raise OSError(errno.EBADF, "standard output is closed")

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return False

    def fileno(self) -> int:
        raise OSError(errno.EBADF, "standard output is closed")


class _Guarded:
    """Standard output whose write errors become one line and exit 3 (a broken pipe stays a
    BrokenPipeError: the reader went away, ``softlab rigs | head -1``)."""

    def __init__(self, stream):
        self._stream = stream

    def _failed(self, exc: OSError) -> OutputStreamError:
        return OutputStreamError(f"cannot write the results to standard output "
                                 f"({exc.strerror or exc}): they are lost")

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            raise
        except OSError as exc:
            raise self._failed(exc) from None

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            raise
        except OSError as exc:
            raise self._failed(exc) from None

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def guard_streams() -> None:
    """For the command line: a closed standard output or error is held by /dev/null (so no
    file the command opens gets its number), writing results to a closed or failing standard
    output is one line and exit 3, and text the terminal's encoding cannot show is replaced
    (``PYTHONIOENCODING=ascii``), never an internal error."""
    for fd, name in ((1, "stdout"), (2, "stderr")):
        try:
            os.fstat(fd)
            closed = False
        except OSError:
            closed = True
            null = os.open(os.devnull, os.O_WRONLY)
            if null != fd:
                os.dup2(null, fd)
                os.close(null)
        stream = getattr(sys, name)
        if closed or stream is None:
            stream = _Closed() if name == "stdout" else open(os.devnull, "w")  # noqa: SIM115
        elif hasattr(stream, "reconfigure"):
            try:
                stream.reconfigure(errors="replace")
            except (OSError, ValueError):
                pass
        setattr(sys, name, _Guarded(stream) if name == "stdout" else stream)


def flush_stdout() -> None:
    """The results' last bytes: a failure is an OutputStreamError (exit 3)."""
    sys.stdout.flush()


def _braces(value: str) -> str:
    """Text inside a rich progress column's format string (which str.format() reads)."""
    return value.replace("{", "{{").replace("}", "}}")


def text(value) -> str:
    """A file name, a board's message or any text from outside, safe inside rich markup."""
    return escape(str(value))


def _flags_show_no_value() -> None:
    """Help lists a flag (``--force``, ``--json``) without a value type: typer's rich help
    (0.2x) prints the annotation's type for every option, so a flag read ``--force <bool>``
    and invited ``--force true``, which the parser (rightly) refuses. The one shared place
    every command's help goes through: an option that is a flag has no value to show."""
    from typer.core import TyperOption

    shown = getattr(TyperOption, "display_type_rich", None)
    if shown is None or getattr(shown, "softlab_flags", False):
        return

    def display_type_rich(self, ctx):
        return None if getattr(self, "is_flag", False) else shown(self, ctx)

    display_type_rich.softlab_flags = True
    TyperOption.display_type_rich = display_type_rich


_flags_show_no_value()

EXIT_INTERRUPTED = 130
#: ``--strict``: a result that is not sound (mostly flagged samples, a target missed by the
#: tracker, a loop that never settled) exits 4 instead of 0, after the report is printed.
EXIT_UNSOUND = 4
#: A result built on more than this share of flagged samples is said to be unsound.
FLAGGED_MOST = 0.5

StrictOpt = Annotated[bool, typer.Option(
    "--strict/--no-strict", help="Exit with code 4 when the result is not sound (mostly "
    "flagged samples, missed targets, no settling); the report is printed either way.")]


# --- the files a command reads and writes ---------------------------------------------------
# Every file a command reads is declared where its option is: input_argument / input_option
# declare it to the store (softlab.store.declare_inputs) as the command line is parsed, so every
# output check of the command (check_output, atomic_output, the session writer, the figures)
# refuses it as an output, even with --force, by inode (hard and symbolic links included). A
# FIFO, a device or a socket given as a file is refused at once, never opened.
def _regular(path: Path, what: str, follow: bool) -> None:
    try:
        mode = (os.stat if follow else os.lstat)(path).st_mode
    except OSError:
        return  # a missing file: the command says so in its own words
    if stat.S_ISREG(mode) or stat.S_ISDIR(mode) or (not follow and stat.S_ISLNK(mode)):
        return
    kind = ("a FIFO" if stat.S_ISFIFO(mode) else "a device" if stat.S_ISCHR(mode)
            or stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode) else "not a file")
    raise BadInput(f"the {what} '{path}' is {kind}, not a regular file: softlab "
                   f"{'reads' if follow else 'writes'} only regular files")


def _declare_inputs(value: Any) -> Any:
    if value is None:
        return value
    paths = [Path(v) for v in (value if isinstance(value, list | tuple) else [value])]
    for path in paths:
        _regular(path, "input", follow=True)
    if paths:
        from softlab.paths import declare_inputs  # no h5py to parse a command line

        declare_inputs(*paths)
    return value


def _declare_rig(value: Any) -> Any:
    """An option naming a built-in rig (material, ...) or a file: a file is an input."""
    if value is not None and os.path.exists(value):
        _declare_inputs(Path(value))
    return value


def _check_output(value: Any) -> Any:
    if value is not None:
        _regular(Path(value), "output", follow=False)
    return value


def input_argument(**kwargs: Any) -> Any:
    """A ``typer.Argument`` for file(s) the command reads: declared as inputs when parsed."""
    return typer.Argument(callback=_declare_inputs, **kwargs)


def input_option(*names: str, **kwargs: Any) -> Any:
    """A ``typer.Option`` for a file the command reads: declared as an input when parsed."""
    return typer.Option(*names, callback=_declare_inputs, **kwargs)


def rig_option(*names: str, **kwargs: Any) -> Any:
    """A ``typer.Option`` naming a rig or a rig file, or anything built in or a file (the
    I-Support ``--material``): a file is declared as an input."""
    return typer.Option(*names, callback=_declare_rig, **kwargs)


def output_option(*names: str, **kwargs: Any) -> Any:
    """A ``typer.Option`` for a file or folder the command writes: a FIFO, a device or a socket
    is refused when parsed (the output rule itself is :func:`softlab.store.check_output`)."""
    return typer.Option(*names, callback=_check_output, **kwargs)


# --- record ---------------------------------------------------------------------------------
DeviceOpt = Annotated[str, typer.Option(
    "--device", "-d", help="Device URL: sim://RIG[?seed=N&clock=virtual], replay://FILE.h5, "
    "/dev/ttyACM0 or a pyserial URL.")]
RigOpt = Annotated[str | None, rig_option(
    "--rig", help="Rig name or rig file; by default the board's identification picks it.")]
#: The one --tracker option of every command that records (docs/trackers.md): the device and
#: its tracker are opened together by softlab.device.open_device(..., tracker=URL).
TrackerOpt = Annotated[str | None, typer.Option(
    "--tracker", help="Tracker URL beside the board: natnet://HOST[:PORT] (OptiTrack Motive), "
    "ndi://PORT (NDI Aurora/Polaris), sim://RIG[?rate=HZ&latency=S&noise=M] (a sim:// "
    "board's own twin tracker). Its frames go to the session's truth at its own times.")]

#: The --jobs and --scheduler options of every command that takes several files (estimate,
#: configuration-errors, export; softlab.commands.batch runs them).
JobsOpt = Annotated[int | None, typer.Option(
    "--jobs", "-j", help="Files at once, each in its own process (default: one per CPU).",
    show_default=False)]
SchedulerOpt = Annotated[str | None, typer.Option(
    "--scheduler", help="Run the files on a Dask cluster, tcp://HOST:PORT (the dask extra; "
    "each worker reads its own file: a file system the workers share).")]

# --- protocol options: the ones every protocol command has ---------------------------------
#: ``--set KEY=VALUE`` (repeatable): any parameter of the protocol, by its declared name, in
#: TOML syntax; checked by the parameter's declaration like the file's own values.
SetOption = Annotated[list[str] | None, typer.Option(
    "--set", metavar="KEY=VALUE", help="Set any parameter of the protocol by its name (TOML "
    "value syntax, SI units); repeatable; it wins over the file, a named option over it.")]


def protocol_sets(sets: list[str] | None) -> dict[str, str]:
    """The ``--set`` options as {name: value text} (BadInput for one without ``=``)."""
    from softlab.protocols.files import parse_sets

    return parse_sets(sets or [])


# --- a protocol's parameters as named options -----------------------------------------------
# Every parameter a protocol declares (softlab.params.<family>: kind, default, unit, range and
# meaning, one Param each) is one named option of its command, generated from the Param: its
# help says the meaning, the unit, the range and the default; its value is read as --set's is
# (Param.parse: TOML syntax, a list also as 1,2,3) and checked by the same Param. So --set
# KEY=VALUE and the named option give the same value, and no parameter is declared twice.
#: Unit suffixes an option's name leaves out (its help says the unit): duration_s is --duration.
UNIT_SUFFIXES = ("_per_m_s", "_m_per_s", "_per_m", "_hz", "_pa", "_rad", "_s", "_m")
_METAVARS = {int: "<int>", float: "<float>", str: "<str>", "floats": "<floats>",
             "ints": "<ints>", "strings": "<names>", "table": "<table>", "rows": "<rows>",
             "mapping": "<table>"}


def option_name(key: str) -> str:
    """A parameter's option: ``--`` and its name without a unit suffix, ``_`` as ``-``."""
    base = key
    for suffix in UNIT_SUFFIXES:
        if base.endswith(suffix) and len(base) > len(suffix):
            base = base[:-len(suffix)]
            break
    return "--" + base.replace("_", "-")


def option_help(param: Any) -> str:
    """The help of a parameter's option: meaning, unit, range, default (from its Param)."""
    from softlab.params import value_words
    bits = [param.doc[:1].upper() + param.doc[1:]] if param.doc else []
    if param.unit:
        bits.append(f"unit {param.unit}")
    rule = param.words if param.check is not None and param.words else (
        param.range_words() or param.words)
    if rule:
        bits.append(rule)
    if isinstance(param.kind, tuple):
        bits.append("one of " + ", ".join(str(k) for k in param.kind))
    bits.append("default: the protocol file's" if param.required
                else f"default {value_words(param.default)}")
    return escape("; ".join(bits) + ".")


def _option_names(parameter: inspect.Parameter) -> set[str]:
    """The option names an existing parameter of a command declares."""
    names: set[str] = set()
    for info in getattr(parameter.annotation, "__metadata__", ()):
        decls = [getattr(info, "default", None), *(getattr(info, "param_decls", None) or ())]
        for decl in decls:
            if isinstance(decl, str) and decl.startswith("-"):
                names.update(part for part in decl.split("/") if part)
    return names


def param_values(table: Mapping[str, Any], options: Mapping[str, str],
                 given: Mapping[str, Any], keep: Mapping[str, Iterable[str]] | None = None
                 ) -> dict[str, Any]:
    """The named options' values by parameter name, each read and checked by its Param as
    ``--set``'s are (``option '--kp': ...`` on failure); None (not given) is left out. A text
    in ``keep[name]`` (``--tendon all``) is passed on as it is, for the command to read."""
    out: dict[str, Any] = {}
    for key, value in given.items():
        if value is None:
            continue
        if keep and isinstance(value, str) and value in set(keep.get(key, ())):
            out[key] = value
            continue
        param, where = table[key], f"option '{options[key]}': {key}"
        out[key] = (param.parse(value, where) if isinstance(value, str) and param.kind is not str
                    else param.coerce(value, where))
    return out


class _GeneratedCommand:
    """A command with options generated from a Param table (:func:`param_options`), generated
    when the command is first inspected (typer reads its signature when it builds the command,
    :func:`inspect.signature` and the tests likewise), not when its module is imported: a
    signature's evaluation, eight commands of it, was a third of importing the command
    modules, which ``softlab --help`` and every command pay (issue 23)."""

    def __init__(self, func, table: Mapping[str, Any], generate) -> None:
        self.__wrapped__ = func
        for name in ("__module__", "__name__", "__qualname__", "__doc__"):
            setattr(self, name, getattr(func, name))
        self.softlab_params = table
        self._generate = generate

    def _generated(self, name: str) -> Any:
        if "softlab_run" not in self.__dict__:
            self.__dict__.update(self._generate(self.__wrapped__))
        return self.__dict__[name]

    @property
    def __signature__(self) -> inspect.Signature:
        return self._generated("__signature__")

    @property
    def __annotations__(self) -> dict[str, Any]:  # typer reads the hints from it
        return self._generated("__annotations__")

    def __getattr__(self, name: str) -> Any:  # softlab_options, softlab_read
        if name in ("softlab_options", "softlab_read", "softlab_run"):
            return self._generated(name)
        raise AttributeError(name)

    def __call__(self, **kwargs: Any) -> Any:
        return self._generated("softlab_run")(kwargs)


def param_options(table: Mapping[str, Any],
                  names: Mapping[str, str | tuple[str, ...]] | None = None, *,
                  into: str = "named", keep: Mapping[str, Iterable[str]] | None = None,
                  declared: Mapping[str, str] | None = None, parse: bool = True,
                  helps: Mapping[str, str] | None = None):
    """Decorate a command: one named option per Param of ``table``, generated from it.

    ``names`` gives an option another name than :func:`option_name`'s (``kp_per_m``:
    ``--kp``; a tuple adds a short name: ``("--device", "-d")``). The command receives the
    options given, read and checked (:func:`param_values`), as ``{parameter: value}`` in its
    parameter ``into``; a flag
    (``--sweep/--no-sweep``) for a true-or-false parameter. An option name declared twice
    fails when the command is built (its options are generated when typer first reads its
    signature, not at import: :class:`_GeneratedCommand`). The decorated command keeps the
    table, the options
    (``softlab_params``, ``softlab_options``: {parameter: option}) and how it reads them
    (``softlab_read``) for the help and the tests.

    Where one command runs several protocols (``calibrate -p NAME``), ``parse=False`` hands the
    texts on unread, for the protocol chosen to read by its own Param (as it reads ``--set``),
    and ``helps`` gives each option's help. ``declared`` names a parameter whose option the
    command declares itself (``--material``, a file or a name), checked to be there.
    """
    names = dict(names or {})
    declared = dict(declared or {})

    def generate(func):
        signature = inspect.signature(func, eval_str=True)
        if into not in signature.parameters:
            raise TypeError(f"{func.__name__} has no parameter '{into}' for its options")
        unknown = sorted(set(names) - set(table))
        if unknown:
            raise TypeError(f"{func.__name__}: no parameter {unknown[0]!r} to name")
        kept = [q for q in signature.parameters.values() if q.name != into]
        taken = set().union(*(_option_names(q) for q in kept))
        options: dict[str, str] = {}
        for key, own in declared.items():
            if key not in table or own not in taken:
                raise TypeError(f"{func.__name__}: no option {own} for parameter '{key}'")
            options[key] = own
        generated = []
        for key, param in table.items():
            if key in declared:
                continue
            given_name = names.get(key) or option_name(key)
            option, *short = (given_name,) if isinstance(given_name, str) else given_name
            flag = param.kind is bool
            if {option, *short} & taken or (flag and f"--no-{option[2:]}" in taken):
                raise TypeError(f"{func.__name__}: option {option} (parameter '{key}') is "
                                "declared twice")
            taken.update([option, *short])
            options[key] = option
            text = escape(helps[key]) if helps and key in helps else option_help(param)
            if flag:
                info = typer.Option(f"{option}/--no-{option[2:]}", help=text,
                                    show_default=False)
                annotation: Any = Annotated[bool | None, info]
            else:
                metavar = ("<" + "|".join(str(k) for k in param.kind) + ">"
                           if isinstance(param.kind, tuple) else _METAVARS[param.kind])
                info = typer.Option(option, *short, help=text, metavar=metavar,
                                    show_default=False)
                annotation = Annotated[str | None, info]
            generated.append(inspect.Parameter(f"param_{key}", inspect.Parameter.KEYWORD_ONLY,
                                               default=None, annotation=annotation))
        at = next((k for k, q in enumerate(kept) if q.name == "sets"), len(kept))
        exposed = [q.replace(kind=inspect.Parameter.KEYWORD_ONLY)
                   for q in [*kept[:at], *generated, *kept[at:]]]

        def read(given: Mapping[str, Any]) -> dict[str, Any]:
            """The options' values as the command receives them in ``into``."""
            if parse:
                return param_values(table, options, given, keep)
            return {k: v for k, v in given.items() if v is not None}

        def run(kwargs: dict[str, Any]) -> Any:
            kwargs[into] = read({key: kwargs.pop(f"param_{key}") for key in options
                                 if key not in declared})
            return func(**kwargs)

        return {"__signature__": signature.replace(parameters=exposed),
                "__annotations__": {q.name: q.annotation for q in exposed},
                "softlab_options": options, "softlab_read": read, "softlab_run": run}

    def decorate(func):
        return _GeneratedCommand(func, table, generate)

    return decorate


#: Sparkline glyphs, lowest to highest.
SPARKS = "▁▂▃▄▅▆▇█"
#: Seconds of history each channel's sparkline draws, and its width in characters.
SPARK_SECONDS = 5.0
SPARK_WIDTH = 24
#: Outside a terminal (piped, logged), the live display prints at most one plain line this
#: often (s of wall time), and the last one when the run ends.
PLAIN_EVERY_S = 1.0


def sparkline(values, width: int = SPARK_WIDTH) -> str:
    """The last values as a row of block glyphs, scaled between their own min and max: the
    newest on the right, one glyph per bin of ``len(values)/width`` samples (their mean); a flat
    signal is a row of the lowest glyph, a non-finite bin a space."""
    import numpy as np

    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return ""
    bins = min(width, v.size)
    edges = np.linspace(0, v.size, bins + 1).round().astype(int)
    finite = np.isfinite(v)
    sums = np.add.reduceat(np.where(finite, v, 0.0), edges[:-1])
    counts = np.add.reduceat(finite.astype(int), edges[:-1])
    means = np.full(bins, np.nan)
    np.divide(sums, counts, out=means, where=counts > 0)
    ok = np.isfinite(means)
    if not ok.any():
        return " " * bins
    lo, hi = means[ok].min(), means[ok].max()
    level = np.zeros(bins, int) if hi <= lo else np.clip(
        ((means - lo) / (hi - lo) * (len(SPARKS) - 1)).round(), 0, len(SPARKS) - 1)
    return "".join(SPARKS[int(k)] if good else " "
                   for k, good in zip(np.nan_to_num(level), ok, strict=True))


def value_text(value: float, unit: str) -> str:
    """A live value as a person reads it: lengths in mm, angles in degrees, else SI."""
    import math

    if not math.isfinite(value):
        return f"– {unit}".strip()
    if unit == "m":
        return f"{value * 1000 + 0.0:.2f} mm"
    if unit == "rad":
        return f"{math.degrees(value):.1f}°"
    return f"{value:.5g} {unit}".strip()


class LiveDisplay:
    """The live display of a run: subscribes to the sample stream (never inside the loop).

    ``duration_s`` is the whole run's planned length (every step of a plan together); the bar
    shows the time elapsed against it, the current phase (from the runner's phase events;
    ``detail(state) -> str`` words it instead when given), samples, rate, lost and corrupt.
    With ``channels`` (the device's (name, unit) pairs, columns of each batch) it also shows
    each channel's latest value with its unit and a sparkline of the last
    :data:`SPARK_SECONDS`, like a serial plotter.

    In a terminal it is a rich panel; a narrow one drops the columns of least use (time left,
    lost and corrupt, the bar) before it would cut the title or the phase. Outside a terminal
    (piped, logged) it prints plain lines, whole, at most one per :data:`PLAIN_EVERY_S`.
    """

    def __init__(self, console: Console, duration_s: float, title: str, detail=None,
                 channels=None):
        self.console = console
        self.total = float(duration_s)
        self.title = title
        self.detail = detail
        self.channels = [(str(n), str(u)) for n, u in (channels or ())]
        self.history: list = []
        self.latest = None
        self.plain = not console.is_terminal
        self.last_plain = -1e18
        self.line = ""
        self.progress = None if self.plain else self._progress(console)
        if self.progress is not None:
            self.task = self.progress.add_task("run", total=self.total, phase="", samples=0,
                                               rate=0.0, lost=0, corrupt=0)

    def _progress(self, console: Console):
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        display = self

        class _Progress(Progress):
            def get_renderables(self):
                yield from super().get_renderables()
                values = display.values_table()
                if values is not None:
                    yield values

        width = console.width
        # A narrow terminal drops the columns of least use before it would cut a name:
        # time left, then the bar, lost and corrupt, then samples and rate.
        columns = [TextColumn(f"[bold]{_braces(text(self.title))}[/bold]")]
        if width >= 110:
            columns.append(BarColumn(bar_width=None if width >= 140 else 20))
        columns += [TextColumn("{task.completed:.1f}/{task.total:.1f} s"),
                    TextColumn("{task.fields[phase]}")]
        if width >= 80:
            columns += [TextColumn("{task.fields[samples]:>9,} samples"),
                        TextColumn("{task.fields[rate]:>8.1f} Hz")]
        if width >= 100:
            columns += [TextColumn("lost {task.fields[lost]}"),
                        TextColumn("corrupt {task.fields[corrupt]}")]
        if width >= 140:
            columns.append(TimeRemainingColumn())
        return _Progress(*columns, console=console, transient=False, refresh_per_second=4)

    started = False

    def __enter__(self):
        return self  # starts with the first batch, so set-up errors print alone

    def __exit__(self, *exc):
        if self.started:
            if self.progress is not None:
                self.progress.stop()
            elif self.line:
                self.console.print(self.line, soft_wrap=True, highlight=False, markup=False)

    def _keep(self, batch, state) -> None:
        """The last :data:`SPARK_SECONDS` of every channel, by the state's rate."""
        import numpy as np

        values = getattr(batch, "values", None)
        if not self.channels or values is None or not len(values):
            return
        values = np.asarray(values, dtype=float)
        if values.ndim != 2 or values.shape[1] != len(self.channels):
            return
        keep = max(2, int(SPARK_SECONDS * max(state.rate_hz, 1.0)))
        self.history.append(values[-keep:])
        stacked = np.concatenate(self.history)[-keep:]
        self.history = [stacked]
        self.latest = stacked[-1]

    def values_table(self):
        """Each channel's latest value with its unit and its sparkline (None before data)."""
        if self.latest is None:
            return None
        from rich.table import Table

        table = Table.grid(padding=(0, 2))
        table.add_column(no_wrap=True, style="bold")
        table.add_column(justify="right", no_wrap=True)
        table.add_column(no_wrap=True, style="cyan")
        recent = self.history[0]
        for k, (name, unit) in enumerate(self.channels):
            table.add_row(escape(name), escape(value_text(float(self.latest[k]), unit)),
                          sparkline(recent[:, k]))
        return table

    def plain_line(self, state, phase: str, rate: float) -> str:
        text = (f"{self.title}: {min(state.elapsed_s, self.total):.1f}/{self.total:.1f} s"
                f"{f', {phase}' if phase else ''}, {state.samples:,} samples, {rate:.1f} Hz, "
                f"lost {state.lost}, corrupt {state.corrupt}")
        if self.latest is not None:
            text += "; " + ", ".join(f"{name} {value_text(float(self.latest[k]), unit)}"
                                     for k, (name, unit) in enumerate(self.channels))
        return text

    def __call__(self, batch, state) -> None:
        import time

        self._keep(batch, state)
        if not self.started:
            self.started = True
            if self.progress is not None:
                self.progress.start()
        rate = state.samples / state.elapsed_s if state.elapsed_s > 0 else 0.0
        phase = self.detail(state) if self.detail is not None else state.phase
        if self.progress is None:
            self.line = self.plain_line(state, phase, rate)
            now = time.monotonic()
            if now - self.last_plain >= PLAIN_EVERY_S:
                self.last_plain = now
                self.console.print(self.line, soft_wrap=True, highlight=False, markup=False)
                self.line = ""
            return
        self.progress.update(self.task, completed=min(state.elapsed_s, self.total),
                             phase=escape(phase), samples=state.samples, rate=rate,
                             lost=state.lost, corrupt=state.corrupt)

    def prompt(self, text: str) -> None:
        """An instruction for the operator (a real rig), printed above the progress bar."""
        console = self.progress.console if self.progress is not None else self.console
        console.print(f"[bold yellow]→ {escape(text)}[/bold yellow]")


def print_result(result, output: Path) -> None:
    style = {"ok": "green", "interrupted": "yellow", "failed": "red"}[result.exit_status]
    err.print(f"[{style}]{result.exit_status}[/{style}]: {result.samples:,} samples, "
              f"{result.lost} lost, {result.corrupt} corrupt → {text(output)} "
              f"({text(result.reason)})", soft_wrap=True)
    gaps, uncompressed = _read_back(output)
    if gaps:
        err.print(f"[yellow]warning[/yellow]: the host stopped reading the link {len(gaps)} "
                  f"time(s), the longest {max(gaps):.2f} s (SIGSTOP, suspend, overload): "
                  "samples around it may be late or lost; the session's events say when",
                  soft_wrap=True)
    if uncompressed:
        err.print("[yellow]warning[/yellow]: the session was kept uncompressed (its compressed "
                  "copy at close could not be made: a full disk?); every sample is in it",
                  soft_wrap=True)


def _read_back(output: Path) -> tuple[list[float], bool]:
    """What the summary says of the file written, read in one opening: the host gaps (s) the
    run recorded as ``alert`` events (``gap: ...``), and whether compression at close was on
    but the file's samples are stored unfiltered (the store keeps the uncompressed file when
    its compressed copy fails)."""
    messages, uncompressed = [], False
    try:  # a summary line never fails a run: what cannot be read is not said
        from softlab import store

        with store.SessionReader(output) as reader:
            with contextlib.suppress(Exception):
                messages = [d.get("message", "") for _, kind, d in reader.events()
                            if kind == "alert"]
            with contextlib.suppress(Exception):
                t = reader.file["samples"].get("t") if store.COMPRESSION is not None else None
                uncompressed = t is not None and t.chunks is not None and t.compression is None
    except Exception:  # noqa: BLE001
        pass
    gaps = []
    for m in messages:
        if isinstance(m, str) and m.startswith("gap:"):
            try:
                gaps.append(float(m.split(" for ", 1)[1].split(" s", 1)[0]))
            except (IndexError, ValueError):
                gaps.append(float("nan"))
    return gaps, uncompressed


def warn(console: Console, text: str) -> None:
    """One highlighted line a person cannot miss: the result printed above is not sound."""
    console.print(f"[bold yellow]warning[/bold yellow]: {escape(text)}", soft_wrap=True,
                  highlight=False)


def finish_unsound(warnings: list[str], strict: bool) -> None:
    """After the report: with ``--strict``, any warning about the result exits 4."""
    if strict and warnings:
        raise typer.Exit(EXIT_UNSOUND)


def finish_run(result) -> None:
    if result.exit_status == "interrupted":
        from softlab import signals

        raise typer.Exit(signals.exit_code(EXIT_INTERRUPTED))  # 130, 143 (TERM), 129 (HUP)
    if result.exit_status == "failed":
        if isinstance(result.error, SoftlabError):
            raise result.error
        raise result.error  # an unexpected bug: main() prints it in one line (or --debug)


__all__ = ["DeviceOpt", "EXIT_INTERRUPTED", "EXIT_UNSOUND", "FLAGGED_MOST", "JobsOpt",
           "LiveDisplay", "OutputStreamError", "RigOpt", "SchedulerOpt", "StrictOpt",
           "TrackerOpt", "err", "finish_run", "finish_unsound", "flush_stdout", "guard_streams",
           "input_argument", "input_option", "option_help", "option_name", "out",
           "output_option", "param_options", "param_values", "print_result", "rig_option",
           "text", "warn"]
