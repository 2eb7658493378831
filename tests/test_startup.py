"""Start-up: building the app, and ``softlab --help``, import nothing beyond typer and rich
(and the standard library); each command imports its modules when it runs. Checked on
``sys.modules`` in a fresh interpreter, not on a time (benchmarks/bench_startup.py times it)."""

from __future__ import annotations

import json
import subprocess
import sys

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
           "softlab.params")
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
