"""``softlab record``: virtual-time recordings, faults, replays, interrupts, a pty board."""

from __future__ import annotations

import json
import signal

import numpy as np
import pytest

from softlab.device import open_device
from softlab.protocols.record import record
from softlab.store import SessionReader

from .conftest import REPLAYS, assert_one_line_error, spawn, wait_for_file


def _load(path):
    with SessionReader(path) as r:
        data = r.stream()
        if r.has_stream("truth"):
            data.update({k: v for k, v in r.stream("truth").items() if k not in data})
        return data, r.summary()


def test_virtual_recording_has_exactly_duration_times_rate_samples(tmp_path, cli):
    path = tmp_path / "run.h5"
    result = cli("record", "--device", "sim://sperling-arm?seed=3&clock=virtual",
                 "--duration", "5", "--rate", "200", "-o", path, "--json")
    assert result.code == 0, result
    summary = json.loads(result.out)
    assert summary["samples"] == 1000 and summary["lost"] == 0 and summary["corrupt"] == 0
    assert summary["exit_status"] == "ok"
    data, _ = _load(path)
    np.testing.assert_array_equal(np.diff(data["seq"]), 1)
    np.testing.assert_allclose(np.diff(data["t"]), 1 / 200, atol=1e-9)
    np.testing.assert_allclose(data["t"] - data["board_time"],
                               data["t"][0] - data["board_time"][0], atol=1e-9)


def _record(url, path, duration=20.0, rate=500.0):
    with open_device(url) as dev:
        result = record(dev, path, duration, rate)
        counts = dev.link.transport.board.counts
    return result, counts


def test_corrupt_lines_are_rejected_and_counted(tmp_path):
    clean, _ = _record("sim://sperling-arm?seed=9&clock=virtual", tmp_path / "clean.h5")
    result, faults = _record("sim://sperling-arm?seed=9&clock=virtual&corrupt=0.01",
                             tmp_path / "dirty.h5")
    assert faults.garbled_lines > 50
    assert result.corrupt == faults.garbled_lines  # every garbled line rejected and counted
    assert result.lost == faults.garbled_samples    # their samples are missing, nothing else
    a, _ = _load(tmp_path / "clean.h5")
    b, _ = _load(tmp_path / "dirty.h5")
    keep = np.isin(a["seq"], b["seq"])
    assert keep.sum() == len(b["seq"]) == len(a["seq"]) - faults.garbled_samples
    for name in ("stretch1", "stretch2", "stretch3", "count1", "tip_z", "sensor_length2"):
        # Not one corrupt value entered the file: the rest is identical to the clean run.
        np.testing.assert_array_equal(a[name][keep], b[name])


class _Duplicating:
    """A transport that sends every 25th sample line twice (as a flaky USB bridge might)."""

    def __init__(self, inner):
        self.inner, self.seen, self.duplicated = inner, 0, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def read(self, timeout):
        data = self.inner.read(timeout)
        out = []
        for line in data.split(b"\n"):
            out.append(line)
            if line.startswith(b"D"):
                self.seen += 1
                if self.seen % 25 == 0:
                    out.append(line)
                    self.duplicated += 1
        return b"\n".join(out)


def test_duplicates_and_garbled_lines_are_both_counted_across_batches(tmp_path):
    """A duplicate is corrupt; the next batch must not overwrite that count with the link's."""
    with open_device("sim://sperling-arm?seed=9&clock=virtual&corrupt=0.01") as dev:
        dup = _Duplicating(dev.link.transport)
        dev.link.transport = dup
        result = record(dev, tmp_path / "dup.h5", 20.0, 500.0)
        faults = dup.inner.board.counts
    assert faults.garbled_lines > 50 and dup.duplicated > 300
    # A duplicate of a garbled line is garbled too (rejected by the link, not here).
    assert result.corrupt == faults.garbled_lines + dup.duplicated
    assert result.lost == faults.garbled_samples
    data, summary = _load(tmp_path / "dup.h5")
    assert summary["corrupt"] == result.corrupt
    assert len(data["seq"]) == 10000 - faults.garbled_samples
    assert np.all(np.diff(data["seq"]) > 0)


def test_dropped_lines_are_counted_exactly_from_sequence_numbers(tmp_path):
    result, faults = _record("sim://sperling-arm?seed=9&clock=virtual&drop=0.01",
                             tmp_path / "drop.h5")
    assert faults.dropped_samples > 50
    assert result.lost == faults.dropped_samples and result.corrupt == 0
    _, summary = _load(tmp_path / "drop.h5")
    assert summary["lost"] == faults.dropped_samples


def test_disconnect_ends_with_exit_3_and_keeps_every_sample(tmp_path, cli):
    path = tmp_path / "cut.h5"
    result = cli("record", "--device", "sim://sperling-arm?clock=virtual&disconnect_after=2",
                 "--duration", "10", "--rate", "100", "-o", path)
    assert result.code == 3 and "Traceback" not in result.err
    last = result.err.strip().splitlines()[-1]
    assert last == "softlab: error: lost the device: simulated disconnect after 2 s"
    data, summary = _load(path)
    assert summary["exit_status"] == "failed" and "disconnect" in summary["stop_reason"]
    # Every sample the board sent before the cable went is in the file.
    assert data["board_time"][-1] == pytest.approx(1.99, abs=1e-9)
    np.testing.assert_array_equal(np.diff(data["seq"]), 1)


def test_record_replay_record_gives_identical_samples(tmp_path, cli):
    a = tmp_path / "a.h5"
    b = tmp_path / "b.h5"
    c = tmp_path / "c.h5"
    assert cli("record", "--device", "sim://sperling-arm?seed=5&clock=virtual&drop=0.005",
               "--duration", "3", "--rate", "300", "-o", a).code == 0
    assert cli("record", "--device", f"replay://{a}?clock=virtual", "--duration", "100",
               "--rate", "300", "-o", b).code == 0
    assert cli("record", "--device", f"replay://{a}?clock=virtual&level=wire",
               "--duration", "100", "--rate", "300", "-o", c).code == 0
    da, sa = _load(a)
    for other in (b, c):
        db, sb = _load(other)
        assert set(da) == set(db)
        for name in da:
            if other == c and name in ("t", "host_time"):
                # Byte-level replay re-times the bytes from the recorded chunk times: the
                # host clock is reproduced to rounding, not bit for bit.
                np.testing.assert_allclose(da[name], db[name], rtol=0, atol=1e-12)
                continue
            np.testing.assert_array_equal(da[name], db[name], err_msg=f"{other.name}:{name}")
        assert sb["lost"] == sa["lost"] and sb["samples"] == sa["samples"]


def test_shipped_replays_decode_as_stored(tmp_path):
    """Byte-level replay of the shipped recordings reproduces their decoded samples."""
    for name in ("sperling-arm-idle", "sperling-arm-pull"):
        source = REPLAYS / f"{name}.h5"
        with open_device(f"replay://{source}?level=wire") as dev:
            out = tmp_path / f"{name}.h5"
            result = record(dev, out, 100.0, 100.0)
        assert result.exit_status == "ok"
        a, _ = _load(source)
        b, _ = _load(out)
        for key in ("seq", "board_time", "stretch1", "count1", "tip_y"):
            np.testing.assert_array_equal(a[key], b[key])


def test_pull_replay_shows_the_tendon_moving():
    data, _ = _load(REPLAYS / "sperling-arm-pull.h5")
    assert data["count1"].max() > 200 and data["count2"].max() == 0
    assert data["tip_y"].max() > 0.05


def test_existing_output_is_never_overwritten(tmp_path, cli):
    path = tmp_path / "keep.h5"
    path.write_bytes(b"precious")
    result = cli("record", "--device", "sim://sperling-arm?clock=virtual", "-o", path,
                 "--duration", "0.2")
    assert_one_line_error(result, 2, "already exists", "--force")
    assert path.read_bytes() == b"precious"
    assert cli("record", "--device", "sim://sperling-arm?clock=virtual", "-o", path,
               "--duration", "0.2", "--force").code == 0
    # Replaying a file into itself would destroy it: refused.
    result = cli("record", "--device", f"replay://{path}", "-o", path, "--force")
    assert_one_line_error(result, 2, "input of this command")


@pytest.mark.parametrize(("args", "words"), [
    (["--device", "ftp://x"], ["unknown device URL scheme 'ftp://'"]),
    (["--device", "sim://sperling-arm?corrupt=2"], ["option 'corrupt': must be between 0 and 1"]),
    (["--device", "sim://sperling-arm?clock=fast"],
     ["option 'clock': expected one of 'real', 'virtual'"]),
    (["--device", "sim://sperling-arm?colour=red"], ["unknown option 'colour'"]),
    (["--device", "sim://sperling-arm?seed=-1"], ["option 'seed'", "got -1"]),
    (["--device", "sim://sperling-arm?noise=nan"], ["option 'noise'", "finite"]),
    (["--device", "sim://sperling-arm?disconnect_after=inf"], ["finite"]),
    (["--device", "replay://data/replays/sperling-arm-idle.h5?speed=1e-300"],
     ["option 'speed'", "between 0.001"]),
    (["--duration", "inf"], ["--duration"]),
    (["--duration", "nan"], ["--duration"]),
    (["--rate", "0.5"], ["--rate"]),
    (["--rate", "100.5"], ["--rate"]),
    (["--rate", "nan"], ["--rate"]),
    (["--device", "sim://"], ["names no rig"]),
    (["--device", "/dev/no-such-port"], ["does not exist"]),
    (["--device", "replay://no-such.h5"], ["does not exist"]),
    (["--rate", "0"], ["--rate"]),
    (["--duration", "-3"], ["--duration"]),
    (["--rate", "fast"], ["--rate"]),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, cli, args, words):
    result = cli("record", *args, "-o", tmp_path / "x.h5")
    assert_one_line_error(result, 2, *words)
    assert not (tmp_path / "x.h5").exists()


def test_ctrl_c_stops_cleanly_and_keeps_every_sample(tmp_path):
    path = tmp_path / "int.h5"
    child = spawn("record", "--device", "sim://sperling-arm?seed=1", "--duration", "60",
                  "--rate", "200", "-o", path)
    wait_for_file(path, then_s=1.5)
    child.send_signal(signal.SIGINT)
    _, err = child.communicate(timeout=20)
    assert child.returncode == 130, err
    assert "Traceback" not in err
    with SessionReader(path) as r:
        s = r.summary()
        seq = r.stream(columns=["seq"])["seq"]
    assert s["exit_status"] == "interrupted" and s["complete"]
    assert s["samples"] == len(seq) > 100
    np.testing.assert_array_equal(np.diff(seq), 1)  # nothing dropped on the way out
    assert s["lost"] == 0


def test_record_from_a_board_on_a_pseudo_terminal(tmp_path):
    server = spawn("sim", "serve", "sperling-arm", "--seed", "3", "--duration", "20")
    try:
        pty = server.stdout.readline().strip()
        assert pty.startswith("/dev/"), pty
        path = tmp_path / "pty.h5"
        client = spawn("record", "--device", pty, "--duration", "1.5", "--rate", "200",
                       "-o", path, "--json")
        out, err = client.communicate(timeout=30)
        assert client.returncode == 0, err
        summary = json.loads(out)
        assert summary["board"] == "sperling-arm" and summary["rig"] == "sperling-arm"
        assert summary["lost"] == 0 and summary["corrupt"] == 0
        # The board's own clock: one sample every 5 ms, none missing (the count a loaded host
        # gathers in 1.5 s of its wall clock is not the test's business).
        with SessionReader(path) as r:
            board_time = r.stream(columns=["board_time"])["board_time"]
        assert summary["samples"] == len(board_time) > 100
        np.testing.assert_allclose(np.diff(board_time), 0.005, atol=1e-5)
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(10)


def test_a_thesis_firmware_board_is_polled(tmp_path, cli):
    """Protocol 0 (plain lines, no identification, no streaming) still records, by polling."""
    path = tmp_path / "thesis.h5"
    result = cli("record", "--device", "sim://sperling-arm?protocol=0&clock=virtual&seed=2",
                 "--rig", "sperling-arm", "--duration", "2", "--rate", "50", "-o", path,
                 "--json")
    assert result.code == 0, result
    summary = json.loads(result.out)
    assert summary["samples"] == 100 and summary["lost"] == 0 and summary["corrupt"] == 0
    assert summary["firmware"] == "unknown (protocol 0)"
    assert summary["truth"] == []  # a real board reports no ground truth
    data, _ = _load(path)
    np.testing.assert_allclose(np.diff(data["t"]), 0.02, atol=1e-9)
    assert np.all(data["stretch1"] > 1000)


def test_ctrl_c_twice_aborts_but_still_closes_the_file(tmp_path):
    path = tmp_path / "abort.h5"
    child = spawn("record", "--device", "sim://sperling-arm?seed=1", "--duration", "60",
                  "--rate", "200", "-o", path)
    wait_for_file(path, then_s=1.0)
    child.send_signal(signal.SIGINT)
    child.send_signal(signal.SIGINT)
    _, err = child.communicate(timeout=20)
    assert child.returncode == 130, err
    assert "Traceback" not in err
    with SessionReader(path) as r:
        s = r.summary()
    assert s["complete"] and s["exit_status"] == "interrupted" and s["samples"] > 0


def test_demo_runs_in_virtual_time(tmp_path, cli):
    """The whole demo once, and what each area's demo step leaves (one run instead of one per
    area: the steps are the suite's slowest minute otherwise)."""
    import math

    from softlab.formats.calibration import load_calibration
    from softlab.protocols import contact as pc

    result = cli("demo", "--output-dir", tmp_path, "--duration", "1", "--clock", "virtual")
    assert result.code == 0, result
    with SessionReader(tmp_path / "record.h5") as r:
        assert r.summary()["samples"] == 100 and r.complete
    text = " ".join((result.out + result.err).split())  # the console's lines, unwrapped
    # calibrate: a short sperling-cycles calibration
    assert load_calibration(tmp_path / "calibration.h5").rig == "sperling-arm"
    # estimate: the leaderboards of the demo's recording and of the shipped LVPCC recording
    assert "cc" in text and "counters" in text and "sperling-arm" in text
    assert "lvpcc-joint-configs.h5 --model all" in text
    # move and control: both sessions complete, the step's figure drawn
    for name in ("move", "control"):
        with SessionReader(tmp_path / f"{name}.h5") as r:
            assert r.summary()["exit_status"] == "ok"
    assert (tmp_path / "control.png").exists()
    # contact: a campaign, a random forest trained on it, six detections
    assert "random forest" in text and text.count("contact at") == 6
    for name in ("contact-campaign.h5", "contact-model.skops", "contact-detect.h5"):
        assert (tmp_path / name).exists()
    assert math.isfinite(pc.load_model(tmp_path / "contact-model.skops")["evaluation"][
        "grouped_accuracy"])
    # each step's output in the order of the steps (contact's from the demo's second process
    # where there are two cores, the steps after it held until it is shown)
    steps = ("--model all", "softlab demo: calibrating", "contact: a simulated campaign",
             "random forest", "contact at", "move (virtual time)", "control (virtual time)")
    positions = [text.index(s) for s in steps]
    assert positions == sorted(positions), positions


def test_a_port_that_is_no_softlab_board_is_a_clear_device_error(tmp_path, cli):
    # pyserial's loop:// echoes what the host sends: never a valid identification.
    result = cli("record", "--device", "loop://", "-o", tmp_path / "x.h5", "--duration", "1")
    assert result.code == 3 and "Traceback" not in result.err
    assert result.err.strip() == ("softlab: error: no identification from the board at loop:// "
                                  "within 0.5 s: is it a softlab board, and is the baud rate "
                                  "right?")
    assert not (tmp_path / "x.h5").exists()
