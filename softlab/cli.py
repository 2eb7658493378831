"""The ``softlab`` command line (typer + rich): only assembles the app from ``softlab.commands``.

Every user-facing failure is a :class:`~softlab.errors.SoftlabError`: one line on stderr
(``softlab: error: ...``) and exit code 2 (bad input) or 3 (device or run failure); ``--debug``
shows the traceback instead. Option errors are reported the same way, in one line.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import inspect
import os
import re
import sys
import types
import typing
from collections.abc import Callable, Iterator, MutableMapping
from pathlib import Path
from typing import Annotated, Any

import typer
import typer.main
from typer.core import TyperCommand, TyperGroup

from softlab import __version__, signals
from softlab.commands import available_modules
from softlab.commands.ui import EXIT_INTERRUPTED, flush_stdout, guard_streams, out
from softlab.errors import SoftlabError

#: Where the command modules register their commands (``register(commands)``); the click
#: objects are built from it one command at a time, when that command is asked for.
commands = typer.Typer(add_completion=False, rich_markup_mode="rich")


class _LazyCommands(MutableMapping):
    """A group's commands by name, in registration order, each built on first access.

    typer builds a command by reading its function's signature and evaluating every
    annotation (~40 ms a command on a 2-core machine): for ``softlab --help`` or one command,
    building all of them was most of the start-up (issue 23)."""

    def __init__(self, makers: dict[str, Callable[[], Any]], stubs: dict[str, Callable[[], Any]]):
        self._makers, self._stubs, self._built = makers, stubs, {}

    def __getitem__(self, name: str):
        if name not in self._built:
            self._built[name] = self._makers[name]()
        return self._built[name]

    def __setitem__(self, name: str, command) -> None:
        self._built[name] = command
        self._makers.setdefault(name, lambda: command)

    def __delitem__(self, name: str) -> None:
        del self._makers[name]
        self._built.pop(name, None)

    def __iter__(self) -> Iterator[str]:
        return iter(self._makers)

    def __len__(self) -> int:
        return len(self._makers)

    def listed(self, name: str):
        """What a help listing shows of a command (its name, help and panel), built without
        its options; the command itself where it is already built."""
        if name in self._built or name not in self._stubs:
            return self.get(name)
        return self._stubs[name]()


def _listing(info, cls, markup) -> Callable[[], Any]:
    """A command's or group's entry in a help listing: no parameters, the same texts."""
    def make():
        if cls is TyperGroup:
            solved = typer.main.solve_typer_info_defaults(info)
            help_text, short, hidden, deprecated, panel = (
                solved.help, solved.short_help, solved.hidden, solved.deprecated,
                solved.rich_help_panel)
        else:
            help_text = (inspect.cleandoc(info.help) if info.help is not None
                         else inspect.getdoc(info.callback))
            short, hidden, deprecated, panel = (info.short_help, info.hidden, info.deprecated,
                                                info.rich_help_panel)
        return cls(name=_name(info), help=help_text, short_help=short, hidden=hidden,
                   deprecated=deprecated, rich_help_panel=panel, rich_markup_mode=markup)
    return make


def _name(info) -> str:
    if isinstance(info, typer.models.TyperInfo):
        return typer.main.solve_typer_info_defaults(info).name
    return info.name or typer.main.get_command_name(info.callback.__name__)


def _deferred(module: str, name: str) -> type:
    """A stand-in for the class ``module.name`` that imports the real one when it is used."""
    def real():
        return getattr(importlib.import_module(module), name)

    class Deferred(type):
        def __getattr__(cls, attr: str):
            return getattr(real(), attr)

    return Deferred(name, (), {"__new__": lambda cls, *a, **k: real()(*a, **k),
                               "__module__": module})


def _help_formatter() -> None:
    """Import typer's rich help formatter without what softlab's help never uses: its
    module imports ``rich.markdown`` (and markdown_it, for the "markdown" markup mode; softlab
    uses "rich") and ``rich.traceback`` (pretty exceptions, which are off) at its top, more
    than half of ``softlab --help``'s time above ``import typer, rich``. The two names it
    takes get stand-ins that import the real classes if ever used; the modules themselves
    stay unimported, so any later ``import rich.markdown`` gets the real one."""
    if "typer.rich_utils" in sys.modules:
        return
    stand_ins = {}
    for module, name in (("rich.markdown", "Markdown"), ("rich.traceback", "Traceback")):
        if module not in sys.modules:
            stand_ins[module] = types.ModuleType(module)
            setattr(stand_ins[module], name, _deferred(module, name))
    sys.modules.update(stand_ins)
    try:
        import typer.rich_utils  # noqa: F401
    finally:
        for module, stand_in in stand_ins.items():
            if sys.modules.get(module) is stand_in:
                del sys.modules[module]


#: The option values read here without pydantic (:func:`_plain_runtime_param`): a decimal
#: number with nothing around it, at most 30 characters (anything else goes to typer's own
#: pydantic check, which gives its values and its error messages).
_INT = re.compile(r"-?[0-9]{1,30}")
_FLOAT = re.compile(r"-?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?")
_MISSING = object()


def _plain_leaf(kind: type, value: Any) -> Any:
    """``value`` read as ``kind`` (str, int, float, Path or bool) where the result is certain to be
    typer's own (its pydantic ``TypeAdapter``, lax mode); ``_MISSING`` where it is not."""
    if kind is Path and isinstance(value, Path):  # a default: typer's path checks take it so
        return value
    if kind is str or kind is Path:
        if not isinstance(value, str) or "\0" in value:
            return _MISSING
        try:
            value.encode("utf-8")  # pydantic refuses what is no unicode text (surrogates)
        except UnicodeError:
            return _MISSING
        if kind is str:
            return value
        # typer's path errors name the path as it was given: only a spelling that Path keeps
        # is read here ("./a" or "a/" go to typer's own check)
        path = Path(value)
        return path if str(path) == value else _MISSING
    if kind is bool or isinstance(value, bool):  # a flag's True or False, as given
        return value if kind is bool and isinstance(value, bool) else _MISSING
    if kind is int:
        if isinstance(value, int):
            return value
        return int(value) if isinstance(value, str) and _INT.fullmatch(value) else _MISSING
    if kind is float:
        if isinstance(value, float):
            return value
        if isinstance(value, str) and len(value) <= 30 and _FLOAT.fullmatch(value):
            return float(value)
    return _MISSING


try:  # typer 0.29's runtime checks of option values (pydantic); older typers have none
    from typer import _coercion, _param_types

    _RuntimeParam: Any = _coercion.RuntimeParam
except (ImportError, AttributeError):
    _coercion = _param_types = None
    _RuntimeParam = object


@dataclasses.dataclass(frozen=True)
class _PlainParam(_RuntimeParam):
    """typer's runtime check of a plain option (:func:`_plain_runtime_param`)."""

    kind: type
    is_list: bool
    descriptor: Any

    def _coerce_value(self, value: Any, param, ctx) -> Any:
        items = [value]
        if self.is_list:
            items = list(value) if isinstance(value, (list, tuple)) else [value]
        read = [_plain_leaf(self.kind, item) for item in items]
        if any(r is _MISSING for r in read):  # typer's own check, its value or its error
            return _coercion.build_runtime_param(self.descriptor)._coerce_value(
                value, param=param, ctx=ctx)
        if self.kind is Path:  # typer's existence, file/folder and access checks, its own
            read = [_param_types.coerce_cli_path(r, self.parameter_info, path_type=Path,
                                                 param=param, ctx=ctx) for r in read]
        return read if self.is_list else read[0]


def _plain_runtime_param(descriptor) -> _PlainParam | None:
    """typer's check of one option's value, without pydantic where the option is a plain str,
    int, float, Path or bool (or a list of one), with none of typer's ranges, parsers,
    choices or path conversions; None for any other option (typer's own then).

    typer 0.29 checks every option's value with a pydantic ``TypeAdapter`` when any command
    runs, and importing pydantic for it cost more than half again the start of a command
    (issue 23: ``import typer, rich, numpy, h5py`` 0.77 s, with pydantic 1.20 s). The values
    read here are exactly typer's (tested value by value against it,
    ``tests/test_startup.py``); a value not certainly read alike (a number in another
    spelling, a wrong one) goes to typer's own check, so its errors are typer's own."""
    info = descriptor.parameter_info
    annotation = descriptor.validation_annotation  # typer 0.29.5's (0.29.4 has none: its own)
    is_list = typing.get_origin(annotation) is list
    kind = typing.get_args(annotation)[0] if is_list else annotation
    if (kind not in (str, int, float, Path, bool) or descriptor.file_annotation is not None
            or info.parser is not None or info.min is not None or info.max is not None
            or info.clamp or (kind is Path and (info.path_type is not None
                                                or info.resolve_path or info.allow_dash))):
        return None
    return _PlainParam(annotation=descriptor.annotation, parameter_info=info, kind=kind,
                       is_list=is_list, descriptor=descriptor)


def _without_pydantic() -> None:
    """Give typer's commands :func:`_plain_runtime_param`'s checks, where typer has the hook
    (``typer.core.build_runtime_param``, typer 0.29); otherwise typer's own, unchanged."""
    import typer.core

    own = getattr(typer.core, "build_runtime_param", None)
    if own is None or _coercion is None or getattr(own, "softlab_plain", False):
        return

    def build_runtime_param(descriptor):
        try:
            plain = _plain_runtime_param(descriptor)
        except (AttributeError, TypeError):  # another typer's internals: its own check
            plain = None
        return plain or own(descriptor)

    build_runtime_param.softlab_plain, build_runtime_param.__wrapped__ = True, own
    typer.core.build_runtime_param = build_runtime_param


class LazyGroup(TyperGroup):
    """The ``softlab`` group: its commands (from :data:`commands`) are built when asked for;
    its help lists them from their names, help texts and panels alone."""

    def __init__(self, **kwargs: Any) -> None:
        markup = kwargs.get("rich_markup_mode", "rich")
        short = app.pretty_exceptions_short
        makers: dict[str, Callable[[], Any]] = {}
        stubs: dict[str, Callable[[], Any]] = {}
        for info in commands.registered_commands:
            makers[_name(info)] = (lambda info=info: typer.main.get_command_from_info(
                info, pretty_exceptions_short=short, rich_markup_mode=markup))
            stubs[_name(info)] = _listing(info, TyperCommand, markup)
        for info in commands.registered_groups:
            makers[_name(info)] = (lambda info=info: typer.main.get_group_from_info(
                info, pretty_exceptions_short=short, rich_markup_mode=markup,
                suggest_commands=app.suggest_commands))
            stubs[_name(info)] = _listing(info, TyperGroup, markup)
        lazy = _LazyCommands(makers, stubs)
        for name, command in (kwargs.pop("commands", None) or {}).items():
            lazy[name] = command
        super().__init__(commands=lazy, **kwargs)
        self._listing = False

    def list_commands(self, ctx) -> list[str]:
        return list(self.commands)  # the names alone (typer's own builds every command)

    def get_command(self, ctx, cmd_name: str):
        if self._listing:
            return self.commands.listed(cmd_name)
        return self.commands.get(cmd_name)

    def format_help(self, ctx, formatter) -> None:
        _help_formatter()
        self._listing = True
        try:
            return super().format_help(ctx, formatter)
        finally:
            self._listing = False


app = typer.Typer(
    cls=LazyGroup,
    name="softlab",
    help="A lab toolkit for soft continuum robots: record, calibrate, estimate, control.\n\n"
    "Devices: sim://RIG (simulated board, the default), replay://FILE.h5, a serial port or "
    "any pyserial URL.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)
_DEBUG = {"on": False}


def _version(value: bool) -> None:
    if value:
        out.print(f"softlab {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks on errors.")] = False,
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    _DEBUG["on"] = debug


for _module in available_modules():
    _module.register(commands)


def _stopped_inside(exc: BaseException) -> bool:
    """Whether ``exc`` is a stop signal's KeyboardInterrupt turned into another error by the C
    code it was raised in (a Cython method of h5py: "SystemError: ... returned a result with an
    exception set", the interrupt as its cause): the command was stopped, not broken."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, KeyboardInterrupt):
            return True
        if not isinstance(exc, SystemError):
            return False
        exc = exc.__cause__ or exc.__context__
    return False


def _interrupted() -> int:
    """A stop signal (or Ctrl-C) ended the command outside a run: one line, 128 + signal."""
    print(f"softlab: interrupted ({signals.name(signals.last_signal())})", file=sys.stderr)
    return signals.exit_code(EXIT_INTERRUPTED)


def _reader_gone() -> int:
    """The reader went away (``softlab rigs | head -1``): what it wanted, it has. Quietly 0;
    the rest of the output goes nowhere, so the interpreter's last flush cannot fail."""
    with contextlib.suppress(OSError, ValueError):
        os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
    return 0


# --- entry point ----------------------------------------------------------------------------
def _flag_value_hint(args: list[str]) -> str:
    """``--force true``: a flag is on by being there (``--force``), off by leaving it out (or
    by its negative, ``--no-force``, where it has one)."""
    for before, arg in zip(args, args[1:], strict=False):
        if before.startswith("--") and arg.lower() in ("true", "false", "yes", "no", "1", "0"):
            return f"; {before} is a flag and takes no value: give {before} alone, or leave it out"
    return ""


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; map errors to one line and an exit code."""
    args = sys.argv[1:] if argv is None else argv
    debug = "--debug" in args
    # A help text runs no C loop to stop: no watchdog process (its start would be a third of
    # `softlab --help`); the formatter comes without what it never uses.
    helping = not args or "--help" in args
    if helping:
        _help_formatter()
    command = typer.main.get_command(app)
    _without_pydantic()  # typer's option checks without importing pydantic (most options)
    from softlab import paths  # the output rule's state: no h5py

    paths.begin_command(args)  # this command's replay:// files are inputs: never its outputs
    if argv is None:
        guard_streams()  # the command line's own streams: closed, full, ascii (commands/ui.py)
    try:
        # SIGTERM and SIGHUP stop like Ctrl-C; from the command line (argv None) a watchdog
        # process also ends a command stuck in a C call (softlab.signals).
        with signals.installed(hard_stop=argv is None and not helping):
            # The command's context, invoked here rather than through typer's main(), which
            # would turn a KeyboardInterrupt into a silent Exit(130) and a broken pipe into
            # exit 1 before this function could answer them.
            with command.make_context("softlab", list(args)) as ctx:
                code = command.invoke(ctx)
            flush_stdout()
        return code if isinstance(code, int) else 0
    except KeyboardInterrupt:
        return _interrupted()
    except SoftlabError as exc:
        if debug:
            raise
        print(f"softlab: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except BrokenPipeError:
        return _reader_gone()
    except SystemExit as exc:
        if isinstance(exc.__context__, BrokenPipeError):  # rich's own console (typer's help)
            return _reader_gone()
        raise
    except Exception as exc:  # noqa: BLE001
        if _stopped_inside(exc):
            return _interrupted()
        # typer's command-line errors (its click: Exit, Abort, UsageError and friends) are
        # recognized by shape, so this works whether typer uses click or its own copy of it.
        name = type(exc).__name__
        code = getattr(exc, "exit_code", None)
        if name in ("Exit", "Abort") and isinstance(exc.__context__, KeyboardInterrupt):
            return _interrupted()  # typer turns a KeyboardInterrupt into Exit(130)
        if name == "Exit" and isinstance(code, int):
            return code
        if name == "Abort":
            return _interrupted()
        if hasattr(exc, "format_message") and isinstance(code, int):
            ctx = getattr(exc, "ctx", None)
            path = getattr(ctx, "command_path", "softlab") if ctx is not None else "softlab"
            message = " ".join(exc.format_message().split())
            if "unexpected extra argument" in message:
                message += _flag_value_hint(args)
            print(f"softlab: error: {message} (see: {path} --help)", file=sys.stderr)
            return code
        if debug:
            raise
        print(f"softlab: internal error: {name}: {exc} "
              "(run with --debug for the traceback, and please report it)", file=sys.stderr)
        return 1
    finally:
        paths.begin_command()  # the declared inputs were this command's only


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
