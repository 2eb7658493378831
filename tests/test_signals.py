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


# --- every phase, and a process stuck in C (issue 20, items 8 and 9) ---------------------------
def _signal_self_in(monkeypatch, owner, attr: str, signum: int) -> None:
    """Replace ``owner.attr`` by a call that first sends ``signum`` to this process: its
    handler runs at once, in the middle of that phase."""
    import os

    original = getattr(owner, attr)

    def hooked(*args, **kwargs):
        os.kill(os.getpid(), signum)
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, attr, hooked)


def _phases():
    from softlab.device.base import WireDevice
    from softlab.protocols import estimate
    from softlab.store import SessionReader, SessionWriter

    from .conftest import REPLAYS

    replay = str(REPLAYS / "sperling-arm-pull.h5")
    return {
        "reading": (["inspect", replay], SessionReader, "summary"),
        "device open": (["record", "-d", "sim://sperling-arm?clock=virtual", "--duration", "1"],
                        WireDevice, "_check_rig"),
        "just after NAME.h5.part appears": (
            ["record", "-d", "sim://sperling-arm?clock=virtual", "--duration", "1"],
            SessionWriter, "_create"),
        "analysis (estimate --model all)": (["estimate", replay, "--model", "all"], estimate,
                                            "_check_estimate"),
    }


@pytest.mark.parametrize("phase", ["reading", "device open", "just after NAME.h5.part appears",
                                   "analysis (estimate --model all)"])
@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129),
                                          (signal.SIGINT, 130)])
def test_a_stop_signal_in_any_phase_exits_128_plus_signal_with_one_line(cli, monkeypatch,
                                                                        tmp_path, phase, signum,
                                                                        code):
    args, owner, attr = _phases()[phase]
    out = tmp_path / "out.h5"
    if args[0] == "record":
        args = [*args, "-o", str(out)]
    _signal_self_in(monkeypatch, owner, attr, signum)
    result = cli(*args)
    assert result.code == code, result
    lines = [line for line in result.err.splitlines() if line.startswith("softlab:")]
    said = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
    assert lines == [f"softlab: interrupted ({said})"], result.err
    assert "Traceback" not in result.err
    # What it had: nothing, or an unfinished output's partial file; never an "ok" session.
    assert not out.exists()


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_stop_signal_while_a_run_closes_its_file_stops_the_command_after(cli, monkeypatch,
                                                                            tmp_path, signum,
                                                                            code):
    """A stop while a complete run's file is finalized (its compressed copy made and checked)
    interrupts nothing there, and is not lost either: the file is published whole, then the
    command stops in one line (it used to be ignored: the demo went on to its next step)."""
    from softlab.store import SessionWriter

    out = tmp_path / "out.h5"
    _signal_self_in(monkeypatch, SessionWriter, "_compress", signum)
    result = cli("record", "-d", "sim://sperling-arm?clock=virtual", "--duration", "1",
                 "-o", str(out))
    assert result.code == code, result
    lines = [line for line in result.err.splitlines() if line.startswith("softlab:")]
    said = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
    assert lines == [f"softlab: interrupted ({said})"], result.err
    with SessionReader(out) as r:   # the run was complete before the signal: all of it kept
        s = r.summary()
    assert s["complete"] and s["exit_status"] == "ok" and s["samples"] >= 99
    assert not out.with_name(out.name + ".part").exists()


def test_a_stop_turned_into_another_error_by_c_code_is_still_a_stop(cli, monkeypatch):
    """A stop raised inside a Cython method (h5py's lock) comes out as "SystemError: ...
    returned a result with an exception set", the interrupt its cause: one interrupted line,
    128 + signal, not an internal error with exit 1 (found under load by the demo's tests)."""
    import os

    from softlab.store import SessionReader

    from .conftest import REPLAYS

    def summary(self):
        try:
            os.kill(os.getpid(), signal.SIGTERM)   # its handler raises here
            sum(range(10))
        except KeyboardInterrupt as stop:
            raise SystemError("<cyfunction FastRLock.__exit__> returned a result with an "
                              "exception set") from stop

    monkeypatch.setattr(SessionReader, "summary", summary)
    result = cli("inspect", str(REPLAYS / "sperling-arm-pull.h5"))
    assert result.code == 143, result
    lines = [line for line in result.err.splitlines() if line.startswith("softlab:")]
    assert lines == ["softlab: interrupted (SIGTERM)"], result.err


def test_a_stop_that_lands_in_a_finalizer_is_delivered_again_at_once():
    """A stop signal whose handler runs inside a ``__del__`` or a weakref callback raises
    there, where Python ignores exceptions: it is delivered again, so the command stops at
    once instead of when the watchdog repeats it 5 s later (found under load)."""
    import subprocess
    import sys

    code = ("import os, signal, time; from softlab import signals\n"
            "class Finalized:\n"
            "    def __del__(self):\n"
            "        os.kill(os.getpid(), signal.SIGTERM); sum(range(10))\n"
            "try:\n"
            "    with signals.installed():\n"
            "        Finalized(); sum(range(10)); time.sleep(3); print('went on')\n"
            "except KeyboardInterrupt:\n"
            "    print('stopped', signals.exit_code())\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=30)
    assert done.stdout.strip() == "stopped 143", (done.stdout, done.stderr)
    assert "Exception ignored" not in done.stderr, done.stderr


def test_a_stop_while_the_file_is_made_leaves_no_partial_file(tmp_path, monkeypatch):
    """A stop while HDF5 makes a session file (nothing recorded yet) removes the partial file,
    as any failure there does: it used to stay, empty, 'not an HDF5 file' (found under load
    by the demo's step process, stopped while making its campaign)."""
    from softlab.store import ColumnSpec, SessionWriter

    def stopped(self, nbytes):
        raise KeyboardInterrupt

    monkeypatch.setattr(SessionWriter, "_reserve", stopped)
    out = tmp_path / "run.h5"
    with pytest.raises(KeyboardInterrupt):
        SessionWriter(out, rig_text="", rig_name="r", device_url="sim://x", device_info={},
                      protocol="p", params={}, streams={"samples": [ColumnSpec("a", "1")]})
    assert list(tmp_path.iterdir()) == []


def test_any_other_error_in_a_finalizer_goes_to_the_hook_that_was_there(monkeypatch):
    """Only stops are delivered again; the rest reaches the previous hook (a test runner's,
    Python's own), as it would without softlab's."""
    import gc
    import sys

    from softlab import signals

    seen = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: seen.append(type(u.exc_value)))

    class Broken:
        def __del__(self):
            raise ValueError("a finalizer's own error")

    with signals.installed():
        Broken()
        gc.collect()
    assert seen == [ValueError]


def _run_and_stop(argv: list[str], ready: str, signum=signal.SIGTERM, wait_s: float = 0.0,
                  **kwargs):
    """Start a child, wait for ``ready`` on its stdout (then ``wait_s``), send ``signum``;
    (returncode, stderr)."""
    import subprocess
    import sys
    import time

    from .conftest import ROOT

    child = subprocess.Popen([sys.executable, *argv], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, cwd=ROOT, **kwargs)
    try:
        assert child.stdout.readline().strip() == ready
        time.sleep(wait_s)
        child.send_signal(signum)
        _, err = child.communicate(timeout=15)  # stuck, it would sleep for 600 s
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
    return child.returncode, err


def test_a_c_loop_that_holds_the_gil_is_stopped_by_the_watchdog():
    # sum() over itertools.repeat runs in C for days, never back in the interpreter loop: no
    # Python handler (and no Python thread) runs, as with HDF5 spinning on a damaged file.
    code = ("import itertools; from softlab import signals\n"
            "with signals.installed(hard_stop=True):\n"
            "    print('ready', flush=True); sum(itertools.repeat(1, 10**14))\n")
    if not __import__("softlab.signals").signals.hard_stop_supported():
        pytest.skip("the hard stop needs Linux with glibc")
    # the child is inside sum() a few bytecodes after 'ready': a second is ample, even on a
    # loaded machine (a signal that came before would be handled in Python, as it should)
    returncode, err = _run_and_stop(["-c", code], "ready", wait_s=1.0)
    assert returncode == -signal.SIGTERM, err  # ended by SIGTERM itself: the shell sees 143
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("softlab: stopped by SIGTERM"), err


def test_a_handled_signal_leaves_the_watchdog_quiet():
    code = ("import time; from softlab import signals\n"
            "try:\n"
            "    with signals.installed(hard_stop=True):\n"
            "        print('ready', flush=True); time.sleep(600)\n"
            "except KeyboardInterrupt:\n"
            "    time.sleep(2 * signals.HANDLER_S); raise SystemExit(signals.exit_code())\n")
    returncode, err = _run_and_stop(["-c", code], "ready", signal.SIGHUP)
    assert returncode == 129, err
    assert err == ""


def test_a_damaged_file_that_makes_hdf5_spin_stops_on_sigterm(tmp_path, cli, monkeypatch):
    """64 zeroed bytes at offset 17,897 of a small session made `inspect` spin inside HDF5,
    deaf to SIGTERM (issue 20, item 8)."""
    import subprocess
    import sys
    import time

    from softlab import store

    from .conftest import ROOT

    path = tmp_path / "s.h5"
    # the damage is an offset into the uncompressed layout the spin was found in (a session as
    # recorded before compression at close, and as a copy that failed leaves it)
    monkeypatch.setattr(store, "COMPRESSION", None)
    assert cli("record", "-d", "sim://sperling-arm?clock=virtual", "--duration", "1", "-o",
               path).code == 0
    data = bytearray(path.read_bytes())
    data[17897:17897 + 64] = bytes(64)
    path.write_bytes(data)
    child = subprocess.Popen([sys.executable, "-m", "softlab.cli", "inspect", str(path)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    time.sleep(3.0)  # start-up, then (today's HDF5) spinning
    child.send_signal(signal.SIGTERM)
    try:
        _, err = child.communicate(timeout=15)
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
    # Refused as damaged (exit 2), or stopped by the signal: one line either way.
    assert child.returncode in (2, 143, -signal.SIGTERM), err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("softlab: "), err
