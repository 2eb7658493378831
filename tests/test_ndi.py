"""ndi://PORT against an emulated Aurora on a pseudo-terminal: NDI's serial API (CRC-16 replies,
INIT, PHSR, PINIT, PENA, TSTART, TX 0001 or the binary BX 0001), frames at the tracker's own
40 Hz in truth."""

import math

import numpy as np
import pytest

from softlab.device import open_device
from softlab.errors import BadInput, DeviceError
from softlab.protocols import record as rec
from softlab.store import SessionReader
from softlab.trackers.ndi import AuroraEmulator, bx_reply, crc16, parse_bx, parse_tx, reply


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


def test_crc16_is_crc16_arc():
    # the catalogue's check value of CRC-16/ARC (poly 0x8005 reflected, init 0) over "123456789"
    assert crc16(b"123456789") == 0xBB3D


#: A BX 0001 reply built by hand from NDI's API guide: handle 0A valid (q0 = 1, position
#: 12.5, -5, 195 mm, error 0.5 mm, port status 0x31, frame 42), handle 0B missing (port
#: status 0x11, frame 42), system status 0; every number little-endian.
BX_BODY = bytes.fromhex(
    "02"                                  # two handles
    "0a" "01"                             # handle 0A, valid
    "0000803f" "00000000" "00000000" "00000000"   # q0 qx qy qz = 1, 0, 0, 0
    "00004841" "0000a0c0" "00004343"      # Tx Ty Tz = 12.5, -5.0, 195.0 mm
    "0000003f"                            # rms error 0.5 mm
    "31000000" "2a000000"                 # port status, frame 42
    "0b" "02"                             # handle 0B, missing
    "11000000" "2a000000"                 # port status, frame 42
    "0000")                               # system status
BX_HEAD = bytes.fromhex("c4a5") + len(BX_BODY).to_bytes(2, "little")
BX_FRAME = (BX_HEAD + crc16(BX_HEAD).to_bytes(2, "little") + BX_BODY
            + crc16(BX_BODY).to_bytes(2, "little"))


def test_bx_replies_parse_to_metres_and_quaternions():
    assert len(BX_BODY) == 55
    poses, frame = parse_bx(BX_FRAME)
    assert frame == 42 and list(poses) == ["0A", "0B"]
    np.testing.assert_allclose(poses["0A"], (0.0125, -0.005, 0.195, 0.0, 0.0, 0.0, 1.0))
    assert all(math.isnan(v) for v in poses["0B"])
    # the emulator's builder writes the same bytes
    assert bx_reply([(0x0A, 1, (1.0, 0.0, 0.0, 0.0), (12.5, -5.0, 195.0), 0.5, 0x31, 42),
                     (0x0B, 2, None, None, 0.0, 0x11, 42)]) == BX_FRAME


@pytest.mark.parametrize("where,what", [(4, "header CRC"), (20, "body CRC"),
                                        (0, "not a BX reply")])
def test_a_corrupt_bx_reply_is_refused(where, what):
    bad = bytearray(BX_FRAME)
    bad[where] ^= 0x01
    with pytest.raises(DeviceError, match=what):
        parse_bx(bytes(bad))
    with pytest.raises(DeviceError, match="bytes for a body"):
        parse_bx(BX_FRAME[:-1])


def test_record_beside_an_emulated_aurora_over_bx(tmp_path):
    out = tmp_path / "run.h5"
    with AuroraEmulator({"0A": tip}) as aurora:
        url = f"ndi://{aurora.path}?reply=bx"
        with open_device("sim://sperling-arm?seed=1", tracker=url) as dev:
            assert dev.tracker.binary
            rec.record(dev, out, 0.6, 100.0)
    with SessionReader(out) as r:
        truth = r.stream("truth")
    assert len(truth["t"]) >= 10
    np.testing.assert_allclose(truth["board_time"], truth["seq"] / 40.0)
    # float32 on the wire: 1e-7 relative of 190 mm
    np.testing.assert_allclose(truth["tip_z"], 0.19, atol=1e-7)
    np.testing.assert_allclose(truth["tip_x"], 0.001 * np.sin(truth["board_time"]), atol=1e-9)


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
