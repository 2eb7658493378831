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
