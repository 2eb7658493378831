"""Device capabilities (softlab/device/base.py): what a protocol asks of a device instead of its
kind. Each URL scheme declares them; the protocols ask only these."""

from __future__ import annotations

import pytest

from softlab.device import open_device
from softlab.device.base import Device, rig_has_pusher
from softlab.rigs import load_rig
from tests.conftest import REPLAYS

IDLE = REPLAYS / "sperling-arm-idle.h5"


@pytest.mark.parametrize("url, can_push, realtime, source", [
    ("sim://squishy?clock=virtual", True, False, None),
    ("sim://squishy", True, True, None),
    ("sim://sperling-arm?clock=virtual", False, False, None),
    (f"replay://{IDLE}?clock=virtual", False, False, str(IDLE)),
    (f"replay://{IDLE}?level=wire", False, False, str(IDLE)),
    (f"replay://{IDLE}", False, True, str(IDLE)),
])
def test_each_device_declares_its_capabilities(url, can_push, realtime, source):
    with open_device(url) as dev:
        assert dev.can_push is can_push
        assert dev.realtime is realtime
        assert dev.source_file == source


def test_the_base_device_promises_nothing():
    assert Device.can_push is False and Device.source_file is None and Device.exhausted is False
    assert not hasattr(Device, "simulated")


def test_a_rig_has_a_pusher_when_it_declares_the_pusher_actuators():
    assert rig_has_pusher(load_rig("squishy"))
    assert not rig_has_pusher(load_rig("sperling-arm"))


def test_a_replay_is_refused_as_a_campaign_device():
    from softlab.errors import BadInput
    from softlab.protocols.contact import campaign_mode

    with open_device(f"replay://{IDLE}?clock=virtual") as dev, \
            pytest.raises(BadInput, match="not a replay"):
        campaign_mode(dev)
    with open_device("sim://squishy?clock=virtual") as dev:
        assert campaign_mode(dev) == "pusher"
