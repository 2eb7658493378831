"""The layers of docs/architecture.md, checked on the import graph (module text, nothing runs).

* h5py is imported only by the store;
* no command imports ``softlab.cli`` (the app is assembled there, from ``softlab.commands``);
* no protocol imports another protocol (they share the modules of ``SHARED_PROTOCOL_MODULES``);
* the numerics (``numerics``, ``models``, ``estimators``) import no device, store, protocol,
  format, figure or command;
* every module of ``softlab/`` sits in a layer: a top-level module or package not in
  ``TOP_LEVEL`` fails (a new area goes into a layer's package, or is added here with its reason);
* matplotlib is imported only under ``softlab.plots``, which imports no protocol, command or CLI
  (a protocol may draw through it: ``protocols/estimate/``'s ``--plots``); the file formats
  import no protocol, figure or command;
* ``import softlab.cli`` loads no numpy, scipy, matplotlib, scikit-learn or h5py (start-up).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "softlab"
#: The top level of softlab/: its packages (the layers) and the few modules that are their own
#: layer, with why each sits there. Anything else under softlab/ belongs inside one of these.
TOP_LEVEL = {
    "__init__": "the version",
    "cli": "assembles the typer app from softlab.commands; errors to one line + exit code",
    "commands": "the command-line layer: one module per area, ui.py shared",
    "protocols": "plans, the runner and the session analyses of each protocol",
    "plots": "all matplotlib output (PNG figures)",
    "formats": "file formats above the store (calibration files, contact models, CSV/MAT)",
    "store": "the session file (HDF5) and atomic whole-file outputs; the only h5py user",
    "paths": "the output rule and the inputs a command reads, without HDF5 (store re-exports)",
    "device": "devices: link, codec, serial, simulators, replay, emulated firmware",
    "trackers": "trackers beside the board (sim, NatNet, ...) and tracker files (C3D, CSV)",
    "numerics": "pure computation on arrays (fits, features, classifiers, PI law, metrics)",
    "models": "robot models, pure functions",
    "estimators": "shape estimators over a session's columns",
    "rigs": "rig descriptions (data shared by every layer)",
    "params": "the one parameter schema (used by rigs, protocols and CLI overrides)",
    "errors": "SoftlabError and its one-line subclasses (every layer raises them)",
    "signals": "stop signals (SIGINT, SIGTERM, SIGHUP) for the runner and the commands",
    "replays": "regenerates data/replays (make replays): a tool over the protocols",
}
SHARED_PROTOCOL_MODULES = {
    "runner": "the Runner, its steps and handlers, the plan-wide limit check and duration",
    "files": "finding and reading protocol files",
    "session": "creating a session for a device; phase windows of a session's events",
    "motion": "counted actuators: actuator_motion, auto_time (move, growing-steering)",
}


def _module(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        name = _module(path)
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module)
                found.update(f"{node.module}.{a.name}" for a in node.names)
        graph[name] = found
    return graph


GRAPH = _imports()


def _offenders(source_prefixes: tuple[str, ...], target) -> list[str]:
    return sorted(f"{m} -> {t}" for m, targets in GRAPH.items()
                  if m.startswith(source_prefixes) for t in targets if target(m, t))


def test_h5py_only_in_the_store():
    assert _offenders(("softlab",), lambda m, t: t.split(".")[0] == "h5py"
                      and m != "softlab.store" and not m.startswith("softlab.store.")) == []


def test_no_command_imports_the_cli():
    assert _offenders(("softlab.commands",), lambda m, t: t == "softlab.cli"
                      or t.startswith("softlab.cli.")) == []


def test_no_protocol_imports_another_protocol():
    def other_protocol(m, t):
        if not t.startswith("softlab.protocols."):
            return False
        target = t.split(".")[2]
        return target != m.split(".")[2] and target not in SHARED_PROTOCOL_MODULES
    assert _offenders(("softlab.protocols.",), other_protocol) == []


def test_every_module_sits_in_a_layer():
    found = {p.stem if p.is_file() else p.name for p in PACKAGE.iterdir()
             if (p.suffix == ".py" and p.is_file()) or (p / "__init__.py").is_file()}
    assert sorted(found - set(TOP_LEVEL)) == [], "outside the layers (see TOP_LEVEL)"


def test_matplotlib_only_in_plots():
    assert _offenders(("softlab",), lambda m, t: t.split(".")[0] == "matplotlib"
                      and not m.startswith("softlab.plots")) == []


def test_plots_and_formats_import_no_protocol_or_command():
    above = ("softlab.protocols", "softlab.commands", "softlab.cli")
    assert _offenders(("softlab.plots",), lambda m, t: t.startswith(above)) == []
    assert _offenders(("softlab.formats",), lambda m, t: t.startswith(above + (
        "softlab.plots",))) == []


def test_numerics_import_nothing_above_them():
    above = ("softlab.device", "softlab.store", "softlab.protocols", "softlab.formats",
             "softlab.plots", "softlab.commands", "softlab.cli")
    assert _offenders(("softlab.numerics", "softlab.models", "softlab.estimators"),
                      lambda m, t: t.startswith(above)) == []


def test_the_cli_imports_no_heavy_library():
    code = ("import sys, softlab.cli; heavy = [m for m in ('numpy', 'scipy', 'matplotlib', "
            "'sklearn', 'h5py') if m in sys.modules]; print(','.join(heavy))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == ""
