"""sperling-cycles with a tracker that gives only the tip: each sensor's reference length from
the tip through the arm's constant-curvature kinematics (Sperling 2018 sec. 6.1), its held-out error
reported, and no protocol reading a channel only the simulator has."""

import numpy as np
import pytest

from softlab.device import open_device
from softlab.models.ik import sensor_lengths_from_tracker
from softlab.numerics.calibration import CalibrationError, holdout_rmse
from softlab.protocols import calibrate as pc
from softlab.store import SessionReader

BOARD = "sim://sperling-arm?seed=1&clock=virtual"
SMALL = {"cycles": 3, "steps": 3, "settle_s": 1.5, "read_s": 0.5}


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    """A small sperling-cycles run whose truth is the twin's tracker: the tip only, 100 Hz,
    0.2 mm noise, 4 ms latency."""
    path = tmp_path_factory.mktemp("cal") / "run.h5"
    proto = pc.load_protocol("sperling-cycles", SMALL)
    with open_device(BOARD, tracker="sim://sperling-arm") as dev:
        outcome = pc.run(dev, proto, path)
    assert outcome.error is None, outcome.error
    return path, proto, outcome


def test_the_truth_a_protocol_sees_is_the_tip_alone(tracked):
    path, _, _ = tracked
    with SessionReader(path) as r:
        assert r.channel_names("truth") == ["tip_x", "tip_y", "tip_z"]
        assert r.attrs("truth")["clock"] == "tracker"
    rec = pc.read_recording(path)
    assert not any(k.startswith("sensor_length") for k in rec.columns)


def test_reference_lengths_come_from_the_tip_and_the_held_out_error_is_reported(tracked):
    path, proto, outcome = tracked
    rows = pc.sensor_rows(outcome.calibration)
    assert [r["reference"] for r in rows] == [f"stretch{i}_reference_length" for i in (1, 2, 3)]
    # the reference is the kinematics of the tracked tip (interpolated at the samples' times)
    rec = pc.read_recording(path)
    ch = [rec.rig.channel(f"stretch{i}") for i in (1, 2, 3)]
    tip = np.column_stack([rec.columns[f"tip_{a}"] for a in "xyz"])
    want = sensor_lengths_from_tracker(tip, np.array([c.radius_m for c in ch]),
                                       np.array([c.angle_rad for c in ch]))
    pc.tracker_reference_lengths(rec, ["stretch1", "stretch2", "stretch3"])
    np.testing.assert_array_equal(rec.columns["stretch2_reference_length"], want[:, 1])
    # The held-out error (each used cycle predicted by the fit to the others), against the
    # tracker's reference: what a lab can know. Scored here against the twin's exact lengths,
    # it is the same within the kinematics' model error (the twin is a rod, not an arc).
    with SessionReader(path) as r:
        exact = r.stream("simulator", [f"sensor_length{i}" for i in (1, 2, 3)])
    points = outcome.calibration.points
    reads = rec.phases("read")
    for i, row in enumerate(rows, start=1):
        s = row["sensor"]
        lab = row["heldout_rmse_m"]
        assert np.isfinite(lab) and 1e-5 < lab < 2e-3
        true_l = np.array([np.nanmean(exact[f"sensor_length{i}"][rec.window(a, a + 0.5)])
                           for a, _, _ in reads])
        used = points[s]["used"].astype(bool)
        true_err = holdout_rmse(points[s]["resistance_ohm"][used], true_l[used],
                                points[s]["cycle"][used], 3)
        print(f"{s}: held-out RMSE {lab * 1e3:.3f} mm (tracker), {true_err * 1e3:.3f} mm "
              "(exact lengths)")
        assert abs(lab - true_err) < 0.5e-3


def test_a_simulator_only_reference_is_refused(tracked):
    path, proto, _ = tracked
    p = dict(proto.params, reference={"stretch1": "sensor_length1"})
    with pytest.raises(CalibrationError, match="only the\\s+simulator has"):
        pc.analyse(path, pc.Protocol("sperling-cycles", p))


def test_without_a_tracked_tip_there_is_no_reference(tracked):
    path, proto, _ = tracked
    recording = pc.read_recording(path)
    for k in ("tip_x", "tip_y", "tip_z"):
        recording.columns.pop(k)
    assert pc.tracker_reference_lengths(recording, ["stretch1"]) == {}
    with pytest.raises(CalibrationError, match="no tracked tip.*--tracker"):
        pc.analyse_sperling(recording, proto.params)
