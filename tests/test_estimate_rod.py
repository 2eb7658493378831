"""The ``rod`` estimator on the lvpcc-joint: loads in N from the rig's stiffness against the
simulator's own loads, gravity from the rig file, bad rigs, and ``softlab estimate --model rod``
end to end on the shipped replay. The estimator's accuracy tests run on both solvers (the
numpy path here and, where numba imports, on the compiled kernel in tests/models/test_rod.py:
``make test`` hands whole files to its workers and each worker that runs a numba case pays the
kernel's compile, so every numba case lives in that one file)."""

from __future__ import annotations

import json
import re

import h5py
import numpy as np
import pytest

from softlab.device.sim.lvpcc_joint import rod_grid, solve_rod
from softlab.errors import BadInput
from softlab.estimators import available, get
from softlab.estimators.rod import rig_physics
from softlab.models import rod
from softlab.rigs import load_rig, parse_rig

from .conftest import REPLAYS, assert_one_line_error


def _test_joint():
    """The joint with a rod block of known values: no gravity (the shapes below are solved
    without it, EI / h = 2 N m) and a bellows ripple in the estimator's own keys."""
    text = load_rig("lvpcc-joint").text
    text = re.sub(r"rod_mass_per_length_kg_per_m = [0-9.]+", "rod_mass_per_length_kg_per_m = 0.0",
                  text)
    text = re.sub(r"rod_unit_bend_moment_nm = [0-9.]+", "rod_unit_bend_moment_nm = 2.0", text)
    text = text.replace("rod_gravity_angle_rad", "rod_stiffness_ripple_ratio = 0.1\n"
                        "rod_stiffness_ripple_count = 4.0\nrod_gravity_angle_rad", 1)
    return parse_rig(text, source="lvpcc-joint (test rod block)")


JOINT = _test_joint()
G = JOINT.geometry
H, R = G["length_m"], G["sensor_offset_m"]
P1, P2 = G["sensor1_fraction_ratio"], G["sensor2_fraction_ratio"]
MARKERS = np.array(G["marker_positions_m"])
JOINT_REPLAY = REPLAYS / "lvpcc-joint-configs.h5"
#: The numpy path here; the same tests on the compiled kernel: tests/models/test_rod.py
#: (test_the_estimator_on_the_compiled_kernel), whose worker compiles it once for both files.
KERNELS = ["numpy"]


@pytest.fixture(params=KERNELS)
def kernel(request, monkeypatch):
    """The rod solved by the numpy path (tests/models/test_rod.py: by the compiled kernel)."""
    monkeypatch.setattr(rod, "KERNEL", request.param)
    return request.param


def _samples(fx, fy, m, repeats=1):
    """Exact readings and marker positions of the simulator's rod (bellows ripple included)."""
    ei = G["rod_unit_bend_moment_nm"] * H
    grid = rod_grid(H, [P1 * H, (1 - P2) * H, *MARKERS], max_step=0.0005)
    sol = solve_rod(fx, fy, m, ei, H, grid, ripple=G["rod_stiffness_ripple_ratio"],
                    ripple_count=G["rod_stiffness_ripple_count"])

    def at(v):
        return int(np.argmin(np.abs(grid - v)))

    psi1, psi2, alpha = (sol.heading[:, at(s)] for s in (P1 * H, (1 - P2) * H, H))
    samples = {"string_length1": P1 * H - R * psi1, "string_length2": P2 * H - R * (alpha - psi2),
               "tip_angle": alpha}
    samples = {k: np.repeat(v, repeats) for k, v in samples.items()}
    samples["t"] = np.arange(len(samples["tip_angle"])) * 0.01
    nodes = [at(p) for p in MARKERS]
    xy = np.stack([sol.x[:, nodes], sol.y[:, nodes]], axis=-1)
    return samples, np.repeat(xy, repeats, axis=0)


def test_rod_is_registered():
    assert "rod" in available()


def _noiseless(rig):
    """The rig with its noise figures set to 0: the estimator then fits every sample alone."""
    text = rig.text
    for line in ("noise = 0.0005 ", "noise = 0.017453292519943295 "):
        assert line in text
        text = text.replace(line, "noise = 0.0 ")
    return parse_rig(text)


@pytest.mark.usefixtures("kernel")
def test_the_joint_senses_its_own_tip_force_in_newtons():
    rng = np.random.default_rng(4)
    n = 40
    tension, moment = rng.uniform(0, 16, n), rng.uniform(-2, 2, n)   # the winch along +y, hand
    samples, xy = _samples(np.zeros(n), tension, moment)
    est = get("rod")(_noiseless(JOINT), samples)
    assert est.points.shape == (n, 10, 3)
    np.testing.assert_allclose(est.points[..., :2], xy, atol=1e-6)
    np.testing.assert_allclose(est.tip, est.points[:, -1], atol=1e-12)
    np.testing.assert_allclose(est.params["tip_force_y"], tension, atol=1e-3)
    np.testing.assert_allclose(est.params["tip_force_x"], 0.0, atol=2e-2)
    np.testing.assert_allclose(est.params["tip_moment"], moment, atol=1e-4)
    ei = G["rod_unit_bend_moment_nm"] * H
    np.testing.assert_allclose(est.params["tip_force_y_per_ei"] * ei, est.params["tip_force_y"])
    assert not np.any(est.flags & (1 | 8)) and not est.params["smoothed"].any()


@pytest.mark.usefixtures("kernel")
def test_held_configurations_with_the_rigs_noise_model():
    # With the rig's noise figures the readings are averaged over the previous samples where
    # they agree: a held configuration is still exact once the window lies inside the hold.
    rng = np.random.default_rng(6)
    n, hold = 12, 40
    tension, moment = rng.uniform(0, 16, n), rng.uniform(-2, 2, n)
    samples, xy = _samples(np.zeros(n), tension, moment, repeats=hold)
    est = get("rod")(JOINT, samples)
    settled = (np.arange(n * hold) % hold) >= 25
    # (the noise-sized Tikhonov term toward zero loads costs a few um on exact readings)
    np.testing.assert_allclose(est.points[settled][..., :2], xy[settled], atol=2e-5)
    assert est.params["smoothed"][settled].all()
    assert not est.params["smoothed"][np.arange(1, n) * hold].any()   # each new load: own fit
    # With noise, the averaged loads are several times steadier than the per-sample fits.
    noisy = {k: v + (rng.normal(0, 1, v.shape) * (5e-4 if k.startswith("string") else 0.0175)
                     if k != "t" else 0) for k, v in samples.items()}
    smooth = get("rod")(JOINT, noisy).params["tip_force_y"][settled]
    alone = get("rod")(_noiseless(JOINT), noisy).params["tip_force_y"][settled]
    truth = np.repeat(tension, hold)[settled]
    assert np.std(smooth - truth) < 0.5 * np.std(alone - truth)


def test_gravity_keys_of_the_rig_file():
    text = JOINT.text.replace("rod_mass_per_length_kg_per_m = 0.0 ",
                              "rod_mass_per_length_kg_per_m = 0.4 ")
    heavy = parse_rig(text)
    physics = rig_physics(heavy)
    assert physics["w_over_ei"] == pytest.approx(0.4 * 9.80665 / 0.5)
    assert physics["gravity_angle"] == pytest.approx(np.pi)
    assert rig_physics(JOINT)["w_over_ei"] is None
    samples, _ = _samples(np.zeros(3), np.array([0.0, 4.0, 8.0]), np.array([1.0, 0.0, -1.0]))
    est = get("rod")(heavy, samples)
    assert "own weight" in est.source
    # The simulator has no gravity: modelling a weight it does not have shifts the loads.
    plain = get("rod")(JOINT, samples)
    assert np.abs(est.params["tip_force_y"] - plain.params["tip_force_y"]).max() > 1e-3
    broken = parse_rig(text.replace("rod_unit_bend_moment_nm = 2.0 ", "nothing_m = 2.0 "))
    with pytest.raises(BadInput, match="needs rod_unit_bend_moment_nm"):
        get("rod")(broken, samples)


def test_rod_refuses_coincident_sensor_ends_and_other_rigs():
    rig = parse_rig(JOINT.text.replace("sensor2_fraction_ratio = 0.75",
                                       "sensor2_fraction_ratio = 0.25"))
    samples, _ = _samples(np.zeros(2), np.ones(2), np.ones(2))
    with pytest.raises(BadInput, match="nearly the same point"):
        get("rod")(rig, samples)
    arm = load_rig("sperling-arm")
    with pytest.raises(BadInput, match="does not apply to rig 'sperling-arm'"):
        get("rod")(arm, {"t": np.zeros(2), **{c.name: np.ones(2) for c in arm.channels}})


@pytest.mark.usefixtures("kernel")
def test_non_finite_readings_are_flagged():
    samples, _ = _samples(np.zeros(2), np.array([3.0, 5.0]), np.array([0.5, 0.2]))
    samples["tip_angle"] = np.array([np.nan, samples["tip_angle"][1]])
    est = get("rod")(JOINT, samples)
    assert np.isnan(est.points[0]).all() and np.isfinite(est.points[1]).all()
    assert est.flags[0] & 8 and not est.flags[1] & 8


def test_softlab_estimate_model_rod_on_the_replay(cli, tmp_path):
    result = cli("estimate", JOINT_REPLAY, "--model", "rod", "--json")
    assert result.code == 0, result
    (m,) = json.loads(result.out)["models"]
    assert m["model"] == "rod" and m["points"] == [f"marker{i}" for i in range(10)]
    # Noisy replay (0.5 mm, 1 deg): the elastica below the quadratic curvature and LVPCC.
    both = json.loads(cli("estimate", JOINT_REPLAY, "--model", "all", "--json").out)
    err = {x["model"]: x["marker_error_mean_m"] for x in both["models"]}
    assert err["rod"] < err["poly"] < err["lvpcc"]
    # 2.4 mm: the replay (regenerated in issue 21; it was from 2026-12-12) now carries the
    # markers' 2.2 mm placement error, the twin's since twin-a, which no estimate goes below.
    assert err["rod"] < 3e-3
    out = tmp_path / "rod.h5"
    assert cli("estimate", JOINT_REPLAY, "--model", "rod", "-o", out).code == 0
    with h5py.File(out) as f:
        g = f["estimates/rod"]
        assert g["params/tip_force_y_per_ei"].attrs["units"] == "1/m^2"
        assert g["params/tip_moment_per_ei"].attrs["units"] == "1/m"
        assert "residual" in json.loads(g.attrs["flag_names"]).values()
        assert np.isfinite(g["points"][:]).all()


def test_model_rod_on_a_rig_without_the_sensors_is_one_line(cli):
    assert_one_line_error(cli("estimate", REPLAYS / "sperling-arm-pull.h5", "--model", "rod"),
                          2, "does not apply")


def test_a_wrong_kernel_setting_is_one_line(cli, monkeypatch):
    monkeypatch.setattr(rod, "KERNEL", "bogus")          # SOFTLAB_ROD_KERNEL=bogus
    samples, _ = _samples(np.zeros(2), np.ones(2), np.ones(2))
    with pytest.raises(BadInput, match="SOFTLAB_ROD_KERNEL"):
        get("rod")(JOINT, samples)
    assert_one_line_error(cli("estimate", JOINT_REPLAY, "--model", "rod"), 2,
                          "SOFTLAB_ROD_KERNEL")
