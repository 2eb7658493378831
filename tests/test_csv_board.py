"""csv://PORT: a lab's own sketch printing a,b,c lines, on a pseudo-terminal."""

import os
import threading
import time
import tty

import numpy as np
import pytest

from softlab.device import open_device
from softlab.errors import BadInput
from softlab.protocols import record as rec
from softlab.store import SessionReader

from .conftest import assert_one_line_error

GAIN = 5.0 / 1023


class Sketch:
    """Prints lines on a pty as an Arduino would: a half line first, then every 10 ms."""

    def __init__(self, lines):
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        os.close(slave)
        self.lines = lines
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        os.write(self.master, b"3,1\n")  # the tail of a line from before the reset
        for line in self.lines:
            if self.stop.is_set():
                return
            try:
                os.write(self.master, line)
            except OSError:
                return
            time.sleep(0.01)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(2)
        os.close(self.master)


def _rig_with_time(tmp_path):
    text = (open_device.__globals__["load_rig"]("arduino-csv").text
            .replace('columns = ["a", "b", "c"]', 'columns = ["ms", "a", "b", "c"]\n'
                     'time_column = "ms"\ntime_unit_s = 0.001'))
    path = tmp_path / "timed.toml"
    path.write_text(text.replace('name = "arduino-csv"', 'name = "arduino-csv-timed"'))
    return path


def test_a_three_channel_sketch_is_recorded_in_volts(tmp_path):
    lines = [f"{k % 1024},{(2 * k) % 1024},512\n".encode() for k in range(400)]
    lines.insert(50, b"12,oops,3\n")     # a garbled line
    lines.insert(60, b"1,2\n")           # a short one
    out = tmp_path / "run.h5"
    with Sketch(lines) as sketch:
        with open_device(f"csv://{sketch.path}?baud=115200", "arduino-csv") as dev:
            assert dev.channel_names == ["a", "b", "c"] and not dev.can_actuate
            result = rec.record(dev, out, 1.5, 100.0)
    assert result.exit_status == "ok" and result.corrupt == 2
    with SessionReader(out) as r:
        s = r.stream("samples")
        assert r.units()["a"] == "V"
    assert 50 <= len(s["t"]) <= 160
    np.testing.assert_allclose(s["c"], 512 * GAIN)
    # a and b are the sketch's counts k and 2k, converted by the rig's linear conversion
    k = np.round(s["a"] / GAIN)
    np.testing.assert_allclose(s["b"], ((2 * k) % 1024) * GAIN, atol=1e-12)
    assert np.all(np.diff(k) == 1) or np.all(np.diff(k)[np.diff(k) != 1] < 0)


def test_lost_lines_are_judged_from_the_sketchs_clock(tmp_path):
    ms = [10 * k for k in range(300) if k not in (100, 101, 102, 200)]  # four lines lost
    lines = [f"{t},1,2,3\n".encode() for t in ms]
    out = tmp_path / "run.h5"
    with Sketch(lines) as sketch:
        with open_device(f"csv://{sketch.path}", _rig_with_time(tmp_path)) as dev:
            result = rec.record(dev, out, 2.5, 100.0)
    with SessionReader(out) as r:
        s = r.stream("samples")
    np.testing.assert_allclose(np.diff(s["board_time"])[np.diff(s["seq"]) == 1], 0.01)
    # the lost lines the recording spans (how many lines it sees depends on the host's pace)
    k = np.round(s["board_time"] / 0.01).astype(int)
    lost = [run for run in ([100, 101, 102], [200]) if k[0] < run[0] and run[-1] < k[-1]]
    assert lost, "the recording ended before the first lost line"
    gaps = np.diff(s["seq"])
    assert sorted(gaps[gaps > 1].tolist()) == sorted(len(run) + 1 for run in lost)
    assert result.lost == sum(len(run) for run in lost)


def test_control_on_a_csv_board_is_refused_in_one_line(tmp_path, cli):
    with Sketch([b"1,2,3\n"] * 50) as sketch:
        res = cli("control", "--device", f"csv://{sketch.path}", "--rig", "arduino-csv",
                  "--step", "-0.01", "--duration", "1",
                  "-o", tmp_path / "c.h5")
    assert_one_line_error(res, 2, "cannot move actuators")
    assert not (tmp_path / "c.h5").exists()


def test_csv_urls_need_a_rig_and_a_port(tmp_path):
    with pytest.raises(BadInput, match="--rig"):
        open_device("csv:///dev/null")
    with pytest.raises(BadInput, match="names no port"):
        open_device("csv://", "arduino-csv")
    with pytest.raises(BadInput, match="no \\[csv\\] table"):
        with Sketch([]) as sketch:
            open_device(f"csv://{sketch.path}", "sperling-arm")
