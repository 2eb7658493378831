"""ndi://PORT against an emulated Aurora on a pseudo-terminal: NDI's serial API (CRC-16 replies,
INIT, PHSR, PINIT, PENA, TSTART, TX 0001), frames at the tracker's own 40 Hz in truth."""

import math

import numpy as np
import pytest

from softlab.device import open_device
from softlab.errors import BadInput
from softlab.protocols import record as rec
from softlab.store import SessionReader
from softlab.trackers.ndi import AuroraEmulator, crc16, parse_tx, reply


def test_crc16_of_ndis_reset_reply():
    assert reply("RESET") == b"RESETBE6F\r"   # the reply NDI's API guide prints
    assert reply("OKAY") == b"OKAYA896\r"
    assert crc16(b"") == 0


def test_tx_replies_parse_to_metres_and_quaternions():
    text = ("02" "0A" "+10000+00000+00000+00000" "+001234-000500+019500" "+00030"
            "00000000" "0000002A\n" "0B" "MISSING" "00000000" "0000002A\n" "0000")
    poses, frame = parse_tx(text)
    assert frame == 42
    np.testing.assert_allclose(poses["0A"], (0.01234, -0.005, 0.195, 0.0, 0.0, 0.0, 1.0))
    assert all(math.isnan(v) for v in poses["0B"])


def tip(t):
    return (0.001 * math.sin(t), 0.0, 0.19), (1.0, 0.0, 0.0, 0.0)


def test_record_beside_an_emulated_aurora(tmp_path):
    out = tmp_path / "run.h5"
    with AuroraEmulator({"0A": tip, "0B": lambda t: (None, None)}) as aurora:
        with open_device("sim://sperling-arm?seed=1", tracker=f"ndi://{aurora.path}") as dev:
            assert dev.tracker.handle_of == {"tip": "0A"}
            rec.record(dev, out, 1.0, 100.0)
    with SessionReader(out) as r:
        attrs, truth = r.attrs("truth"), r.stream("truth")
    assert attrs["tracker_kind"] == "ndi" and attrs["rate_hz"] == 40.0
    assert len(truth["t"]) >= 20
    np.testing.assert_allclose(truth["board_time"], truth["seq"] / 40.0)
    np.testing.assert_allclose(truth["tip_z"], 0.19, atol=1e-8)
    np.testing.assert_allclose(truth["tip_x"], 0.001 * np.sin(truth["board_time"]),
                               atol=5.1e-6)  # 0.01 mm on the wire


def test_a_handle_named_in_the_url_and_a_missing_one(tmp_path):
    with AuroraEmulator({"0A": tip, "0B": tip}) as aurora:
        with open_device("sim://sperling-arm", tracker=f"ndi://{aurora.path}?tip=0B") as dev:
            assert dev.tracker.handle_of == {"tip": "0B"}
        with pytest.raises(BadInput, match="no port handle for body 'tip'"):
            open_device("sim://sperling-arm", tracker=f"ndi://{aurora.path}?tip=0C")


def test_no_port_is_one_line():
    with pytest.raises(BadInput, match="does not exist"):
        open_device("sim://sperling-arm", tracker="ndi:///dev/nothing-here")
