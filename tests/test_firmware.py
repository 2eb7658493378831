"""The board's firmware on an emulated ATmega328P (``avr://sperling-arm``), end to end.

The real sketch of ``firmware/`` runs in simavr behind a pseudo-terminal; the host talks to it
through the ordinary serial stack. Skipped, with the reason, where the toolchain (avr-gcc, the
Arduino core, libsimavr) is missing and cannot be installed: ``make test`` installs it as root.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from softlab.device.codec import encode_line
from softlab.errors import ProtocolError

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="the emulated board needs Linux pseudo-terminals")

ROOT = Path(__file__).resolve().parent.parent
URL = "avr://sperling-arm"
CHANNELS = ["stretch1", "stretch2", "stretch3", "count1", "count2", "count3"]
TRUTH = ["tip_x", "tip_y", "tip_z", "sensor_length1", "sensor_length2", "sensor_length3"]


@pytest.fixture(scope="module")
def build():
    """Build the firmware and the harness (cached by make); the build's output."""
    from softlab.device.avr import missing_toolchain

    missing = missing_toolchain()
    if missing:
        pytest.skip(f"firmware toolchain missing: {', '.join(missing)} "
                    "(install them, or run `make toolchain` as root)")
    done = subprocess.run(["make", "-C", str(ROOT / "firmware"), "all"], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout + done.stderr


@pytest.fixture(scope="module")
def board(build):
    """One emulated board for the protocol tests, without ADC noise."""
    from softlab.device import open_device

    device = open_device(URL + "?noise=0")
    yield device
    device.close()


def _raw(board, payload: str, check: bool = True, prefix: bytes = b"K") -> bytes:
    board.link.send_raw(encode_line(payload, check=check))
    reply = board.link.wait_reply((prefix,), 1.0)
    assert reply is not None, f"no reply to {payload!r}"
    return reply


def _error(board, line: bytes) -> str:
    board.link.send_raw(line)
    with pytest.raises(ProtocolError) as info:
        board.link.wait_reply((b"K", b"R", b"I"), 1.0)
    return str(info.value)


# --- build ---------------------------------------------------------------------------------
def test_the_firmware_builds_without_warnings_and_fits_an_uno(build, tmp_path):
    # A clean build, core included (-Wall -Wextra; new.cpp of the core: -Wno-unused-parameter).
    done = subprocess.run(["make", "-C", str(ROOT / "firmware"), f"BUILD={tmp_path}", "firmware"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "warning" not in (done.stdout + done.stderr).lower()
    size = re.search(r"flash (\d+) of 32256 bytes .*RAM (\d+) of 2048 bytes", done.stdout)
    assert size, done.stdout
    flash, ram = map(int, size.groups())
    assert flash < 32256 // 2 and ram < 2048 // 2  # room to grow on an Uno


# --- identification, readings, errors --------------------------------------------------------
def test_the_board_identifies_itself_without_truth_channels(board):
    assert board.info.board == "sperling-arm"
    assert board.info.protocol == 1
    assert board.info.firmware.startswith("softlab-fw-")
    wire = [(n, "ohm" if n.startswith("stretch") else "count") for n in CHANNELS]
    assert list(board.info.channels) == wire  # what the firmware says: no truth on the wire
    # The plant's ground truth (the EM tracker's part) is added on the host side.
    assert board.channel_names == CHANNELS + TRUTH
    assert board.kind == "avr"
    reply = _raw(board, "i", prefix=b"I")
    assert reply.decode().startswith("Isperling-arm,softlab-fw-")


def test_a_reading_converts_the_divider_with_eq_4_1(board):
    plant = board.emulator.plant
    try:
        plant.sensor_override = [2500.0, 0.0, 5000.0]
        time.sleep(0.1)  # a plant period and an ADC round
        reading = board.read_now()
    finally:
        plant.sensor_override = [None] * 3
    # 2.5 V on a 5 V, 10-bit ADC: 511 counts (simavr: floor(mV * 1023 / 5000)), then eq 4.1.
    assert reading["stretch1"] == round(2000 * (1023 / 511 - 1), 1) == 2003.9
    assert np.isnan(reading["stretch2"])  # adc 0: no conversion
    assert reading["stretch3"] == 0.0  # full scale
    time.sleep(0.1)
    rest = board.read_now()
    assert all(1000 < rest[f"stretch{i}"] < 10000 for i in (1, 2, 3))


def test_protocol_errors_are_answered_with_their_codes(board):
    assert "board error 4" in _error(board, b"r*0000\n")             # bad check
    assert "board error 4" in _error(board, b"r*12\n")               # malformed check
    assert "board error 1" in _error(board, encode_line("q"))        # unknown command
    assert "board error 3" in _error(board, encode_line("s2,0,0"))   # speed out of range
    assert "board error 3" in _error(board, encode_line("g2001"))    # rate out of range
    assert "board error 3" in _error(board, encode_line("w60001"))   # watchdog out of range
    assert "board error 3" in _error(board, encode_line("a99999999999"))  # beyond int32
    assert "board error 2" in _error(board, encode_line("s0.1,0.2"))  # wrong count
    assert "board error 2" in _error(board, encode_line("gabc"))      # not a number
    assert "board error 2" in _error(board, encode_line("r5"))        # takes no argument
    assert "board error 6" in _error(board, encode_line("k" + "0" * 120))  # longer than a line
    # A person typing: no check, still accepted, and answered with a checked line.
    assert _raw(board, "k", check=False) == b"Kk"
    assert board.read_now()["count1"] == board.read_now()["count1"]  # still answering


# --- polling and streaming -------------------------------------------------------------------
def test_polling_at_100_hz_answers_every_request(board):
    period, n = 0.01, 200
    latencies = []
    start = time.monotonic()
    for k in range(n):
        t_next = start + k * period
        time.sleep(max(0.0, t_next - time.monotonic()))
        t = time.perf_counter()
        board.read_now()
        latencies.append(time.perf_counter() - t)
    elapsed = time.monotonic() - start
    assert elapsed < n * period + 0.5  # kept the rate
    assert board.stats.corrupt == 0 and board.link.corrupt == 0
    # About 2 ms at 500 kbaud: the command, the reply's 35 bytes, the emulator's time slices.
    assert np.median(latencies) < 0.010, np.percentile(latencies, [50, 90, 99])


def test_record_streams_500_hz_from_the_emulated_board(build, cli, tmp_path):
    from softlab.store import SessionReader

    path = tmp_path / "avr.h5"
    result = cli("record", "--device", URL, "--rate", "500", "--duration", "3", "-o", path,
                 "--json")
    assert result.code == 0, result
    summary = json.loads(result.out)
    assert summary["board"] == "sperling-arm" and summary["firmware"].startswith("softlab-fw-")
    assert summary["lost"] == 0 and summary["corrupt"] == 0
    # 3 s at 500 Hz: 1500 samples when the emulator keeps real time (a loaded machine slows it)
    assert 1000 <= summary["samples"] <= 1560, summary["samples"]
    assert summary["channels"] == CHANNELS and summary["truth"] == TRUTH
    with SessionReader(path) as reader:
        data = reader.stream("samples")
        truth = reader.stream("truth")
    assert np.all(np.diff(data["seq"]) == 1)
    assert len(truth["tip_z"]) == len(data["t"]) and np.all(truth["tip_z"] > 0.19)  # at rest
    step = np.diff(data["board_time"])
    span = data["board_time"][-1] - data["board_time"][0]
    assert len(step) == pytest.approx(span * 500, abs=1)  # the chip kept 500 Hz, exactly
    assert np.median(step) == pytest.approx(0.002, abs=20e-6)
    assert step.max() < 0.0035  # the chip keeps its schedule
    assert np.all(np.isfinite(data["stretch1"])) and np.all(data["count1"] == 0)


# --- actuators and the watchdog --------------------------------------------------------------
def test_the_watchdog_stops_the_motors_when_the_host_goes_silent(board):
    plant = board.emulator.plant
    board.link.request("w", 400, timeout=0.5)
    time.sleep(0.05)  # the plant has heard of that line
    try:
        before = plant.state.last_line_t
        board.set_speeds([0.4, 0.0, -0.3])
        deadline = time.monotonic() + 0.5
        while plant.state.last_line_t == before and time.monotonic() < deadline:
            time.sleep(0.001)
        t_command = plant.state.last_line_t  # emulated time the chip got the command
        time.sleep(0.05)
        assert plant.state.drives == (102, 0, -77)  # round(0.4 * 255), round(-0.3 * 255)
        time.sleep(0.6)  # silence
        with plant.lock:
            log = list(plant.drive_log)
        stops = [(t, d) for t, _, d in log if t > t_command and d == (0, 0, 0)]
        assert stops, log[-3:]
        delay = stops[0][0] - t_command
        assert 0.4 <= delay <= 0.4 + 0.002, delay  # within the timeout (+ a 0.5 ms slice)
        board.link.pump(0.05)
        assert any(text.startswith("E5,") for _, text in board.link.alerts)
        first = board.read_now()
        time.sleep(0.2)
        assert board.read_now()["count1"] == first["count1"]  # really stopped
    finally:
        board.stop_all()
        board.link.request("w", 1000, timeout=0.5)


def test_counters_follow_the_drive_direction_and_targets_are_reached(board):
    plant = board.emulator.plant
    board.set_counters(100)
    start = plant.state.pulses.copy()
    board.set_speeds([0.6, -0.6, 0.0])
    time.sleep(0.3)
    board.set_speeds([0.0, 0.0, 0.0])
    time.sleep(0.4)  # coast to a stop (time constant 50 ms)
    reading = board.read_now()
    pulses = plant.state.pulses - start
    assert reading["count1"] - 100 == pulses[0] > 20  # pulled in: counts up
    assert reading["count2"] - 100 == -pulses[1] < -20  # paid out: counts down
    assert reading["count3"] == 100
    target = np.array([reading["count1"] + 40, reading["count2"] + 25, 90])
    board.set_targets(target)
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        reading = board.read_now()  # also feeds the watchdog
        time.sleep(0.05)
    counts = np.array([reading["count1"], reading["count2"], reading["count3"]])
    assert np.all(np.abs(counts - target) <= 1), (counts, target)
    board.stop_all()


def test_calibrate_pulls_every_tendon_to_its_stop_then_sets_the_counters(board):
    plant = board.emulator.plant
    board.calibrate_counters(500)
    deadline = time.monotonic() + 6.0
    while True:
        time.sleep(0.1)
        reading = board.read_now()  # also feeds the watchdog
        done = plant.state.drives == (0, 0, 0) and reading["count1"] == 500
        if done or time.monotonic() > deadline:
            break
    assert [reading[f"count{i}"] for i in (1, 2, 3)] == [500, 500, 500]
    assert plant.state.drives == (0, 0, 0)
    travel = plant.arm.spool_radius * plant.arm.theta
    assert np.allclose(travel, 0.040, atol=1e-6)  # every tendon at the arm's full compression
    # Back to a slack arm for whoever uses the board next.
    board.set_speeds([-1.0, -1.0, -1.0])
    time.sleep(1.4)
    board.stop_all()


# --- the colleagues' protocols against the real firmware ---------------------------------------
def test_control_steps_a_tendon_on_the_emulated_board(build, cli, tmp_path):
    result = cli("control", "--device", URL, "--tendon", "1", "--step", "-0.01",
                 "--duration", "2.5", "--no-plot", "-o", tmp_path / "control.h5", "--json")
    assert result.code == 0, result
    summary = json.loads(result.out)
    assert summary["exit_status"] == "ok"
    (step,) = summary["steps"]
    assert abs(step["final_m"] - step["target_m"]) < 1e-3, step


def test_calibrate_fits_the_sensors_of_the_emulated_board(build, cli, tmp_path):
    result = cli("calibrate", "--device", URL, "--protocol", "sperling-cycles", "--cycles", "2",
                 "--steps", "3", "--settle", "0.5", "--set", "read_s=0.25",
                 "-o", tmp_path / "cal.h5", "--json")
    assert result.code == 0, result
    report = json.loads(result.out)
    assert [s["sensor"] for s in report["sensors"]] == CHANNELS[:3]
    for sensor in report["sensors"]:
        assert sensor["r2"] > 0.99 and sensor["residual_rmse_m"] < 0.001, sensor


def test_record_without_the_plants_truth(build, cli, tmp_path):
    result = cli("record", "--device", URL + "?truth=0", "--duration", "0.5", "-o",
                 tmp_path / "bare.h5", "--json")
    assert result.code == 0, result
    summary = json.loads(result.out)
    assert summary["channels"] == CHANNELS and summary["truth"] == []
