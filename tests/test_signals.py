"""SIGTERM and SIGHUP stop a run like Ctrl-C: stop-all on the wire, file closed, 128 + signal."""

from __future__ import annotations

import signal

import numpy as np
import pytest

from softlab.store import SessionReader

from .conftest import spawn, wait_for_file

RUNS = {
    "control": ["control", "--device", "sim://sperling-arm?seed=2", "--tendon", "1", "--step",
                "-0.010", "--duration", "60"],
    "record": ["record", "--device", "sim://sperling-arm?seed=1", "--duration", "60", "--rate",
               "200"],
}


def _tx_lines(path) -> list[bytes]:
    """Every command the host sent, in order."""
    with SessionReader(path) as r:
        chunks = r.wire_chunks("tx")
    return [line for _, data in chunks for line in data.split(b"\n") if line]


@pytest.mark.parametrize("command, signum, code", [("control", signal.SIGTERM, 143),
                                                   ("record", signal.SIGHUP, 129)])
def test_a_stop_signal_stops_like_ctrl_c(tmp_path, command, signum, code):
    path = tmp_path / "run.h5"
    child = spawn(*RUNS[command], "-o", path)
    wait_for_file(path, then_s=1.0)
    child.send_signal(signum)
    _, err = child.communicate(timeout=30)
    assert child.returncode == code, err
    assert "Traceback" not in err and "interrupted" in err
    with SessionReader(path) as r:
        s = r.summary()
        kinds = [k for _, k, _ in r.events()]
        seq = r.stream(columns=["seq"])["seq"]
    assert s["complete"] and s["exit_status"] == "interrupted"
    assert signal.Signals(signum).name in s["stop_reason"]
    assert kinds[-1] == "stop"
    assert s["samples"] == len(seq) > 50
    np.testing.assert_array_equal(np.diff(seq), 1)  # nothing dropped on the way out
    lines = _tx_lines(path)
    stops = [i for i, line in enumerate(lines) if line.startswith(b"x")]
    assert stops, "no stop-all on the wire"
    if command == "control":
        speeds = [i for i, line in enumerate(lines) if line.startswith(b"s")]
        assert speeds and stops[-1] > speeds[-1], "no stop-all after the last speed command"
