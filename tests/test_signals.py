"""SIGTERM and SIGHUP stop a run like Ctrl-C: stop-all on the wire, file closed, 128 + signal."""

from __future__ import annotations

import signal

import numpy as np
import pytest

from softlab.store import SessionReader

from .conftest import spawn, wait_for_file


def _tx_lines(path) -> list[tuple[float, bytes]]:
    """Every command the host sent, with the time its chunk went out."""
    with SessionReader(path) as r:
        chunks = r.wire_chunks("tx")
    return [(t, line) for t, data in chunks for line in data.split(b"\n") if line]


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_stop_signal_during_control_sends_stop_all_and_closes_the_file(tmp_path, signum, code):
    path = tmp_path / "ctl.h5"
    child = spawn("control", "--device", "sim://sperling-arm?seed=2", "--tendon", "1",
                  "--step", "-0.010", "--duration", "60", "-o", path)
    wait_for_file(path, then_s=2.0)
    child.send_signal(signum)
    _, err = child.communicate(timeout=30)
    assert child.returncode == code, err
    assert "Traceback" not in err
    with SessionReader(path) as r:
        s = r.summary()
        kinds = [k for _, k, _ in r.events()]
    assert s["complete"] and s["exit_status"] == "interrupted"
    assert signal.Signals(signum).name in s["stop_reason"]
    assert kinds[-1] == "stop"
    lines = _tx_lines(path)
    speeds = [i for i, (_, line) in enumerate(lines) if line.startswith(b"s")]
    stops = [i for i, (_, line) in enumerate(lines) if line.startswith(b"x")]
    assert speeds, "the controller never commanded the motors"
    assert stops and stops[-1] > speeds[-1], "no stop-all after the last speed command"


def test_sigterm_during_record_keeps_every_sample(tmp_path):
    path = tmp_path / "rec.h5"
    child = spawn("record", "--device", "sim://sperling-arm?seed=1", "--duration", "60",
                  "--rate", "200", "-o", path)
    wait_for_file(path, then_s=1.5)
    child.send_signal(signal.SIGTERM)
    _, err = child.communicate(timeout=30)
    assert child.returncode == 143, err
    assert "Traceback" not in err and "interrupted" in err
    with SessionReader(path) as r:
        s = r.summary()
        seq = r.stream(columns=["seq"])["seq"]
    assert s["exit_status"] == "interrupted" and s["samples"] == len(seq) > 100
    np.testing.assert_array_equal(np.diff(seq), 1)
    assert any(line.startswith(b"x") for _, line in _tx_lines(path))
