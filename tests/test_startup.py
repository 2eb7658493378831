"""Start-up: building the app, and ``softlab --help``, import nothing beyond typer and rich
(and the standard library); each command imports its modules when it runs. Checked on
``sys.modules`` in a fresh interpreter, not on a time (benchmarks/bench_startup.py times it)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from .conftest import ROOT

PROBE = r"""
import contextlib, io, json, sys
import typer, rich
floor = set(sys.modules)
import typer.main
import softlab.cli
typer.main.get_command(softlab.cli.app)
built = set(sys.modules)
with contextlib.redirect_stdout(io.StringIO()) as text:
    code = softlab.cli.main(["--help"])
helped = set(sys.modules)
print(json.dumps({"built": sorted(built - floor), "helped": sorted(helped - floor),
                  "code": code, "usage": "Usage" in text.getvalue(),
                  "stdlib": sorted(sys.stdlib_module_names)}))
"""
#: softlab's own modules that building the app may load: the CLI, the command modules (their
#: top levels import only typer, rich and the standard library), the errors and signals, and
#: the parameter declarations the commands' options are generated from (softlab.params and its
#: modules import only the standard library).
ALLOWED = ("softlab", "softlab.cli", "softlab.errors", "softlab.signals", "softlab.commands",
           "softlab.params", "softlab.paths")   # paths: the output rule's state, stdlib only
HEAVY = ("numpy", "scipy", "h5py", "matplotlib", "sklearn", "skops", "serial", "dask",
         "distributed")


def _probe() -> dict:
    done = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                          cwd=ROOT, timeout=60)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def _top(names) -> set[str]:
    return {n.split(".")[0] for n in names}


def test_building_the_app_imports_only_typer_rich_and_the_standard_library():
    seen = _probe()
    stdlib = set(seen["stdlib"])
    assert _top(seen["built"]) - stdlib - {"typer", "rich"} == {"softlab"}
    own = [n for n in seen["built"] if n.startswith("softlab")]
    assert all(n in ALLOWED or n.startswith(("softlab.commands.", "softlab.params."))
               for n in own), own
    # What the commands need comes when they run: no protocol, device, store or numerics.
    assert not [n for n in own if n.startswith(("softlab.protocols", "softlab.device",
                                                "softlab.store", "softlab.numerics",
                                                "softlab.models", "softlab.estimators",
                                                "softlab.commands.batch"))]


def test_help_imports_nothing_heavy():
    seen = _probe()
    assert seen["code"] == 0 and seen["usage"]
    assert not _top(seen["helped"]) & set(HEAVY), sorted(_top(seen["helped"]) & set(HEAVY))
    own = [n for n in seen["helped"] if n.startswith("softlab")]
    assert all(n in ALLOWED or n.startswith(("softlab.commands.", "softlab.params."))
               for n in own), own


PROBE_BUILT = r"""
import contextlib, io, json
import typer.main
calls = []
real = typer.main.get_command_from_info
typer.main.get_command_from_info = lambda *a, **k: calls.append(1) or real(*a, **k)
import softlab.cli
with contextlib.redirect_stdout(io.StringIO()):
    softlab.cli.main(["--help"])
listed = len(calls)
with contextlib.redirect_stdout(io.StringIO()):
    softlab.cli.main(["rigs", "show", "--help"])
print(json.dumps({"listed": listed, "one": len(calls) - listed,
                  "registered": len(softlab.cli.commands.registered_commands)}))
"""


def test_help_lists_the_commands_without_building_them():
    """typer builds a command by evaluating its whole signature: the listing needs only the
    names and help texts, and one command's help builds that command alone."""
    done = subprocess.run([sys.executable, "-c", PROBE_BUILT], capture_output=True, text=True,
                          cwd=ROOT, timeout=60)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout)
    assert seen["registered"] >= 20
    assert seen["listed"] == 0
    assert seen["one"] == 1          # `rigs show`: that command of the rigs group, no other


def test_the_lazy_help_is_the_full_builds_help(capsys, monkeypatch):
    """The same help text, character for character, as typer's own build of every command."""
    import typer
    import typer.main

    import softlab.cli as cli

    monkeypatch.setenv("COLUMNS", "100")
    eager = typer.Typer(name="softlab", help=cli.app.info.help, no_args_is_help=True,
                        add_completion=False, pretty_exceptions_enable=False,
                        rich_markup_mode="rich")
    eager.callback()(cli._main)
    eager.registered_commands = list(cli.commands.registered_commands)
    eager.registered_groups = list(cli.commands.registered_groups)
    full = typer.main.get_command(eager)
    assert not isinstance(full, cli.LazyGroup)
    for args in ([], ["rigs"], ["firmware"]):
        assert cli.main([*args, "--help"]) == 0
        lazy_text = capsys.readouterr().out
        try:
            full.main([*args, "--help"], prog_name="softlab", standalone_mode=False)
        except SystemExit:
            pass
        full_text = capsys.readouterr().out
        assert "Usage" in lazy_text and lazy_text == full_text, args
    lazy = typer.main.get_command(cli.app)
    assert list(lazy.commands) == list(full.commands)


PROBE_RUN = r"""
import contextlib, io, json, sys
import softlab.cli
with contextlib.redirect_stdout(io.StringIO()) as text:
    code = softlab.cli.main(["rigs", "show", "sperling-arm", "--json"])
print(json.dumps({"code": code, "rig": json.loads(text.getvalue())["name"],
                  "pydantic": sorted(n for n in sys.modules if n.startswith("pydantic"))}))
"""


def test_running_a_command_imports_no_pydantic():
    """typer 0.29 checks option values with pydantic; softlab's plain options are read
    without it (the same values: the test below), so a command's start does not pay for it."""
    import typer.core

    if not hasattr(typer.core, "build_runtime_param"):
        pytest.skip("this typer checks no option with pydantic: nothing to avoid")
    from typer import _coercion

    if not hasattr(_coercion.TypeDescriptor, "__dataclass_fields__") or (
            "validation_annotation" not in _coercion.TypeDescriptor.__dataclass_fields__):
        pytest.skip(f"typer {typer.__version__}'s internals are not those softlab's plain "
                    "reading knows (typer 0.29.5's): typer's own pydantic checks run")
    done = subprocess.run([sys.executable, "-c", PROBE_RUN], capture_output=True, text=True,
                          cwd=ROOT, timeout=60)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout)
    assert seen["code"] == 0 and seen["rig"] == "sperling-arm"
    assert seen["pydantic"] == []


def _read_option(kind, args: list[str], default=None):
    """What a one-option typer command receives for ``args`` (or typer's error message)."""
    from typing import Annotated

    import typer
    import typer.main

    app = typer.Typer(add_completion=False)
    got = []

    def one(v=default) -> None:
        got.append(v)

    one.__annotations__ = {"v": Annotated[kind, typer.Option("--v")]}  # not a string
    app.command()(one)

    try:
        typer.main.get_command(app).main(args, prog_name="one", standalone_mode=False)
    except Exception as exc:  # noqa: BLE001 - the error is what is compared
        return ("error", type(exc).__name__, getattr(exc, "format_message", str)())
    return ("value", type(got[0]).__name__, repr(got[0]))


def test_option_values_read_without_pydantic_are_typers_own(tmp_path, monkeypatch):
    """Every value :func:`softlab.cli._plain_runtime_param` reads is typer's own reading of
    it (pydantic's), type and value; what it does not read is typer's, error included."""
    from pathlib import Path

    import typer.core

    import softlab.cli as cli

    own = getattr(typer.core, "build_runtime_param", None)
    if own is None or cli._coercion is None:
        return  # a typer without pydantic checks: nothing to compare
    own = getattr(own, "__wrapped__", own)
    (tmp_path / "a file").write_text("x")
    values = ["0", "7", "-3", "+3", "007", "1.", ".5", "-.5", "-0.0", "1e3", "1E-3", "1e+2",
              "2.5e-308", "1e400", "1e", "e3", "1_000", " 1", "1 ", "inf", "-inf", "nan",
              "0x10", "１２", "", "a", "-", "1.5", "3" * 30, "3" * 31, "0." + "3" * 28,
              "0." + "3" * 29, "~", "relative/path", "./a", "a//b/", "\udcff", str(tmp_path),
              str(tmp_path / "a file"), str(tmp_path / "missing")]
    kinds = [str, int, float, Path, str | None, int | None, float | None, Path | None,
             list[str], list[int], list[float], list[Path]]
    defaults = {str: "d", int: 3, float: 10.0, Path: Path("out"), list[str]: None}
    compared = 0
    for kind in kinds:
        cases = [["--v", v] for v in values]
        if typing_list(kind):
            cases += [["--v", v, "--v", w] for v, w in zip(values, reversed(values),
                                                          strict=True)]
        for args in [*cases, []]:
            default = defaults.get(kind)
            monkeypatch.setattr(typer.core, "build_runtime_param", own)
            theirs = _read_option(kind, args, default)
            cli._without_pydantic()
            assert typer.core.build_runtime_param is not own
            ours = _read_option(kind, args, default)
            assert ours == theirs, (kind, args)
            compared += 1
    assert compared > 500


def typing_list(kind) -> bool:
    import typing

    return typing.get_origin(kind) is list


PROBE_DATA = r"""
import json, sys
from softlab.rigs import package_dir
found = {p: str(package_dir(p)) for p in ("softlab._rigs", "softlab._protocols",
                                           "softlab._firmware")}
loaded = "importlib.resources" in sys.modules
from importlib.resources import files
print(json.dumps({"found": found, "loaded": loaded,
                  "files": {p: str(files(p)) for p in found}}))
"""


def test_data_packages_are_found_without_importlib_resources():
    """A shipped data package's folder (the rigs, protocols, firmware) is the one
    importlib.resources gives for it, read from its import spec without importing it."""
    done = subprocess.run([sys.executable, "-c", PROBE_DATA], capture_output=True, text=True,
                          cwd=ROOT, timeout=60)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout)
    assert seen["found"] == seen["files"]
    assert not seen["loaded"]
