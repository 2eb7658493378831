"""No protocol reads a channel only a simulator has (a rig's ``source = "simulator"`` truth:
exact strip lengths). Every analysis runs here on simulated sessions with a spy on the session
reader; a read of such a channel fails the test (as test_sim_independence.py does for the
plants). Scoring against those channels is for the tests and benchmarks themselves."""

import json

import pytest

from softlab.store import SessionReader

SPERLING = "sim://sperling-arm?seed=1&clock=virtual"


@pytest.fixture
def spy(monkeypatch):
    reads: list[tuple[str, str]] = []
    original = SessionReader.stream

    def stream(self, group="samples", columns=None, start=0, stop=None):
        if group in ("truth", "simulator"):
            names = self.channel_names(group) if columns is None else list(columns)
            only_sim = set(self.rig().simulator_truth_names)
            reads.extend((group, n) for n in names if n in only_sim)
        return original(self, group, columns, start, stop)

    monkeypatch.setattr(SessionReader, "stream", stream)
    return reads


def test_the_rigs_say_which_truth_only_a_simulator_has():
    from softlab.rigs import load_rig

    assert load_rig("sperling-arm").simulator_truth_names == [
        "sensor_length1", "sensor_length2", "sensor_length3"]
    assert len(load_rig("isupport").simulator_truth_names) == 6
    # Squishy's tracker gives the disc centres; the arc's radius and turning angle are the
    # twin's exact values (a lab inverts them from the tracked tip disc: fit-photocells)
    squishy = load_rig("squishy")
    assert squishy.simulator_truth_names == ["curve_radius", "turning_angle"]
    assert [c.name for c in squishy.tracker_truth] == [
        f"disc{i}_{a}" for i in range(1, 5) for a in "xyz"]
    # the tensile tester's exact specimen length: its crosshead channel is what a lab has
    assert load_rig("tensile").simulator_truth_names == ["specimen_length"]
    assert load_rig("tensile").tracker_truth == []


def test_every_truth_channel_of_every_rig_file_says_where_it_comes_from():
    import tomllib
    from pathlib import Path

    import softlab

    rigs = sorted((Path(softlab.__file__).parent.parent / "data" / "rigs").glob("*.toml"))
    assert len(rigs) >= 7
    for path in rigs:
        for table in tomllib.loads(path.read_text()).get("truth", []):
            assert table.get("source") in ("tracker", "simulator"), (path.name, table["name"])


def test_the_spy_sees_a_simulator_only_read(tmp_path, cli, spy):
    out = tmp_path / "r.h5"
    assert cli("record", "-d", SPERLING, "--duration", "0.2", "-o", out).code == 0
    with SessionReader(out) as r:
        r.stream("truth")  # what no protocol may do
    assert ("truth", "sensor_length1") in spy


def test_sperling_calibration_estimate_and_tracking_read_no_simulator_channel(tmp_path, cli,
                                                                               spy):
    cal = tmp_path / "cal.h5"
    assert cli("calibrate", "-d", SPERLING, "-p", "sperling-cycles", "--cycles", "2", "--steps",
               "3", "--settle", "1", "--set", "read_s=0.5", "-o", cal).code == 0
    run = tmp_path / "run.h5"
    assert cli("record", "-d", SPERLING, "--duration", "1", "-o", run).code == 0
    res = cli("estimate", run, "--calibration", cal, "--model", "cc", "--json")
    assert res.code == 0, res
    assert json.loads(res.out)
    assert spy == []


def test_isupport_calibration_reads_no_simulator_channel(tmp_path, cli, spy):
    res = cli("calibrate", "-d", "sim://isupport?seed=2&clock=virtual", "-p",
              "isupport-babbling", "--duration", "3", "--material", "rig", "-o",
              tmp_path / "cal.h5", "--json")
    assert res.code == 0, res
    assert spy == []


def test_the_squishy_sweep_and_its_photocell_fit_read_no_simulator_channel(tmp_path, cli,
                                                                           spy):
    sweep = tmp_path / "sweep.h5"
    assert cli("record-contact", "--device", "sim://squishy?seed=4&clock=virtual",
               "--sweep-only", "-o", sweep).code == 0
    res = cli("fit-photocells", sweep, "--json")
    assert res.code == 0, res
    assert json.loads(res.out)["truth_source"] == "disc 4's tracked centre (eqs 1-2 inverted)"
    assert spy == []


def test_the_tensile_calibration_reads_no_simulator_channel(tmp_path, cli, spy):
    res = cli("calibrate", "-d", "sim://tensile?seed=1&clock=virtual", "-p",
              "electrolycra-load-unload", "--cycles", "2", "--set",
              "speeds_m_per_s=[0.008333]", "-o", tmp_path / "cal.h5", "--json")
    assert res.code == 0, res
    assert spy == []
