"""natnet:// against softlab's NatNet 3.1 server (`softlab sim tracker`): the client is the
`natnet` package, so the wire format is checked by code no one here wrote."""

import socket
import threading
import time

import numpy as np
import pytest

from softlab.device import open_device
from softlab.errors import BadInput, DeviceError
from softlab.protocols import record as rec
from softlab.rigs import load_rig
from softlab.store import SessionReader
from softlab.trackers.natnet import NatNetServer, NatNetTracker
from softlab.trackers.sim import twin_motion


class Served:
    def __init__(self, bodies, marker_sets, source, rate_hz=100.0):
        self.server = NatNetServer(bodies, marker_sets, source, rate_hz=rate_hz, port=0)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.server.serve,
                                       kwargs={"stop": self.stop.is_set}, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self.server

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(5)


def test_record_beside_a_natnet_server_keeps_its_frames(tmp_path):
    rig = load_rig("sperling-arm")
    bodies, source = twin_motion(rig, seed=2)
    path = tmp_path / "run.h5"
    with Served(bodies, {}, source) as server:
        with open_device("sim://sperling-arm?seed=1", tracker=server.url) as dev:
            assert dev.tracker.bodies == ["tip"]
            rec.record(dev, path, 0.6, 100.0)
    with SessionReader(path) as r:
        attrs, truth = r.attrs("truth"), r.stream("truth")
    assert attrs["clock"] == "tracker" and attrs["tracker_kind"] == "natnet"
    assert attrs["reported_latency_s"] == pytest.approx(0.002)
    assert attrs["feeds"] == '{"tip_x": "tip.x", "tip_y": "tip.y", "tip_z": "tip.z"}'
    n = len(truth["t"])
    assert n >= 20
    # the server's own times and frame numbers, 100 Hz
    np.testing.assert_allclose(truth["board_time"], truth["seq"] / 100.0, atol=1e-9)
    assert attrs["rate_hz"] == pytest.approx(100.0)
    # the frames' times the analyses use (the tracker's clock + the offset of the run's
    # least-delayed frame, less the reported latency): never after a frame arrived. (``t`` is
    # stamped with the first frames' offset while recording: a later frame that waited less
    # may be stamped after its arrival, so ``t`` itself is not held to this.)
    frame_t = truth["board_time"] + attrs["clock_offset_s"]
    assert np.all(frame_t <= truth["host_time"] - attrs["reported_latency_s"] + 1e-9)
    assert np.all(np.abs(truth["t"] - frame_t) < 0.05)  # the two offsets: one arrival's jitter
    np.testing.assert_allclose(np.diff(truth["t"]), np.diff(truth["board_time"]), atol=1e-9)
    # the values are the twin's tip at each frame's own time (float32 on the wire)
    _, again = twin_motion(rig, seed=2)
    expected = np.array([again(t)[0]["tip"][0] for t in
                         np.arange(0, truth["board_time"][-1] + 1e-9, 0.01)])
    got = np.column_stack([truth[f"tip_{a}"] for a in "xyz"])
    np.testing.assert_allclose(got, expected[truth["seq"]], atol=2e-6)
    assert 0.15 < np.median(got[:, 2]) < 0.21  # hanging arm: the tip ~0.2 m below the base


def test_marker_sets_feed_truth_channels_and_untracked_bodies_are_nan():
    rig = load_rig("lvpcc-joint")  # ten markers, x and y

    def source(t):
        xyz = np.column_stack([np.arange(10) * 0.01, np.full(10, t), np.zeros(10)])
        return {"pelvis": ((np.nan, np.nan, np.nan), (0, 0, 0, 1))}, {"joint": xyz}

    names = [f"marker{i}" for i in range(10)]
    with Served(["pelvis"], {"joint": names}, source) as server:
        tracker = NatNetTracker(server.url, rig, "127.0.0.1", server.port).open()
        try:
            assert tracker.markers == names and tracker.bodies == ["pelvis"]
            tracker.start()
            deadline = time.monotonic() + 3
            frames = tracker.read()
            while len(frames) < 5 and time.monotonic() < deadline:
                time.sleep(0.05)
                frames = tracker.read()
        finally:
            tracker.close()
    assert len(frames) >= 5
    cols = tracker.channels
    np.testing.assert_allclose(frames.values[:, cols.index("marker3_x")], 0.03, atol=1e-7)
    np.testing.assert_allclose(frames.values[:, cols.index("marker7_y")],
                               frames.tracker_time, atol=1e-6)


def test_a_body_the_server_does_not_stream_is_one_line():
    rig = load_rig("sperling-arm")
    with Served(["wand"], {}, lambda t: ({"wand": ((0, 0, 0), (0, 0, 0, 1))}, {})) as server:
        with pytest.raises(BadInput, match="streams no rigid body or marker 'tip'.*wand"):
            NatNetTracker(server.url, rig, "127.0.0.1", server.port).open()


def test_no_server_is_a_device_error_within_the_timeout():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]  # a port nobody answers on
    try:
        with pytest.raises(DeviceError, match="no NatNet server answered"):
            open_device("sim://sperling-arm", tracker=f"natnet://127.0.0.1:{port}?timeout=0.3")
    finally:
        s.close()


def test_natnet_beside_a_virtual_clock_is_refused():
    with pytest.raises(BadInput, match="virtual"):
        open_device("sim://sperling-arm?clock=virtual", tracker="natnet://127.0.0.1:9")


def test_clock_board_takes_only_a_server_on_the_boards_clock():
    rig = load_rig("sperling-arm")
    bodies, source = twin_motion(rig, seed=2)
    with Served(bodies, {}, source) as server:  # a real-time server, as Motive
        with pytest.raises(BadInput, match="streams on its own clock"):
            NatNetTracker(server.url, rig, "127.0.0.1", server.port, board_clock=True).open()
        # without clock=board a virtual-clock board is refused before connecting
        with pytest.raises(BadInput, match="virtual"):
            open_device("sim://sperling-arm?clock=virtual", tracker=server.url)
