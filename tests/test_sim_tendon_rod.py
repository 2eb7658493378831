"""The generic tendon-rod twin (issue 21, section 4): a lab's own arm from docs/rigs.md's
example rig file runs record, calibrate -p sperling-cycles and move in virtual time."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from softlab.device import open_device
from softlab.rigs import load_rig

from .conftest import assert_one_line_error

DOCS = Path(__file__).resolve().parents[1] / "docs" / "rigs.md"
MOVE = """protocol = "move"
title = "two points of a small circle"
[stream]
rate_hz = 50.0
[home]
enabled = true
stop_travel_m = 0.040
hold_s = 0.5
timeout_s = 6.0
[motion]
point_time_s = 2.0
dwell_s = 0.2
tolerance_counts = 2.0
settle_hold_s = 0.1
max_travel_m = 0.040
[circle]
centre_m = [0.0, 0.0]
radius_m = 0.04
height_m = 0.22
points_count = 2
start_angle_rad = 0.0
turns_count = 0.5
"""


def example_rig() -> str:
    text = DOCS.read_text(encoding="utf-8")
    match = re.search(r"<!-- example: my-arm.toml -->\n```toml\n(.*?)```", text, re.S)
    assert match, "docs/rigs.md lost its example tendon-rod rig"
    return match.group(1)


@pytest.fixture
def arm(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))   # its table: computed once
    monkeypatch.chdir(tmp_path)
    (tmp_path / "my-arm.toml").write_text(example_rig(), encoding="utf-8")
    return tmp_path


def test_the_docs_example_arm_records_calibrates_and_moves(arm, cli):
    url = "sim://./my-arm.toml?clock=virtual&seed=1"
    rec = cli("record", "-d", url, "--duration", "1", "-o", "rec.h5")
    assert rec.code == 0, rec
    cal = cli("calibrate", "-d", url, "-p", "sperling-cycles", "--cycles", "2", "--steps", "3",
              "--settle", "1.0", "--set", "read_s=0.3", "-o", "cal.h5", "--json")
    assert cal.code == 0, cal
    sensors = json.loads(cal.out)["sensors"]
    assert [s["sensor"] for s in sensors] == ["stretch1", "stretch2", "stretch3"]
    (arm / "two-points.toml").write_text(MOVE, encoding="utf-8")
    move = cli("move", "-d", url, "--trajectory", "two-points.toml", "-o", "move.h5")
    assert move.code == 0, move
    assert "reached by the counters 2/2" in " ".join(move.out.split())


def test_the_arm_is_the_rig_files_four_tendons(arm):
    # Pull tendon 1 (45 deg): the tip swings toward 45 deg; the counters count its travel only.
    with open_device("sim://./my-arm.toml?clock=virtual&noise=0") as dev:
        assert dev.rig.name == "my-arm"
        dev.start_stream(100)
        dev.set_speeds([0.6, 0.0, 0.0, 0.0])
        batches = []
        t_end = dev.clock.now() + 1.0
        while dev.clock.now() < t_end:
            batches.append(dev.read_batch(0.2))
        dev.stop_all()
        names = dev.channel_names
    last = dict(zip(names, batches[-1].values[-1], strict=True))
    assert np.degrees(np.arctan2(last["tip_y"], last["tip_x"])) == pytest.approx(45.0, abs=0.5)
    assert last["count1"] > 100 and last["count2"] == last["count3"] == last["count4"] == 0
    # the sensor facing the pulled tendon (stretch1 at 0 deg) shortens most
    lengths = [last[f"sensor_length{i}"] for i in (1, 2, 3)]
    assert lengths[0] < min(lengths[1:])


def test_a_rig_missing_keys_is_refused_naming_each(arm, cli):
    text = example_rig()
    text = re.sub(r"^youngs_modulus_pa = .*\n", "", text, flags=re.M)
    text = text.replace("tube_friction_ratio = 0.2, ", "", 1)
    (arm / "bad-arm.toml").write_text(text, encoding="utf-8")
    result = cli("record", "-d", "sim://./bad-arm.toml?clock=virtual", "--duration", "1",
                 "-o", "x.h5")
    assert_one_line_error(result, 2, "[geometry] youngs_modulus_pa",
                          "actuator 'tendon1' parameters.tube_friction_ratio")
    assert not (arm / "x.h5").exists()
    assert load_rig(arm / "my-arm.toml").simulator == "tendon-rod"
