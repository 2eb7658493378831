"""The growing-robot paper: the static-steering protocol and the continuous-curvature fit (Table I,
Fig. 3, eq. 4). The fit is checked on synthetic poses with known order and coefficients (recovered
exactly) and, on a virtual-time run of today's simulator, only against properties that hold for
any plant: the reported errors are the RMS of the model at the reported parameters, the best
order is the smallest error, the straight pose is the everted length."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from softlab.models import continuous
from softlab.numerics.growing_fit import Poses, fit_steering
from softlab.protocols.growing_steering import read_poses

from .conftest import REPLAYS, assert_one_line_error

SIM = "sim://growing-robot?seed=5&clock=virtual"


def _synthetic(order, lengths, k_of_l0, pull_abc, steps=12):
    theta = np.linspace(0.0, math.pi / 2, steps)
    a, b, g = pull_abc
    cols = {k: [] for k in ("group", "l0", "x", "y", "theta", "pull")}
    for j, l0 in enumerate(lengths):
        length = l0 - k_of_l0(l0) * theta
        tip = continuous.tip(order, continuous.sharpness(order, theta, length), length)
        cols["group"] += [j] * steps
        cols["l0"] += [l0] * steps
        cols["x"] += tip[:, 0].tolist()
        cols["y"] += tip[:, 1].tolist()
        cols["theta"] += theta.tolist()
        cols["pull"] += ((a * l0**2 + b * l0 + g) * theta).tolist()
    c = {k: np.array(v) for k, v in cols.items()}
    return Poses(c["group"], c["l0"], c["x"], c["y"], c["theta"], c["pull"])


@pytest.mark.parametrize("order", [1, 3])
def test_fit_recovers_a_known_order_and_coefficients_exactly(order):
    lengths = [0.5, 0.8, 1.1]

    def k_of_l0(l0):
        return 0.02 + 0.05 * l0 + 0.03 * l0**2  # a quadratic K(L0), m/rad

    poses = _synthetic(order, lengths, k_of_l0, (-1.079, 0.640, 5.576))
    result = fit_steering(poses)
    assert result.best_overall == order
    for g, l0 in zip(result.groups, lengths, strict=True):
        assert g.best == order
        f = g.fits[order]
        assert f.length0 == pytest.approx(l0, abs=1e-12)
        assert f.K == pytest.approx(k_of_l0(l0), abs=1e-12)
        assert f.percent < 1e-9
        assert g.length0_measured == pytest.approx(l0, abs=1e-12)  # the straight pose
        assert all(g.fits[n].percent > 0.1 for n in g.fits if n != order)
        theta = g.theta
        np.testing.assert_allclose(g.sharpness(), math.factorial(order) * theta
                                   / (l0 - k_of_l0(l0) * theta) ** order, rtol=1e-10)
    np.testing.assert_allclose(result.k_poly, [0.03, 0.05, 0.02], atol=1e-10)
    p = result.pull_coefficients
    assert (p["a"], p["b"], p["g"]) == pytest.approx((-1.079, 0.640, 5.576), abs=1e-9)
    assert result.pull_rms_rad < 1e-12


def _independent_percent(group, n):
    """Table I's metric recomputed from the reported (L0, K) with the model alone."""
    f = group.fits[n]
    length = f.length0 - f.K * group.theta
    tip = continuous.tip(n, continuous.sharpness(n, group.theta, length), length,
                         method="quadrature")
    rms = np.sqrt(np.mean(np.sum((tip[:, :2] - group.xy) ** 2, axis=1)))
    return 100 * rms / group.length0_measured


def test_steer_then_fit_on_the_simulator(tmp_path, cli):
    protocol = tmp_path / "steer.toml"
    protocol.write_text('protocol = "growing-steering"\nrig = "growing-robot"\n'
                        "lengths_m = [0.6, 1.0]\nsteps_count = 6\n"
                        "max_tip_angle_rad = 1.4\ndwell_s = 0.2\n")
    session = tmp_path / "steer.h5"
    res = cli("steer", protocol, "-d", SIM, "-o", session)
    assert res.code == 0, res
    res = cli("fit", session, "--json", "--plot", tmp_path / "figs")
    assert res.code == 0, res
    data = json.loads(res.out)
    assert [g["length0_nominal_m"] for g in data["lengths"]] == [0.6, 1.0]
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == [
        "fig3-steering-fit.png", "fig4-cable-pull.png"]
    poses = read_poses(session)
    assert len(poses.theta) == 12
    result = fit_steering(poses)
    for g, row in zip(result.groups, data["lengths"], strict=True):
        assert row["poses"] == 6
        assert g.length0_measured == pytest.approx(g.length0_nominal, rel=0.01)
        errors = {int(n): v["error_percent"] for n, v in row["orders"].items()}
        assert row["best_order"] == min(errors, key=errors.get)
        for n in (1, 2, 3, 4, 5):
            assert errors[n] == pytest.approx(_independent_percent(g, n), rel=1e-6)
        # Every order's fitted L0 is a straight length near the everted one.
        assert all(abs(v["length0_m"] - g.length0_nominal) < 0.1 * g.length0_nominal
                   for v in row["orders"].values())
    # Eq (4) from the reached motor angles: the fit reproduces them.
    p = data["pull_per_angle"]
    l0 = np.repeat([g.length0_measured for g in result.groups], 6)
    model = (p["a"] * l0**2 + p["b"] * l0 + p["g"]) * poses.theta
    rms = float(np.sqrt(np.mean((model - poses.pull) ** 2)))
    assert rms == pytest.approx(data["pull_rms_rad"], rel=1e-9)
    assert p["a"] == 0.0 and data["notes"]  # two lengths: the quadratic term is not fitted
    table = cli("fit", session)
    assert table.code == 0 and "Table I" in table.out and "eq. (4)" in table.out


def test_protocol_and_fit_errors_are_one_line(tmp_path, cli):
    bad = tmp_path / "bad.toml"
    bad.write_text('protocol = "growing-steering"\nlengths_m = [0.6]\nsteps = 3\n')
    assert_one_line_error(cli("steer", bad, "--dry-run"), 2, "unknown key 'steps'")
    far = tmp_path / "far.toml"
    far.write_text('protocol = "growing-steering"\nlengths_m = [2.0]\n')
    assert_one_line_error(cli("steer", far, "--dry-run"), 2, "outside the length motor")
    res = cli("steer", "protocols/growing-steering.toml", "--dry-run")
    assert res.code == 0 and "80 poses" in res.out
    assert_one_line_error(cli("fit", REPLAYS / "sperling-arm-pull.h5"), 2, "no tracked tip")
    assert_one_line_error(cli("fit", REPLAYS / "sperling-arm-pull.h5", "--orders", "0-2"), 2,
                          "--orders")
