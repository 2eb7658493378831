"""``open_device(..., while_booting=...)``: the caller's preparations run while a board that
resets on opening boots (after the port opens, before the banner is awaited), once, whatever
the device; an error in them closes the device. ``softlab record`` imports the store (h5py)
there, and prints its lines without importing rich's tables."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from softlab.device import open_device
from softlab.device.base import WireDevice
from softlab.device.sim import SimTransport, make_board
from softlab.rigs import load_rig

ROOT = Path(__file__).resolve().parent.parent


def test_the_hook_runs_once_while_the_board_boots_before_anything_is_read():
    rig = load_rig("sperling-arm")
    board = make_board(rig, seed=0)
    transport = SimTransport(board, clock="virtual")
    seen = []
    reads = []
    read = transport.read

    def counted(timeout):
        reads.append(timeout)
        return read(timeout)

    transport.read = counted

    def hook():
        seen.append((board.booted, board.t, len(reads)))

    device = WireDevice("sim://sperling-arm", transport, rig, True, kind="sim").open(hook)
    try:
        assert seen == [(False, 0.0, 0)]      # booting, no byte asked for yet
        assert board.booted and device.info.board   # then identified as without the hook
    finally:
        device.close()


@pytest.mark.parametrize("url", ["sim://sperling-arm?clock=virtual", "replay://{replay}"])
def test_every_device_calls_it_once(url, tmp_path):
    replay = ROOT / "data" / "replays" / "sperling-arm-idle.h5"
    if "{replay}" in url and not replay.exists():
        pytest.skip("no recorded replay in this checkout")
    calls = []
    with open_device(url.format(replay=replay), while_booting=lambda: calls.append(1)) as dev:
        assert dev.rig.name == "sperling-arm"
    assert calls == [1]


@pytest.mark.parametrize("url", ["sim://sperling-arm?clock=virtual", "replay://{replay}"])
def test_an_error_in_it_closes_the_device_and_goes_on(url, monkeypatch):
    replay = ROOT / "data" / "replays" / "sperling-arm-idle.h5"
    if "{replay}" in url and not replay.exists():
        pytest.skip("no recorded replay in this checkout")
    from softlab.device.replay import ReplayDevice

    closed = []   # the simulated board's port (a wire device closes its link), the replay
    for cls in (SimTransport, ReplayDevice):
        own = cls.close
        monkeypatch.setattr(cls, "close", lambda self, own=own: (closed.append(1), own(self)))

    def broken():
        raise RuntimeError("the preparations failed")

    with pytest.raises(RuntimeError, match="preparations failed"):
        open_device(url.format(replay=replay), while_booting=broken)
    assert closed


PROBE_RECORD = r"""
import json, sys
import softlab.device as device
seen = {}
own = device.open_device
def watched(*args, **kwargs):
    seen["h5py_before_open"] = "h5py" in sys.modules
    hook = kwargs.get("while_booting")
    def hook_watched():
        hook()
        seen["store_while_booting"] = "softlab.store" in sys.modules
    kwargs["while_booting"] = hook_watched if hook else None
    return own(*args, **kwargs)
device.open_device = watched
import softlab.cli
code = softlab.cli.main(["record", "--device", "sim://sperling-arm?clock=virtual",
                         "--duration", "0.2", "-o", sys.argv[1]])
seen["rich_table"] = "rich.table" in sys.modules
print(json.dumps({"code": code, **seen}))
"""


def test_record_imports_the_store_while_the_board_boots_and_no_table(tmp_path):
    """A short record's start: the options are judged without h5py, the store comes while the
    board boots, and its one-line summaries print without rich's table module."""
    out = tmp_path / "short.h5"
    done = subprocess.run([sys.executable, "-c", PROBE_RECORD, str(out)], capture_output=True,
                          text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout.strip().splitlines()[-1])
    assert seen == {"code": 0, "h5py_before_open": False, "store_while_booting": True,
                    "rich_table": False}
    assert out.exists()
