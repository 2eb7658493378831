"""The firmware's motor-driver wiring (docs/firmware.md): the default sign-magnitude mapping and
the thesis's Algorithm 1 (``make -C firmware DRIVER=1``), each run on the emulated ATmega328P
with a harness built for the same wiring; a mismatched pair turns the motor the wrong way."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="the emulated board needs Linux pseudo-terminals")

ROOT = Path(__file__).resolve().parent.parent


def _build(folder: Path, driver: int) -> Path:
    from softlab.device.avr import missing_toolchain

    missing = missing_toolchain()
    if missing:
        pytest.skip(f"firmware toolchain missing: {', '.join(missing)}")
    done = subprocess.run(["make", "-C", str(ROOT / "firmware"), f"BUILD={folder}",
                           f"DRIVER={driver}", "all"], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    return folder


@pytest.fixture(scope="module")
def builds(tmp_path_factory):
    return {d: _build(tmp_path_factory.mktemp(f"fw{d}"), d) for d in (0, 1)}


def _drives(monkeypatch, build_dir: Path):
    """The motor drives the harness read off the chip's pins after s0.6,-0.6,0 (and the counts).

    The harness turns the PWM and direction pins into a signed drive in -255..255 the way the
    wiring it was built for does; the plant's arm turns by it.
    """
    from softlab.device import avr, open_device

    monkeypatch.setattr(avr, "BUILD_DIR", build_dir)
    with open_device("avr://sperling-arm?noise=0&clock=virtual") as board:
        plant = board.emulator.plant
        board.set_counters(100)
        theta = plant.arm.theta.copy()
        board.set_speeds([0.6, -0.6, 0.0])
        board.clock.sleep(0.3)  # the chip's seconds: whatever the host's speed
        drives = [d for _, _, d in plant.drive_log if any(d)][-1]
        turned = plant.arm.theta - theta
        board.set_speeds([0.0, 0.0, 0.0])
        board.clock.sleep(0.2)
        reading = board.read_now()
        board.stop_all()
    return drives, turned, [reading["count1"] - 100, reading["count2"] - 100]


@pytest.mark.parametrize("driver", [0, 1])
def test_each_wiring_drives_the_motor_as_commanded(builds, monkeypatch, driver):
    drives, turned, counts = _drives(monkeypatch, builds[driver])
    assert drives == (153, -153, 0)          # round(255 x 0.6), signed as commanded
    assert turned[0] > 0 and counts[0] > 20  # pulled in, counts up
    assert counts[1] < -20                   # paid out, counts down


def test_algorithm_1_firmware_on_a_sign_magnitude_driver_turns_the_wrong_way(
        builds, monkeypatch, tmp_path):
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copy(builds[1] / "sperling_arm.elf", mixed)     # Algorithm 1's pins ...
    shutil.copy(builds[0] / "avr-harness", mixed)          # ... read as sign-magnitude
    drives, turned, counts = _drives(monkeypatch, mixed)
    # +0.6: PWM 153, direction low -> -153; -0.6: PWM 255 - 153 = 102, direction high -> +102.
    assert drives == (-153, 102, 0)
    assert turned[0] < 0 < counts[0]   # the motor pays out while the firmware counts up
