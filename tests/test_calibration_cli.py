"""``softlab calibrate`` end to end on the simulators (virtual time): the protocols, the files,
--json, --compare, replay, record --calibration, the demo step and the bad inputs."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from softlab.formats.calibration import load_calibration
from softlab.store import SessionReader

from .conftest import assert_one_line_error

SPERLING = "sim://sperling-arm?seed=1&clock=virtual"
SMALL = ["--cycles", "2", "--steps", "3", "--settle", "1.5", "--set", "read_s=0.5"]


@pytest.fixture(scope="module")
def sperling_run(tmp_path_factory):
    """One small sperling calibration (protocol given by its file, with --json and --plot),
    shared by the tests that only read it: (its JSON report, its folder)."""
    import contextlib
    import io

    from softlab.cli import main

    d = tmp_path_factory.mktemp("cal")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(["calibrate", "-d", SPERLING, "-p", "protocols/sperling-cycles.toml",
                     *SMALL, "-o", str(d / "cal.h5"), "--json", "--plot", str(d / "figs")])
    assert code == 0
    return json.loads(printed.getvalue()), d


@pytest.fixture(scope="module")
def sperling_cal(sperling_run):
    return sperling_run[1] / "cal.h5"


def test_sperling_cycles_json_and_files(sperling_run):
    data, tmp_path = sperling_run
    out = tmp_path / "cal.h5"
    assert [r["sensor"] for r in data["sensors"]] == ["stretch1", "stretch2", "stretch3"]
    for row in data["sensors"]:
        assert {"sensor", "kind", "coefficients", "r2", "residual_rmse_m", "range"} <= set(row)
        assert row["kind"] == "poly" and len(row["coefficients"]) == 4   # 3rd order
        # 0.9944-0.9952 on the rod twin with the sensors' cyclic decay (> 0.995 before)
        assert row["r2"] > 0.99 and row["residual_rmse_m"] < 5e-4
        lo, hi = row["range"]["length_m"]
        # c_max = 120 counts .. straight; on the rod twin (tendon stretch, friction, the arm's
        # weight) the sensors shorten less than on the old CC-exact twin (0.186-0.189, 0.199)
        assert 0.186 < lo < 0.192 and 0.196 < hi < 0.2015   # friction: not quite straight
        # the thesis's reference: the EM tracker's tip through the kinematics (sec. 6.1)
        assert row["reference"] == f"{row['sensor']}_reference_length"
    # Fig. 6.1: every sensor's resistance range shrinks after the first (discarded) cycle.
    spans = {}
    for row in data["cycles"]:
        spans.setdefault(row["sensor"], []).append(row["r_span_ohm"])
        assert row["used"] == (row["cycle"] >= 1)
    assert all(s[0] > s[1] for s in spans.values())
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == [
        "calibration-fit.png", "calibration-process.png", "hysteresis-loops.png"]
    # The standalone file and the session's group hold the same calibration.
    session = tmp_path / "cal-run.h5"
    a, b = load_calibration(out), load_calibration(session)
    r = np.linspace(2600, 3300, 20)
    samples = {s: r for s in a.sensor_names}
    np.testing.assert_array_equal(a.apply(samples).lengths["stretch2"],
                                  b.apply(samples).lengths["stretch2"])
    assert a.params["cycles"] == 2 and a.protocol == "sperling-cycles"
    assert a.source["device"] == SPERLING
    with SessionReader(session) as s:
        assert s.complete and s.attr("protocol") == "calibrate"
        kinds = [k for _, k, _ in s.events()]
        assert kinds.count("command") >= 2 * 7


def test_fit_is_deterministic_and_replays_to_the_same_curves(tmp_path, cli, sperling_cal):
    again = tmp_path / "again.h5"
    assert cli("calibrate", "-d", SPERLING, "-p", "sperling-cycles", *SMALL,
               "-o", again).code == 0
    a, b = load_calibration(sperling_cal), load_calibration(again)
    for s in a.sensor_names:
        assert a.sensor(s).curve == b.sensor(s).curve
    # The same protocol over a replay of the recording fits the same curves.
    session = sperling_cal.with_name("cal-run.h5")
    replayed = tmp_path / "replayed.h5"
    assert cli("calibrate", "-d", f"replay://{session}?clock=virtual", "-p", "sperling-cycles",
               *SMALL, "-o", replayed).code == 0
    c = load_calibration(replayed)
    for s in a.sensor_names:
        np.testing.assert_allclose(c.sensor(s).curve.coef, a.sensor(s).curve.coef, rtol=1e-9)


def test_compare_reports_drift_and_warns_beyond_the_threshold(tmp_path, cli, sperling_cal):
    # Another run of the same arm (another seed): small drift, below 1 mm.
    result = cli("calibrate", "-d", "sim://sperling-arm?seed=9&clock=virtual", "-p",
                 "sperling-cycles", *SMALL, "-o", tmp_path / "new.h5", "--compare",
                 sperling_cal, "--json")
    assert result.code == 0, result
    drift = json.loads(result.out)["drift"]
    assert [d["sensor"] for d in drift] == ["stretch1", "stretch2", "stretch3"]
    assert all(0 < d["max_length_shift_m"] < 1e-3 and not d["warn"] for d in drift)
    # Another physical arm (unit 1): its sensors differ, far beyond the threshold.
    result = cli("calibrate", "-d", "sim://sperling-arm?seed=9&clock=virtual&unit=1", "-p",
                 "sperling-cycles", *SMALL, "-o", tmp_path / "other.h5", "--compare",
                 sperling_cal, "--drift-threshold", "0.5")
    assert result.code == 0, result
    assert "drift against" in result.out and "warning: sensor 'stretch" in result.out


def test_record_with_a_calibration_adds_calibrated_lengths(tmp_path, cli, sperling_cal):
    out = tmp_path / "run.h5"
    result = cli("record", "-d", "sim://sperling-arm?seed=4&clock=virtual", "--duration", "1",
                 "-o", out, "--calibration", sperling_cal)
    assert result.code == 0, result
    with SessionReader(out) as r:
        names = r.channel_names("calibrated")
        data = r.stream("calibrated")
        truth = r.stream("truth")
        assert "poly calibration of rig 'sperling-arm'" in r.attr("calibration")
    assert names == [f"stretch{i}_{k}" for i in (1, 2, 3) for k in ("length", "in_range")]
    assert len(data["stretch1_length"]) == 100
    # The idle arm is straight: every sensor close to the calibrated top end, 0.2 m.
    np.testing.assert_allclose(data["stretch1_length"], truth["sensor_length1"], atol=1e-3)
    with h5py.File(out) as f:
        assert f["calibrated/stretch1_length"].attrs["units"] == "m"
        assert "calibration" in f
    # A calibration of another rig is refused before anything is recorded.
    result = cli("record", "-d", "sim://tensile?clock=virtual", "--duration", "1",
                 "-o", tmp_path / "t.h5", "--calibration", sperling_cal)
    assert_one_line_error(result, 2, "is for rig 'sperling-arm', not 'tensile'")
    assert not (tmp_path / "t.h5").exists()


def test_electrolycra_load_unload_on_the_tensile_tester(tmp_path, cli):
    out = tmp_path / "electrolycra.h5"
    result = cli("calibrate", "-d", "sim://tensile?seed=1&clock=virtual", "-p",
                 "electrolycra-load-unload", "--cycles", "2", "--set",
                 "speeds_m_per_s=[0.005, 0.008333]", "-o", out, "--json")
    assert result.code == 0, result
    data = json.loads(result.out)
    rows = data["sensors"]
    assert [r["sensor"] for r in rows] == ["specimen1", "specimen2"]
    for r in rows:
        assert r["kind"] == "load-unload"
        assert len(r["coefficients"]["load"]) == 5            # 4th order, Table I's form
        # the simulated material is its own model (Maxwell, Bouc-Wen, Mullins), not a 4th-order
        # polynomial: R^2 0.998 (was > 0.999 on the Table-I-exact material; the paper: 0.991)
        assert r["load_r2"] > 0.99 and r["unload_r2"] > 0.98
    m = data["material"]
    # The simulated Electrolycra's piezoresistance has the shape of Table I's load curve (less
    # its offset at R0): the protocol recovers that shape to 5.8 % strain at worst (measured; it
    # was < 2 % when the simulated material was Table I's curve itself).
    load = np.poly1d(m["load"]["coefficients"])
    table1 = np.poly1d(m["table1"]["load"])
    x = np.linspace(m["load"]["range_x_ratio"][0] + 0.02, 0.98, 50)
    np.testing.assert_allclose(load(x), table1(x) - table1(1.0), atol=0.07)
    assert m["single"]["r2"] < m["load"]["r2"]
    cal = load_calibration(out)
    assert cal.prefilter == {"numtaps": 11, "cutoff": 0.1}
    # the lengths come from the crosshead, what a tensile tester has; the specimens' exact
    # length is the simulator's alone (source = "simulator"), so no reference is read from it
    assert cal.sensor("specimen1").reference is None
    assert "sample_rmse_m" not in cal.sensor("specimen1").quality


def test_isupport_babbling_transfers_the_material_curves(tmp_path, cli):
    # No default material: the user is told to calibrate it first, before anything moves.
    result = cli("calibrate", "-d", "sim://isupport?seed=2&clock=virtual", "-p",
                 "isupport-babbling", "--duration", "4", "-o", tmp_path / "cal.h5")
    assert_one_line_error(result, 2, "calibrate the material first", "--material rig")
    assert not (tmp_path / "cal-run.h5").exists()
    result = cli("calibrate", "-d", "sim://isupport?seed=2&clock=virtual", "-p",
                 "isupport-babbling", "--duration", "4", "-o", tmp_path / "cal.h5", "--json",
                 "--material", "rig")
    assert result.code == 0, result
    data = json.loads(result.out)
    strips = {r["sensor"]: r for r in data["strips"]}
    assert len(strips) == 6 and data["material"].startswith("Table I")
    assert all(r["in_range_fraction"] > 0.5 for r in strips.values())
    cal = load_calibration(tmp_path / "cal-run.h5")
    assert cal.sensor("plain_strip1").partner == "prestretched_strip1"
    assert cal.sensor("prestretched_strip1").r0_ohm > cal.sensor("plain_strip1").r0_ohm / 2
    # A material that is not a load/unload calibration is refused before anything moves.
    result = cli("calibrate", "-d", "sim://isupport?clock=virtual", "-p", "isupport-babbling",
                 "--duration", "1", "-o", tmp_path / "x.h5", "--material",
                 tmp_path / "nothing.h5")
    assert_one_line_error(result, 2, "does not exist")
    assert not (tmp_path / "x-run.h5").exists()


@pytest.mark.parametrize(("args", "words"), [
    (["-p", "no-such-protocol"], ["no protocol file 'no-such-protocol'"]),
    (["-p", "sperling-cycles", "--set", "colour=3"], ["unknown parameter 'colour'"]),
    (["-p", "sperling-cycles", "--cycles", "1"], ["must be between 2 and 1000"]),
    (["-p", "sperling-cycles", "--set", "steps=100000000000"], ["'steps'",
                                                                "between 1 and 10000"]),
    (["-p", "sperling-cycles", "--set", "rate_hz=-5"], ["'rate_hz'", "in (0, 2000] Hz"]),
    (["-p", "sperling-cycles", "--set", "steps=many"], ["expected an integer"]),
    (["-p", "sperling-cycles", "--c-max", "800"], ["outside its counter_counts limits",
                                                   "nothing was moved"]),
    (["-p", "electrolycra-load-unload"], ["written for rig 'tensile'"]),
    (["-p", "sperling-cycles", "--drift-threshold", "-1"], ["--drift-threshold"]),
    (["-p", "sperling-cycles", "--compare", "missing.h5"], ["does not exist"]),
])
def test_bad_input_is_one_line_exit_2_before_anything_runs(tmp_path, cli, args, words):
    result = cli("calibrate", "-d", SPERLING, *args, "-o", tmp_path / "c.h5")
    assert_one_line_error(result, 2, *words)
    assert not (tmp_path / "c.h5").exists() and not (tmp_path / "c-run.h5").exists()


@pytest.mark.parametrize(("args", "words"), [
    (["--c-max", "1"], ["did not move"]),                      # a sensor that never moves
    (["--steps", "1"], ["usable points", "at least 5"]),       # too few points for 3rd order
])
def test_untrustworthy_fits_exit_2_and_keep_the_recording(tmp_path, cli, args, words):
    result = cli("calibrate", "-d", SPERLING, "-p", "sperling-cycles", "--cycles", "2",
                 "--settle", "0.5", "--set", "read_s=0.3", *args, "-o", tmp_path / "c.h5")
    assert result.code == 2, result
    last = result.err.strip().splitlines()[-1]
    assert last.startswith("softlab: error: ") and "Traceback" not in result.err
    for w in words:
        assert w in last
    assert not (tmp_path / "c.h5").exists()
    with SessionReader(tmp_path / "c-run.h5") as r:           # the data is kept
        assert r.complete and r.stream_length() > 0


def test_non_monotonic_fit_is_refused(sperling_cal):
    from softlab.numerics.calibration import CalibrationError
    from softlab.protocols import calibrate as pc

    rec_path = sperling_cal.with_name("cal-run.h5")  # the shared recording (SMALL)
    proto = pc.load_protocol("sperling-cycles", {"cycles": 2, "steps": 3, "settle_s": 1.5,
                                                  "read_s": 0.5})
    cal, _report = pc.analyse(rec_path, proto)  # the protocol's own degree: accepted
    assert cal.rig == "sperling-arm"
    # A degree as high as the points allow overfits the noise and runs back: refused.
    wild = pc.Protocol("sperling-cycles", {**proto.params, "degree": 5,
                                           "monotonic_tolerance_m": 0.0})
    with pytest.raises(CalibrationError, match="not monotonic"):
        pc.analyse(rec_path, wild)


def test_a_sensor_that_never_moves_is_refused(tmp_path, sperling_cal):
    import shutil

    from softlab.numerics.calibration import CalibrationError
    from softlab.protocols import calibrate as pc

    session = tmp_path / "dead.h5"
    shutil.copy(sperling_cal.with_name("cal-run.h5"), session)
    with h5py.File(session, "r+") as f:
        f["samples/stretch2"][:] = 2700.0           # a disconnected or stuck sensor
    proto = load_calibration(sperling_cal)
    with pytest.raises(CalibrationError, match="sensor 'stretch2' never moved"):
        pc.analyse(session, pc.Protocol("sperling-cycles", proto.params))
