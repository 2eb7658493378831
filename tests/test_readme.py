"""The README's "Using it" section is one session that works as written: every command line,
in order, from an empty folder outside the checkout, against the installed package (virtual
clock and the short durations of ``benchmarks/readme_session.py`` appended, nothing else), exits
0, and every file it writes opens as what it is."""

from __future__ import annotations

import importlib.util
import json
import zipfile

import pytest

from .conftest import ROOT

_spec = importlib.util.spec_from_file_location("readme_session",
                                               ROOT / "benchmarks" / "readme_session.py")
session = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(session)


def _opens(path) -> str:
    """Open one output as what it is (raises when it does not); returns its kind."""
    import numpy as np

    from softlab.store import SessionReader, file_format

    suffix = path.suffix
    if suffix == ".h5":
        if file_format(path) == "softlab-calibration":
            from softlab.formats.calibration import load_calibration

            cal = load_calibration(path)  # sensors, or a law's constants (photocells.h5)
            assert cal.rig and (cal.sensors or cal.params), path
            return "calibration"
        with SessionReader(path) as r:
            assert r.complete and r.exit_status == "ok", (path, r.exit_status)
        return "session"
    if suffix == ".png":
        data = path.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000, path
        return "png"
    if suffix == ".skops":
        from softlab.formats.contact_model import load_model

        assert load_model(path)["pipeline"] is not None
        return "contact model"
    if suffix == ".mat":
        from scipy.io import loadmat

        assert "samples" in loadmat(path)
        return "mat"
    if suffix == ".csv":
        header = path.read_text().splitlines()[0]
        assert header.startswith("t [s]") or "[" in header, path
        np.loadtxt(path, delimiter=",", skiprows=1, max_rows=3, usecols=0)
        return "csv"
    if suffix == ".json":
        json.loads(path.read_text())
        return "json"
    assert not zipfile.is_zipfile(path)
    return "other"


def _files(line: str) -> tuple[set[str], set[str]]:
    """(the files a line reads, the files it writes): ``-o FILE`` (a calibration also writes
    FILE-run.h5, its session), every other ``.h5``/``.skops`` word (``replay://FILE`` too)."""
    args = session.command(line)
    reads, writes = set(), set()
    for i, a in enumerate(args):
        name = a.split("://", 1)[-1].split("?", 1)[0]
        if not name.endswith((".h5", ".skops")):
            continue
        if args[i - 1] in ("-o", "--output"):
            writes.add(name)
            if args[1] == "calibrate":
                writes.add(name.removesuffix(".h5") + "-run.h5")
        else:
            reads.add(name)
    return reads, writes


def test_the_readme_lines_are_one_session():
    lines = session.session_lines()
    assert len(lines) >= 25
    assert not any("protocols/" in line for line in lines)  # built-in names, anywhere
    made: set[str] = set()
    for line in lines:  # every input a line names is made by an earlier line
        reads, writes = _files(line)
        assert reads <= made, (line, reads - made)
        made |= writes
    assert {"run1.h5", "cal.h5", "p1-run.h5", "material.h5", "taut.h5", "ws.h5"} <= made


@pytest.mark.timeout(1500)
def test_every_readme_line_runs_outside_the_checkout(tmp_path):
    """Each line in its own process (the installed ``softlab`` script), as a user types it."""
    import sys
    from pathlib import Path

    exe = str(Path(sys.executable).parent / "softlab")
    results = session.run(session.session_lines(), tmp_path, short=True, softlab=exe)
    for line, _wall, _rig, code, tail in results:
        assert code == 0, (line, tail)
    assert len(results) == len(session.session_lines())
    seen = sorted(p for p in tmp_path.rglob("*") if p.is_file())
    kinds = {p.name: _opens(p) for p in seen}
    assert {"run1.h5", "copy.h5", "cal.h5", "lvpcc.h5", "campaign.h5", "contact-model.skops",
            "taut.h5", "steer.h5", "run1.mat", "run1.png", "live.png"} <= set(kinds)
    assert kinds["cal.h5"] == "calibration" and kinds["contact-model.skops"] == "contact model"
    assert not (tmp_path / "protocols").exists()
