"""``softlab demo``'s second process: the contact chain runs beside the sperling chain, its
output shown at its turn; a stop or an error in either ends both, in one line."""

import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest

from softlab.commands import record as demo_module
from softlab.store import SessionReader

from .conftest import spawn


def _processes_naming(folder: Path) -> list[int]:
    """The processes whose command line names ``folder`` (the demo's and its step process)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmdline = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if str(folder).encode() in cmdline:
                pids.append(int(entry.name))
    return pids


def _wait_gone(folder: Path, timeout_s: float = 20.0) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while (left := _processes_naming(folder)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


needs_proc = pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="needs /proc")


def _wait_for_both(folder: Path, timeout_s: float = 60.0) -> None:
    """Until the demo is past its recording (record.h5 in place: a stop then lands in a step
    of its own, not in the recording, which would say it in its summary line) and its step
    process has begun the campaign (its file there)."""
    campaign = folder / "contact-campaign.h5"

    def ready() -> bool:
        return (folder / "record.h5").exists() and (
            campaign.exists() or campaign.with_name(campaign.name + ".part").exists())

    deadline = time.monotonic() + timeout_s
    while not ready() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert ready(), sorted(p.name for p in folder.iterdir())


def _closed(campaign: Path) -> str | None:
    """What the stop left of the campaign: its exit status when the file was closed
    ("interrupted": the stop reached the step process in the campaign; "ok": the campaign was
    done), "killed" for a partial file the step process left (killed while slow to stop on a
    loaded machine: it must read), None for no file at all (stopped while the file was being
    created, before anything was recorded: removed, as any writer's then)."""
    part = campaign.with_name(campaign.name + ".part")
    if not campaign.exists() and not part.exists():
        return None
    with SessionReader(campaign) as r:   # the partial file where the run did not close it
        summary = r.summary()
    if not campaign.exists():
        return "killed"
    assert summary["complete"]
    return summary["exit_status"]


def _fake_steps(monkeypatch, calls: list[str], fail: str | None = None):
    """The demo's four areas as fakes that print their name (``fail``: that one raises)."""
    from softlab.errors import BadInput

    def step(name):
        def demo_step(ctx):
            calls.append(name)
            ctx.console.print(f"step {name}")
            if name == fail:
                raise BadInput(f"{name} failed")
        return demo_step

    modules = [types.SimpleNamespace(__name__=f"softlab.commands.{n}", demo_step=step(n))
               for n in ("estimate", "calibrate", "contact", "motion")]
    monkeypatch.setattr("softlab.commands.available_modules", lambda: modules)


class _FakeChild:
    """Stands for the step process: its output is ``text``, its exit status ``code``."""

    made: list = []

    def __init__(self, names, output_dir, clock, text="child contact\n", code=0):
        self.names, self.text, self.code, self.stopped = names, text, code, False
        _FakeChild.made.append(self)

    def finish(self):
        sys.stderr.write(self.text)
        return self.code

    def stop(self):
        self.stopped = True


def _order(text: str, *words: str) -> list[int]:
    return [text.index(w) for w in words]


def test_one_core_runs_every_step_in_turn_in_this_process(tmp_path, cli, monkeypatch):
    calls = []
    _fake_steps(monkeypatch, calls)
    monkeypatch.setattr(demo_module, "_cores", lambda: 1)
    monkeypatch.setattr(demo_module, "_StepProcess", None)  # called, it would fail
    result = cli("demo", "--output-dir", tmp_path, "--duration", "0.5", "--clock", "virtual")
    assert result.code == 0, result
    assert calls == ["estimate", "calibrate", "contact", "motion"]
    positions = _order(result.err, "step estimate", "step calibrate", "step contact",
                       "step motion")
    assert positions == sorted(positions)


@pytest.mark.parametrize("code", [0, 2])
def test_the_step_process_output_comes_at_its_turn(tmp_path, cli, monkeypatch, code):
    # the steps after the child's run meanwhile, their output held until the child's is shown;
    # a child that failed (it said why, in one line) ends the demo with its status
    calls = []
    _fake_steps(monkeypatch, calls)
    monkeypatch.setattr(demo_module, "_cores", lambda: 2)
    _FakeChild.made.clear()
    monkeypatch.setattr(demo_module, "_StepProcess", lambda *a: _FakeChild(*a, code=code))
    result = cli("demo", "--output-dir", tmp_path, "--duration", "0.5", "--clock", "virtual")
    assert result.code == code, result
    child, = _FakeChild.made
    assert child.names == ("contact",) and child.stopped
    assert calls == ["estimate", "calibrate", "motion"]  # contact: the child's
    if code == 0:
        positions = _order(result.err, "step estimate", "step calibrate", "child contact",
                           "step motion")
        assert positions == sorted(positions)
    else:
        assert "child contact" in result.err and "step motion" not in result.err


def test_the_held_output_prints_names_as_they_are(tmp_path, cli, monkeypatch):
    # the steps after the child's print into a console held in memory: like the demo's own
    # consoles it turns no emoji code of a file name into an emoji
    def motion(ctx):
        ctx.console.print("wrote run:smile:.h5")

    modules = [types.SimpleNamespace(__name__="softlab.commands.contact", demo_step=None),
               types.SimpleNamespace(__name__="softlab.commands.motion", demo_step=motion)]
    monkeypatch.setattr("softlab.commands.available_modules", lambda: modules)
    monkeypatch.setattr(demo_module, "_cores", lambda: 2)
    monkeypatch.setattr(demo_module, "_StepProcess", _FakeChild)
    result = cli("demo", "--output-dir", tmp_path, "--duration", "0.5", "--clock", "virtual")
    assert result.code == 0, result
    assert "wrote run:smile:.h5" in result.err


def test_a_step_that_fails_beside_the_child_says_so_after_the_childs_output(tmp_path, cli,
                                                                            monkeypatch):
    _fake_steps(monkeypatch, [], fail="motion")
    monkeypatch.setattr(demo_module, "_cores", lambda: 2)
    monkeypatch.setattr(demo_module, "_StepProcess", _FakeChild)
    result = cli("demo", "--output-dir", tmp_path, "--duration", "0.5", "--clock", "virtual")
    assert result.code == 2, result
    lines = [line for line in result.err.splitlines() if line.startswith("softlab:")]
    assert lines == ["softlab: error: motion failed"]
    assert _order(result.err, "child contact", "step motion", "softlab: error") == sorted(
        _order(result.err, "child contact", "step motion", "softlab: error"))


@needs_proc
@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="the step process needs 2 cores")
def test_an_error_in_the_step_process_is_one_line_and_its_status(tmp_path, cli):
    (tmp_path / "contact-campaign.h5").mkdir()  # the campaign cannot be written
    result = cli("demo", "--output-dir", tmp_path, "--duration", "0.5", "--clock", "virtual",
                 "--force")
    assert result.code == 2, result
    lines = [line for line in result.err.splitlines() if line.startswith("softlab:")]
    assert lines == [f"softlab: error: '{tmp_path / 'contact-campaign.h5'}' is a directory"]
    assert "Traceback" not in result.err
    assert "move (virtual time)" not in result.err  # the demo stops where the error is shown
    assert _processes_naming(tmp_path) == []


@needs_proc
@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="the step process needs 2 cores")
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGKILL])
def test_a_stop_during_the_parallel_part_leaves_no_process_behind(tmp_path, signum):
    # the contact campaign has begun in the step process: SIGTERM stops the demo (one line,
    # 143) and its step process; SIGKILL gives the demo no say, and the step process still
    # ends, its stdin (a pipe only the demo held) closed
    child = spawn("demo", "--output-dir", tmp_path, "--duration", "10", "--clock", "virtual")
    try:
        _wait_for_both(tmp_path)
        assert len(_processes_naming(tmp_path)) >= 2  # the demo and its step process
        child.send_signal(signum)
        _, err = child.communicate(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
    if signum == signal.SIGTERM:
        assert child.returncode == 143, err
        lines = [line for line in err.splitlines() if line.startswith("softlab:")]
        assert lines == ["softlab: interrupted (SIGTERM)"], err
        assert "Traceback" not in err
        assert _processes_naming(tmp_path) == []  # waited for before the demo ended
    else:
        assert child.returncode == -signal.SIGKILL
        assert _wait_gone(tmp_path) == []
    assert _closed(tmp_path / "contact-campaign.h5") in ("interrupted", "ok", "killed", None)


def test_the_step_process_started_by_hand_runs_its_steps_alone(tmp_path):
    # --steps (hidden): the demo's own second process, here with stdin not a pipe (no demo to
    # outlive); an unknown area runs nothing and makes nothing
    done = subprocess.run([sys.executable, "-m", "softlab.cli", "demo", "--output-dir",
                           str(tmp_path), "--clock", "virtual", "--steps", "nothing"],
                          stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert list(tmp_path.iterdir()) == []


def test_no_second_process_to_be_had_runs_every_step_in_this_process(tmp_path, cli,
                                                                     monkeypatch):
    calls = []
    _fake_steps(monkeypatch, calls)
    monkeypatch.setattr(demo_module, "_cores", lambda: 2)

    def fail(*args):
        raise OSError(11, "Resource temporarily unavailable")

    monkeypatch.setattr(demo_module, "_StepProcess", fail)
    result = cli("demo", "--output-dir", tmp_path, "--duration", "0.5", "--clock", "virtual")
    assert result.code == 0, result
    assert calls == ["estimate", "calibrate", "contact", "motion"]


def _step_process(folder: Path) -> int | None:
    for pid in _processes_naming(folder):
        if b"--steps" in Path(f"/proc/{pid}/cmdline").read_bytes():
            return pid
    return None


@needs_proc
@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="the step process needs 2 cores")
@pytest.mark.parametrize("whom", ["the process group", "the step process"])
def test_ctrl_c_or_a_stopped_step_process_stops_the_demo_in_one_line(tmp_path, whom):
    # Ctrl-C at a terminal reaches the demo and its step process (one process group): one
    # "interrupted" line, not one from each; a step process stopped alone stops the demo too
    child = spawn("demo", "--output-dir", tmp_path, "--duration", "10", "--clock", "virtual",
                  start_new_session=True)
    try:
        _wait_for_both(tmp_path)
        if whom == "the process group":
            os.killpg(child.pid, signal.SIGINT)
        else:
            os.kill(_step_process(tmp_path), signal.SIGTERM)
        _, err = child.communicate(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
    assert child.returncode == 130, err
    lines = [line for line in err.splitlines() if line.startswith("softlab:")]
    assert len(lines) == 1 and lines[0].startswith("softlab: interrupted ("), err
    assert "Traceback" not in err
    assert _wait_gone(tmp_path) == []
    assert _closed(tmp_path / "contact-campaign.h5") in ("interrupted", "ok", "killed", None)
