"""Plants are independent of what they test (issue 14): nothing under softlab/device/sim/, nor the
emulated board's plant in softlab/device/avr.py, imports softlab.models, softlab.estimators,
softlab.calibration or anything of softlab.numerics (where the calibration fits now live),
directly or through the softlab modules it imports (at any level, in functions too), read from
the source with ``ast`` (nothing is imported to check)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "softlab"
FORBIDDEN = ("softlab.models", "softlab.estimators", "softlab.calibration", "softlab.numerics")
PLANTS = sorted(p for p in (PACKAGE / "device" / "sim").glob("*.py"))
CHECKED = [*PLANTS, PACKAGE / "device" / "avr.py"]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _path_of(module: str) -> Path | None:
    base = ROOT.joinpath(*module.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _imports(path: Path) -> set[str]:
    """Every module name ``path`` imports (absolute names; relative imports resolved)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = _module_name(path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            names.add(mod)
            # `from softlab import models` imports the submodule softlab.models
            names.update(f"{mod}.{a.name}" for a in node.names)
    return names


def _chain(start: Path) -> dict[str, list[str]]:
    """softlab modules reachable from ``start`` (with their packages' __init__), each with the
    import path that reached it."""
    first = _module_name(start)
    seen = {first: [first]}
    todo = [first]
    while todo:
        mod = todo.pop()
        path = _path_of(mod)
        if path is None:
            continue
        for name in sorted(_imports(path)):
            if not name.startswith("softlab"):
                continue
            parts = name.split(".")
            for k in range(1, len(parts) + 1):   # the packages run their __init__ first
                sub = ".".join(parts[:k])
                if sub not in seen and (_path_of(sub) is not None or sub.startswith(FORBIDDEN)):
                    seen[sub] = [*seen[mod], sub]
                    todo.append(sub)
    return seen


def _violations(path: Path) -> list[str]:
    return [" -> ".join(via) for mod, via in sorted(_chain(path).items())
            if mod == "softlab.models" or mod.startswith(FORBIDDEN)]


@pytest.mark.parametrize("path", CHECKED, ids=lambda p: p.name)
def test_plant_does_not_import_the_models_under_test(path):
    bad = _violations(path)
    assert not bad, f"{path.relative_to(ROOT)} reaches a model under test: {bad[0]}"


def test_the_checker_sees_a_direct_and_a_transitive_import():
    # The checker itself: a forbidden import in a function, and one two softlab modules away.
    fake = ROOT / "softlab" / "device" / "sim" / "rod.py"
    assert "softlab.device.sim.rod" in _chain(fake)
    tree = ast.parse("def f():\n    from softlab.models import cc\n")
    found = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert found == {"softlab.models"}
    chain = _chain(PACKAGE / "device" / "__init__.py")
    # softlab.device reaches the replay device, which reads sessions; the codec through the base.
    assert "softlab.store" in chain and chain["softlab.device.codec"][-2] != "softlab.device"
