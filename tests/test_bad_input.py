"""Bad input from the issue's hostile session: exit 2, one line, no traceback, nothing written."""

from __future__ import annotations

import pytest

from .conftest import REPLAYS, assert_one_line_error

VSIM = "sim://sperling-arm?seed=2&clock=virtual"
CONTROL = ["control", "--device", VSIM, "--tendon", "1", "--duration", "0.5"]


@pytest.mark.parametrize("args, words", [
    ([*CONTROL, "--step", "-0.01", "--kp", "nan"], ["kp_per_m", "finite"]),
    ([*CONTROL, "--step", "-0.01", "--ki", "inf"], ["ki_per_m_s", "finite"]),
    ([*CONTROL, "--step", "nan"], ["finite"]),
    (["control", "--device", VSIM, "--step", "-0.01", "--duration", "inf"], ["--duration"]),
    ([*CONTROL, "--targets-file", REPLAYS / "sperling-arm-idle.h5"], ["not a CSV text file"]),
    (["record", "--device", VSIM, "--rate", "0.5"], ["--rate"]),
    (["record", "--device", VSIM, "--duration", "inf"], ["--duration"]),
    (["record", "--device", "sim://sperling-arm?seed=-1&clock=virtual"], ["'seed'", "-1"]),
    (["record", "--device", "sim://[bad"], ["malformed"]),
    (["record", "--device", "avr://sperling-arm?seed=-1"], ["'seed'"]),
    (["record", "--device", f"replay://{REPLAYS / 'sperling-arm-idle.h5'}?speed=1e-300"],
     ["'speed'"]),
])
def test_bad_input_is_exit_2_one_line_and_writes_nothing(tmp_path, cli, args, words):
    out = tmp_path / "out.h5"
    res = cli(*args, "-o", out)
    assert_one_line_error(res, 2, *words)
    assert not out.exists() and not out.with_name("out.h5.part").exists()


def test_wild_signals_reach_no_numpy_warning_to_stderr(tmp_path, cli):
    """The sensors at their noisiest: estimates may be NaN (flagged), never a RuntimeWarning."""
    import warnings

    path = tmp_path / "wild.h5"
    assert cli("record", "--device", "sim://squishy?seed=1&clock=virtual&noise=100",
               "--duration", "1", "-o", path).code == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        res = cli("estimate", path)
    assert res.code == 0, res
    assert "Warning" not in res.err


@pytest.mark.parametrize("args, words", [(["--seed", "-1", "--duration", "0.1"], ["'--seed'"]),
                                         (["--duration", "-1"], ["'--duration'"]),
                                         (["--duration", "inf"], ["finite"])])
def test_sim_serve_judges_its_options_before_opening_a_port(cli, args, words):
    assert_one_line_error(cli("sim", "serve", "sperling-arm", *args), 2, *words)


@pytest.mark.parametrize("duration", ["nan", "-5", "1e9"])
def test_demo_judges_its_duration_before_making_its_folder(tmp_path, cli, duration):
    folder = tmp_path / "demo"
    assert_one_line_error(cli("demo", "--duration", duration, "--output-dir", folder), 2,
                          "'--duration'")
    assert not folder.exists()
