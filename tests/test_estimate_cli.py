"""``softlab estimate`` and ``softlab record-protocol`` end to end: shipped replays, simulated
runs in virtual time, output files, plots, bad input."""

from __future__ import annotations

import hashlib
import json
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from softlab.store import SessionReader

from .conftest import REPLAYS, ROOT, assert_one_line_error

JOINT_REPLAY = REPLAYS / "lvpcc-joint-configs.h5"
ARM_REPLAY = REPLAYS / "sperling-arm-pull.h5"
PROTOCOL = ROOT / "protocols" / "lvpcc-56.toml"
MODEL_KEYS = {"model", "samples", "marker_error_mean_m", "marker_error_median_m", "tip_rmse_m",
              "flags"}


def _json(cli, *args):
    result = cli("estimate", *args, "--json")
    assert result.code == 0, result
    return json.loads(result.out)


def _models(report):
    return {m["model"]: m for m in report["models"]}


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_replay_of_the_loaded_joint_ranks_the_models(cli):
    report = _json(cli, JOINT_REPLAY, "--model", "all")
    assert report["rig"] == "lvpcc-joint" and report["configurations"] == 4
    models = _models(report)
    assert {"cc", "lvpcc", "poly", "continuous"} <= set(models)
    for m in models.values():
        assert MODEL_KEYS <= set(m)
        assert set(m["tip_rmse_m"]) == {"x", "y", "z"}
        assert m["points"] == [f"marker{i}" for i in range(10)]
        assert m["configurations"]["count"] == 4
    # Noisy sensors (0.5 mm, 1 deg): LVPCC well below CC, the quadratic curvature below both.
    # (LVPCC 3.9 mm on this unit, was 2.2: its own P1 h, P2 h and r differ from the rig's by up
    # to 1 mm and 2 %, and the string pots' springs load the joint; issue 21.)
    cc, lv, poly = (models[k]["marker_error_mean_m"] for k in ("cc", "lvpcc", "poly"))
    assert lv < 4.5e-3 and lv < cc / 4 and poly < lv
    assert models["lvpcc"]["flags"]["nominal"] + models["lvpcc"]["flags"]["boundary"] >= 300
    per = models["lvpcc"]["marker_error_per_marker_m"]
    assert per["marker0"] < per["marker9"]
    assert any(s["model"] == "discs" for s in report["skipped"]) or "discs" not in models


def test_replay_of_the_arm_estimates_cc_from_the_motor_counters(cli):
    report = _json(cli, ARM_REPLAY, "--model", "cc")
    (m,) = report["models"]
    assert "counters" in m["source"]
    # CC from the counters reads the rig file's nominal tendons: on this unit (anchors +-1 mm,
    # angles +-2 deg, radii +-2 %) behind the capstan friction's dead band it errs by ~10 mm
    # (it was < 1 mm, encoder quantization, on the twin whose geometry was the rig file's).
    assert m["marker_error_mean_m"] < 15e-3
    assert m["tip_rmse_m"]["y"] < 20e-3 and m["tip_nrmse_percent"]["y"] < 25.0
    assert m["tip_rmse_m"]["x"] < 2e-3               # tendon 1 (90 deg) bends it in y only
    assert m["flags"]["nominal"] == m["samples"] == report["samples"]


def test_leaderboard_table_for_people(cli):
    result = cli("estimate", JOINT_REPLAY)
    assert result.code == 0, result
    for word in ("poly", "lvpcc", "cc", "config", "median", "skipped" if "discs" in
                 result.out else "lvpcc"):
        assert word in result.out


def test_output_is_a_copy_with_the_estimates_and_the_input_is_untouched(cli, tmp_path):
    before = _digest(JOINT_REPLAY)
    out = tmp_path / "est.h5"
    result = cli("estimate", JOINT_REPLAY, "--model", "lvpcc", "-o", out)
    assert result.code == 0, result
    assert _digest(JOINT_REPLAY) == before
    with SessionReader(out) as r:
        n = r.stream_length()
        assert r.summary()["samples"] == n
    with h5py.File(out) as f:
        g = f["estimates/lvpcc"]
        assert g["points"].shape == (n, 10, 3) and g["tip"].shape == (n, 3)
        assert g["params/Pt"].attrs["units"] == "m" and g["flags"].dtype == np.int64
        assert json.loads(g.attrs["point_names"])[0] == "marker0"
        assert json.loads(g.attrs["metrics"])["model"] == "lvpcc"
    assert not list(tmp_path.glob(".*part"))
    assert_one_line_error(cli("estimate", JOINT_REPLAY, "-o", out), 2, "already exists")
    # Re-estimating the output into a new file replaces that model's group.
    again = tmp_path / "again.h5"
    assert cli("estimate", out, "--model", "all", "-o", again).code == 0
    with h5py.File(again) as f:
        assert {"lvpcc", "cc", "poly"} <= set(f["estimates"])
    assert_one_line_error(cli("estimate", out, "-o", out, "--force"), 2, "is the input file")


def test_plots_are_written(cli, tmp_path):
    folder = tmp_path / "figures"
    report = _json(cli, JOINT_REPLAY, "--plot", folder)
    names = sorted(p.name for p in folder.iterdir())
    assert names == ["configuration_boxplots.png", "error_histogram.png",
                     "error_per_marker.png", "overlay.png"]
    assert all((folder / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in names)
    assert len(report["plots"]) == 4
    _json(cli, ARM_REPLAY, "--plot", tmp_path / "arm")
    assert (tmp_path / "arm" / "tip_trajectory.png").exists()


def test_calibrated_lengths_are_scored_against_the_true_sensor_lengths(cli, monkeypatch):
    from softlab.protocols import estimate as protocol

    with SessionReader(ARM_REPLAY) as r:
        truth = r.stream("truth")

    class Fake:
        def check_rig(self, rig):
            assert rig.name == "sperling-arm"

        def apply(self, samples):
            n = len(samples["t"])
            lengths = {f"stretch{i}": truth[f"sensor_length{i}"][:n] + 1e-3 * (i == 2)
                       for i in (1, 2, 3)}
            return SimpleNamespace(
                lengths=lengths, in_range={k: np.ones(n, bool) for k in lengths},
                reference={f"stretch{i}": f"sensor_length{i}" for i in (1, 2, 3)})

    monkeypatch.setattr(protocol, "load_calibration",
                        lambda path, rig: (Fake().check_rig(rig), Fake())[1])
    report = _json(cli, ARM_REPLAY, "--model", "cc", "--calibration", "cal.h5")
    (m,) = report["models"]
    assert "calibrated" in m["source"]
    assert m["length_rmse_m"]["stretch1"] < 1e-9
    assert m["length_rmse_m"]["stretch2"] == pytest.approx(1e-3)
    assert report["length_rmse_m"] == m["length_rmse_m"]


@pytest.mark.parametrize(("args", "words"), [
    (["--model", "spline"], ["unknown model 'spline'", "lvpcc"]),
    (["--model", "lvpcc"], ["does not apply to rig 'sperling-arm'"]),
    (["--model", "poly"], ["does not apply"]),
])
def test_bad_model_is_one_line_and_exit_2(cli, args, words):
    assert_one_line_error(cli("estimate", ARM_REPLAY, *args), 2, *words)


def test_non_session_files_are_one_line_and_exit_2(cli, tmp_path):
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5")
    assert_one_line_error(cli("estimate", text), 2, "is not an HDF5 file")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = [1, 2, 3]
    assert_one_line_error(cli("estimate", other), 2, "not a softlab session")
    assert_one_line_error(cli("estimate", tmp_path / "missing.h5"), 2, "does not exist")
    assert_one_line_error(cli("estimate", JOINT_REPLAY, "-o", tmp_path / "no" / "x.h5"), 2,
                          "does not exist")


def test_record_protocol_then_estimate_per_configuration(cli, tmp_path):
    run = tmp_path / "run.h5"
    result = cli("record-protocol", PROTOCOL, "-o", run, "--configurations", "3",
                 "--hold", "0.3", "--device", "sim://lvpcc-joint?clock=virtual&noise=0&seed=2",
                 "--json")
    assert result.code == 0, result
    summary = json.loads(result.out)
    assert summary["protocol"] == "configurations" and summary["exit_status"] == "ok"
    with SessionReader(run) as r:
        phases = [d for _, k, d in r.events() if k == "phase" and d["name"] == "configuration"]
        params = r.json_attr("protocol_params")
    assert [p["index"] for p in phases] == [0, 1, 2] and params["configurations"] == 3
    assert phases[0]["efforts"][0] == 0.4 and 0 <= phases[0]["efforts"][1] <= 1
    report = _json(cli, run, "--model", "all")
    models = _models(report)
    assert report["configurations"] == 3
    assert models["lvpcc"]["evaluated_samples"] == 3 * 30   # hold windows only
    # Exact sensors: the quadratic curvature is within a fraction of a millimetre.
    assert models["poly"]["marker_error_mean_m"] < 3e-4
    assert models["lvpcc"]["marker_error_mean_m"] < models["cc"]["marker_error_mean_m"] / 4


def test_record_protocol_dry_run_and_bad_protocols(cli, tmp_path):
    result = cli("record-protocol", PROTOCOL, "--dry-run")
    assert result.code == 0 and "56 configurations" in result.out and "winch" in result.out
    bad = tmp_path / "bad.toml"
    bad.write_text(PROTOCOL.read_text().replace("winch = [0.0, 1.0]", "winch = [-0.5, 1.0]"))
    out = tmp_path / "x.h5"
    assert_one_line_error(cli("record-protocol", bad, "-o", out, "--device",
                              "sim://lvpcc-joint?clock=virtual"), 2, "winch", "limits")
    assert not out.exists()
    bad.write_text(PROTOCOL.read_text().replace("hold_s = 2.0", "hold_s = -1"))
    assert_one_line_error(cli("record-protocol", bad, "--dry-run"), 2, "hold_s")
    bad.write_text(PROTOCOL.read_text().replace('protocol = "configurations"',
                                                 'protocol = "cycles"'))
    assert_one_line_error(cli("record-protocol", bad, "--dry-run"), 2, "protocol = 'cycles'")
    bad.write_text(PROTOCOL.read_text().replace("hand = [-1.0, 1.0]", "thumb = 0.1"))
    assert_one_line_error(cli("record-protocol", bad, "--dry-run"), 2, "thumb")
    assert_one_line_error(cli("record-protocol", PROTOCOL, "-o", out, "--device",
                              "sim://sperling-arm?clock=virtual"), 2, "lvpcc-joint")
    assert not out.exists()


def test_growing_robot_recording_estimated_with_the_continuous_model(cli, tmp_path):
    from softlab.device import open_device
    from softlab.protocols.runner import Runner, acquire, command, phase, stop_stream, stream
    from softlab.protocols.session import create_session

    path = tmp_path / "grow.h5"
    with open_device("sim://growing-robot?clock=virtual&seed=1") as dev:
        session = create_session(dev, path, "record", {})
        Runner(dev, session).run([phase("grow"), stream(120), command("speeds", 0.0, 1.0),
                                  acquire(2.0), phase("steer"), command("speeds", 0.5, 0.0),
                                  acquire(1.5), command("speeds", 0.0, 0.0), acquire(0.5),
                                  stop_stream()])
    report = _json(cli, path)
    models = _models(report)
    assert set(models) == {"continuous"}
    m = models["continuous"]
    assert m["points"] == ["tip"] and "counters" in m["source"]
    # The twin's body is not the order-2 model (nor eq (4), nor K = 0.10 m/rad): from the
    # counters the model tip is 22 mm off on average (it was < 1 mm on the old model-exact
    # twin), 3 % of L0, inside Table I's 1.4-10 % for n = 2.
    assert 0.005 < m["marker_error_mean_m"] < 0.06

