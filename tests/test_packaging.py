"""The package works once installed: the wheel carries the rig and protocol files.

Builds the wheel from a copy of the sources (nothing is written into the checkout), installs it
into a fresh virtual environment outside the checkout, and runs ``softlab rigs``, a 1 s
``softlab record`` and ``softlab calibrate --protocol sperling-cycles`` from another folder.
Offline: no build isolation, no index; the fresh environment sees the current one's
third-party packages through a ``.pth`` line but not its (editable) softlab.
"""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.packaging


def _setuptools_version() -> tuple[int, ...]:
    try:
        from importlib.metadata import version

        return tuple(int(p) for p in version("setuptools").split(".")[:2])
    except Exception:  # noqa: BLE001 - not installed, or an odd version string
        return (0,)


def test_every_package_is_listed_in_pyproject():
    """pyproject.toml lists the packages (the data packages need explicit package-dir entries);
    one added under softlab/ but not listed would be missing from the wheel."""
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "softlab").rglob(
        "__init__.py")}
    assert found <= listed, sorted(found - listed)
    assert {"softlab._rigs", "softlab._protocols"} <= listed


def test_builtin_files_come_from_the_package():
    from softlab.protocols.files import PROTOCOLS_DIR, builtin_protocols
    from softlab.rigs import RIGS_DIR, builtin_rig_names

    assert "sperling-arm" in builtin_rig_names() and "sperling-cycles" in builtin_protocols()
    if "SOFTLAB_DATA" not in os.environ:
        assert RIGS_DIR.samefile(ROOT / "data" / "rigs")  # editable: the checkout's own folder
        assert PROTOCOLS_DIR.samefile(ROOT / "protocols")


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, Path]:
    """(the fresh environment's bin folder, a work folder outside the checkout)."""
    if _setuptools_version() < (77,):
        pytest.skip("building the wheel offline needs setuptools >= 77 in this environment "
                    "(make setup installs it with the dev extras)")
    tmp = tmp_path_factory.mktemp("packaging")
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    shutil.copytree(ROOT / "softlab", src / "softlab", ignore=ignore)
    shutil.copytree(ROOT / "data" / "rigs", src / "data" / "rigs", ignore=ignore)
    shutil.copytree(ROOT / "protocols", src / "protocols", ignore=ignore)
    shutil.copytree(ROOT / "firmware", src / "firmware",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "build"))
    wheels = tmp / "wheels"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "SOFTLAB_DATA")}
    run = dict(capture_output=True, text=True, env=env, timeout=120)
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                            "--no-build-isolation", "--no-index", "-q", "-w", str(wheels),
                            str(src)], cwd=tmp, **run)
    assert built.returncode == 0, built.stderr[-2000:]
    (wheel,) = wheels.glob("softlab-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "softlab/_rigs/sperling-arm.toml" in names, names
    assert "softlab/_protocols/sperling-cycles.toml" in names, names
    assert "softlab/_firmware/sperling_arm/sperling_arm.ino" in names, names
    assert "softlab/_firmware/Makefile" in names, names

    venv = tmp / "venv"
    made = subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], **run)
    assert made.returncode == 0, made.stderr
    py = venv / "bin" / "python"
    target_site = subprocess.run([str(py), "-c", "import site; print(site.getsitepackages()[0])"],
                                 **run).stdout.strip()
    # The third-party packages of this environment, not its softlab: a plain path line does
    # not run that folder's own .pth files (the editable install's finder).
    Path(target_site, "_softlab_test_deps.pth").write_text(
        "\n".join(site.getsitepackages()) + "\n")
    inst = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q",
                           "--no-deps", "--no-index", str(wheel)], cwd=tmp, **run)
    assert inst.returncode == 0, inst.stderr[-2000:]
    work = tmp / "elsewhere"
    work.mkdir()
    where = subprocess.run([str(py), "-c", "import softlab; print(softlab.__file__)"],
                           cwd=work, **run)
    assert Path(where.stdout.strip()).is_relative_to(venv), where
    return venv / "bin", work


def _softlab(installed, *args: str) -> subprocess.CompletedProcess:
    bindir, work = installed
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "SOFTLAB_DATA")}
    env["COLUMNS"] = "200"
    return subprocess.run([str(bindir / "softlab"), *args], cwd=work, capture_output=True,
                          text=True, env=env, timeout=120)


def test_installed_rigs_lists_the_builtin_rigs(installed):
    res = _softlab(installed, "rigs")
    assert res.returncode == 0, res.stderr
    for name in ("sperling-arm", "squishy", "lvpcc-joint", "isupport", "tensile"):
        assert name in res.stdout


def test_installed_firmware_export_and_the_avr_hint(installed):
    res = _softlab(installed, "firmware", "export", "fw")
    assert res.returncode == 0, res.stderr
    assert "sperling_arm.ino" in res.stdout and "Makefile" in res.stdout
    res = _softlab(installed, "record", "-d", "avr://sperling-arm", "--duration", "1", "-o",
                   "fw.h5")
    assert res.returncode == 3, res.stderr
    assert "softlab firmware export DIR && make -C DIR" in res.stderr, res.stderr
    assert "SOFTLAB_FIRMWARE_BUILD=DIR/build" in res.stderr


def test_installed_record_one_second(installed):
    res = _softlab(installed, "record", "-d", "sim://sperling-arm?seed=1&clock=virtual",
                   "--duration", "1", "--rate", "100", "-o", "run.h5", "--json")
    assert res.returncode == 0, res.stderr
    import json

    summary = json.loads(res.stdout)
    assert summary["rig"] == "sperling-arm" and summary["exit_status"] == "ok"
    assert 95 <= summary["samples"] <= 101


def test_installed_calibrate_builtin_protocol(installed):
    res = _softlab(installed, "calibrate", "-d", "sim://sperling-arm?seed=1&clock=virtual",
                   "--protocol", "sperling-cycles", "--cycles", "2", "--steps", "3",
                   "--settle", "1.5", "--set", "read_s=0.5", "-o", "cal.h5")
    assert res.returncode == 0, res.stderr
    assert (installed[1] / "cal.h5").is_file()
