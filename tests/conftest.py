"""Shared test helpers: the in-process CLI runner (``cli``), the project's paths, ``spawn`` for
a CLI subprocess and ``assert_one_line_error``; each test opens its own simulator."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from softlab.cli import main

ROOT = Path(__file__).resolve().parent.parent
REPLAYS = ROOT / "data" / "replays"
SOFTLAB = [sys.executable, "-m", "softlab.cli"]


#: The files that take longest, run first (the most CPU and waiting on a loaded 2-core machine,
#: measured per file in one `make test`): ``make test`` hands whole files to its parallel workers
#: (pytest-xdist, --dist loadfile --no-loadscope-reorder) in collection order, so the long ones
#: start at once and the short ones fill in after them.
SLOW_FILES_FIRST = (
    "test_firmware.py", "test_contact.py", "test_record.py", "test_rod.py", "test_readme.py",
    "test_readme_isupport_contact.py", "test_estimate_rod.py", "test_estimate_many.py",
    "test_packaging.py", "test_wire_kernel.py", "test_control.py", "test_signals.py",
    "test_demo_parallel.py",
    "test_calibration_cli.py", "test_sim_lvpcc.py", "test_contact_features.py",
    "test_sim_arm_table.py", "test_truth_sources.py", "test_figures.py", "test_compression.py",
    "test_tracking.py", "test_conformance.py", "test_streams.py",
)


def build_firmware() -> str:
    """Build the firmware and its emulator harness (cached by make) and return the build's
    output; one build at a time in firmware/build, whatever runs beside (pytest-xdist
    workers). Skips where the toolchain is missing."""
    import fcntl

    from softlab.device.avr import BUILD_DIR, missing_toolchain

    missing = missing_toolchain()
    if missing:
        pytest.skip(f"firmware toolchain missing: {', '.join(missing)} "
                    "(install them, or run `make toolchain` as root)")
    BUILD_DIR.mkdir(parents=True, exist_ok=True)
    with open(BUILD_DIR / ".build-lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        done = subprocess.run(["make", "-C", str(ROOT / "firmware"), "all"],
                              capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout + done.stderr


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: else as found


class CliResult:
    def __init__(self, code: int, out: str, err: str):
        self.code, self.out, self.err = code, out, err

    def __repr__(self) -> str:
        return f"CliResult(code={self.code}, err={self.err!r})"


@pytest.fixture
def cli(capsys):
    """Run the CLI in-process: cli("record", "-o", path) -> CliResult."""

    def run(*args: str) -> CliResult:
        code = main([str(a) for a in args])
        captured = capsys.readouterr()
        return CliResult(code, captured.out, captured.err)

    return run


def spawn(*args: str, **kwargs) -> subprocess.Popen:
    """The CLI in a child process (for signals and crashes)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "120"}
    return subprocess.Popen([*SOFTLAB, *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT, **kwargs)


def wait_for_file(path: Path, then_s: float, timeout_s: float = 20.0) -> None:
    """Wait until a child process has started writing ``path`` (its partial file
    ``path.part`` or the file itself), then ``then_s`` more seconds."""
    part = path.with_name(path.name + ".part")
    deadline = time.monotonic() + timeout_s
    while not (path.exists() or part.exists()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert path.exists() or part.exists(), f"{path} was never created"
    time.sleep(then_s)


def assert_one_line_error(result: CliResult, code: int = 2, *words: str) -> None:
    assert result.code == code, result
    assert "Traceback" not in result.err
    lines = [line for line in result.err.splitlines() if line.strip()]
    assert len(lines) == 1, result.err
    assert lines[0].startswith("softlab: error: "), lines[0]
    for w in words:
        assert w in lines[0], (w, lines[0])


def hard_sample_block(more: bool = False):
    """(seq, board_us, values, formats): 4,000 sample rows an encoder must write as the
    codec's printf loop does: every format the twins use, signs, negative zero, exact ties,
    near-ties, large values, NaN; ``more`` adds negative near-ties, values near 2**52 units of
    the last digit, an infinity and a %d beyond 2**52."""
    import numpy as np

    rng = np.random.default_rng(0)
    formats = ["%.7f"] * 3 + ["%d"] * 2 + ["%.1f", "%.6f", "%.5f", "%.0f", "%.9f"]
    n = 4000
    v = rng.normal(0, 1, (n, len(formats))) * 10.0 ** rng.integers(-9, 7, (n, len(formats)))
    v[::7, 0] = -0.0
    v[::11, 1] = -3e-9            # -0.0000000
    v[::13, 2] = 0.125            # not a tie at 7 places
    v[::17, 5] = 2.25             # an exact tie at one place: printf rounds half to even
    v[::19, 8] = 0.5
    v[::23, 3] = -0.7             # %d truncates toward zero: 0
    v[::29, 4] = 1e6 + 0.999
    v[::31, 6] = 0.1234565        # within rounding of a half at 6 places
    if more:
        v[::37, 7] = -123456.000005   # a near-tie, negative
        v[::41, 9] = 4503599.627370495  # near 2**52 units of the last digit
    v[5, 6], v[9, 9] = np.nan, 1e300
    if more:
        v[12, 1], v[15, 3] = np.inf, -4.5e15
    seq = (np.arange(n) + 2**32 - 100) % 2**32
    board_us = rng.integers(0, 2**32, n)
    return seq, board_us, v, formats
