"""Estimators and metrics on plain arrays: exact inputs give exact shapes, against independent
numerical integration where the backbone is new; the papers' metrics by hand."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.integrate import quad

from softlab.errors import BadInput
from softlab.estimators import available, get
from softlab.estimators.poly import centre_line, curvature_coefficients
from softlab.models import cc, lvpcc
from softlab.numerics import metrics
from softlab.rigs import load_rig

JOINT = load_rig("lvpcc-joint")
G = JOINT.geometry
H, R, P1, P2 = G["length_m"], G["sensor_offset_m"], G["sensor1_fraction_ratio"], \
    G["sensor2_fraction_ratio"]
MARKERS = np.array(G["marker_positions_m"])


class FakeCalibration:
    """The calibration contract of issue 4: apply(samples) -> lengths, in_range, reference."""

    def __init__(self, lengths, in_range=None, reference=None):
        self.result = SimpleNamespace(lengths=lengths, in_range=in_range or {},
                                      reference=reference or {})

    def apply(self, samples):
        return self.result


def _integrate(heading, s):
    """Independent planar centre line: adaptive quadrature of (cos psi, sin psi) from 0 to s."""
    x = quad(lambda u: math.cos(heading(u)), 0, s, epsabs=1e-13, epsrel=1e-13, limit=200)[0]
    y = quad(lambda u: math.sin(heading(u)), 0, s, epsabs=1e-13, epsrel=1e-13, limit=200)[0]
    return x, y


def _joint_samples(psi_at):
    """Exact M1, M2, alpha of a joint whose heading is psi_at(s) (vectorized over samples)."""
    s1, s2 = P1 * H, (1 - P2) * H
    alpha = psi_at(H)
    return {"string_length1": P1 * H - R * psi_at(s1),
            "string_length2": P2 * H - R * (alpha - psi_at(s2)),
            "tip_angle": alpha, "t": np.arange(len(alpha)) * 0.01}


# --- metrics ----------------------------------------------------------------------------------
def test_point_errors_rmse_and_normalized_rmse_by_hand():
    est = np.array([[[0.0, 0.0, 0.0]], [[3.0, 4.0, 0.0]]])
    tru = np.zeros_like(est)
    np.testing.assert_allclose(metrics.point_errors(est, tru), [[0.0], [5.0]])
    e, t = est[:, 0], np.array([[0.0, 0.0, 1.0], [2.0, 0.0, 1.0]])
    np.testing.assert_allclose(metrics.rmse_per_axis(e, t), [np.sqrt(0.5), np.sqrt(8), 1.0])
    # Maselli et al. eq 2: RMSE over the coordinate's range (x spans 2; y and z do not move).
    np.testing.assert_allclose(metrics.normalized_rmse_percent(e, t),
                               [100 * np.sqrt(0.5) / 2, np.nan, np.nan])
    summary = metrics.error_summary([1.0, 2.0, np.nan, 3.0])
    assert summary["mean"] == 2.0 and summary["median"] == 2.0 and summary["count"] == 3


def test_configuration_windows_average_first_then_errors():
    t = np.arange(10.0)
    labels = metrics.configuration_labels(t, [(2.0, 4.0), (6.0, np.inf)])
    np.testing.assert_array_equal(labels, [-1, -1, 0, 0, -1, -1, 1, 1, 1, 1])
    truth = np.zeros((10, 2, 3))
    est = np.zeros((10, 2, 3))
    est[2, :, 0], est[3, :, 0] = 1.0, -1.0       # noise that averages out in window 0
    est[6:, 1, 1] = 2.0                           # a bias in window 1, marker 1
    per = metrics.per_configuration(est, truth, labels)
    np.testing.assert_allclose(per.marker_errors, [[0, 0], [0, 2]])
    np.testing.assert_allclose(per.median, [0, 1])
    np.testing.assert_array_equal(per.samples, [2, 4])


def test_window_sums_add_up_over_blocks_in_any_order_and_skip_nan():
    rng = np.random.default_rng(5)
    values = rng.normal(size=(200, 4, 3))
    values[7, 1, 2] = np.nan
    labels = rng.integers(-1, 5, 200)                        # not time-ordered
    expected = np.array([[np.nanmean(values[labels == k][:, m, d]) for m in range(4)
                          for d in range(3)] for k in range(5)]).reshape(5, 4, 3)
    np.testing.assert_allclose(metrics.window_average(values, labels, 5), expected)
    order = np.argsort(labels, kind="stable")                 # sorted: the reduceat path
    sums = np.zeros((5, 4, 3))
    hits = np.zeros((5, 4, 3))
    for lo in range(0, 200, 64):                              # block by block, as estimate does
        s, h = metrics.window_sums(values[order][lo:lo + 64], labels[order][lo:lo + 64], 5)
        sums += s
        hits += h
    np.testing.assert_allclose(sums / hits, expected)
    # Added in place (into=, as estimate does): the bits of adding the returned arrays, on the
    # reduceat path (sorted blocks) and the bincount path (unsorted ones).
    for perm in (order, np.arange(200)):
        added = (np.zeros((5, 4, 3)), np.zeros((5, 4, 3)))
        sums, hits = np.zeros((5, 4, 3)), np.zeros((5, 4, 3))
        for lo in range(0, 200, 64):
            v, lab = values[perm][lo:lo + 64], labels[perm][lo:lo + 64]
            s, h = metrics.window_sums(v, lab, 5)
            sums += s
            hits += h
            assert metrics.window_sums(v, lab, 5, into=added) is added
        np.testing.assert_array_equal(added[0], sums)
        np.testing.assert_array_equal(added[1], hits)
        np.testing.assert_allclose(added[0] / added[1], expected)
    q = metrics.quantiles(np.r_[values.reshape(-1), np.inf], (0.5, 0.95))
    finite = values[np.isfinite(values)]
    np.testing.assert_allclose(q, np.percentile(finite, [50, 95]))


def test_streaming_quantiles_are_the_whole_arrays_quantiles_to_the_bit():
    # Blocks of errors (float32, NaN and inf among them; ascending, descending, shuffled and
    # tied values; a total stated above the finite count): the selection keeps part of the
    # values, and its median and 95th percentile are np.percentile's of all of them.
    rng = np.random.default_rng(12)
    n = 600_000
    base = rng.lognormal(-7, 1, n).astype(np.float32)
    base[rng.random(n) < 0.001] = np.nan
    base[:5] = np.inf
    ties = np.round(base * 1e4).astype(np.float32) / np.float32(1e4)
    for values in (base, np.sort(base), np.sort(base)[::-1].copy(), ties, base[:7]):
        selection = metrics.StreamingQuantiles((0.5, 0.95), values.size + 100)
        kept = 0
        for lo in range(0, values.size, 40_000):
            selection.add(values[lo:lo + 40_000].reshape(-1, 10) if values.size > 10
                          else values[lo:lo + 40_000])
            kept = max(kept, selection.stored)
        finite = values[np.isfinite(values)].astype(float)
        expected = np.percentile(finite, [50, 95])
        np.testing.assert_array_equal(selection.result(), metrics.quantiles(values, (0.5, 0.95)))
        np.testing.assert_allclose(selection.result(), expected, rtol=1e-12)
        if values.size == n:
            assert kept < 0.8 * n           # it did not keep everything
    assert np.isnan(metrics.StreamingQuantiles((0.5,), 3).result()).all()
    with pytest.raises(ValueError, match="stated total"):
        metrics.StreamingQuantiles((0.5,), 2).add(np.ones(3, np.float32))


# --- lvpcc and poly on the joint -------------------------------------------------------------
def test_lvpcc_estimator_recovers_two_arc_shapes_exactly():
    rng = np.random.default_rng(1)
    n = 50
    pt = rng.uniform((1 - P2) * H, P1 * H, n)
    a1, a2 = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
    samples = _joint_samples(lambda s: lvpcc.heading(pt, a1, a2, H, s))
    est = get("lvpcc")(JOINT, samples)
    assert est.point_names == [f"marker{i}" for i in range(10)]
    for k in (0, 17, 49):
        for j, s in enumerate(MARKERS):
            x, y = _integrate(lambda u, k=k: float(lvpcc.heading(pt[k], a1[k], a2[k], H, u)), s)
            np.testing.assert_allclose(est.points[k, j], [x, y, 0.0], atol=1e-9)
    np.testing.assert_allclose(est.tip, est.points[:, -1], atol=1e-12)
    assert not np.any(est.flags & lvpcc.INVALID)


def test_poly_estimator_is_exact_for_quadratic_curvature_against_quadrature():
    rng = np.random.default_rng(2)
    n = 20
    k0, k1, k2 = rng.uniform(-6, 6, n), rng.uniform(-40, 40, n), rng.uniform(-200, 200, n)

    def psi(s):
        return k0 * s + k1 * s**2 / 2 + k2 * s**3 / 3

    samples = _joint_samples(psi)
    est = get("poly")(JOINT, samples)
    np.testing.assert_allclose(est.params["curvature0"], k0, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(est.params["curvature2"], k2, rtol=1e-9, atol=1e-6)
    for k in (0, 9, 19):
        for j in (0, 4, 9):
            x, y = _integrate(lambda u, k=k: k0[k] * u + k1[k] * u**2 / 2 + k2[k] * u**3 / 3,
                              MARKERS[j])
            np.testing.assert_allclose(est.points[k, j, :2], [x, y], atol=1e-10)


def test_poly_centre_line_limits_straight_and_circular():
    s = np.array([0.0, 0.1, 0.25])
    straight = centre_line(np.zeros((3, 1)), s)
    np.testing.assert_allclose(straight[0], [[0, 0], [0.1, 0], [0.25, 0]], atol=1e-15)
    kappa = 4.0 * math.pi   # one full turn over 0.5 m: past 180 deg at the tip
    arc = centre_line(np.array([[kappa], [0.0], [0.0]]), s)
    np.testing.assert_allclose(arc[0, :, 0], np.sin(kappa * s) / kappa, atol=1e-12)
    np.testing.assert_allclose(arc[0, :, 1], (1 - np.cos(kappa * s)) / kappa, atol=1e-12)
    coef = curvature_coefficients(np.array([0.1]), np.array([0.2]), np.array([0.3]),
                                  0.1875, 0.0625, 0.25)
    assert coef.shape == (3, 1)


def test_poly_refuses_coincident_sensor_ends():
    text = JOINT.text.replace("sensor2_fraction_ratio = 0.75", "sensor2_fraction_ratio = 0.25")
    from softlab.rigs import parse_rig

    rig = parse_rig(text)
    samples = _joint_samples(lambda s: 0.0 * s + np.zeros(3))
    with pytest.raises(BadInput, match="nearly the same point"):
        get("poly")(rig, samples)
    get("lvpcc")(rig, samples)   # LVPCC still answers (every sample on the boundary)


def test_cc_and_continuous_on_the_joint_use_the_tip_angle():
    alpha = np.array([0.0, 0.6, -1.2])
    samples = _joint_samples(lambda s: alpha * s / H)   # a true circular arc
    est = get("cc")(JOINT, samples)
    np.testing.assert_allclose(est.params["kappa"], alpha / H)
    kappa = alpha[2] / H
    np.testing.assert_allclose(est.points[2, 4, :2], [np.sin(kappa * 0.125) / kappa,
                                                     (1 - np.cos(kappa * 0.125)) / kappa],
                               atol=1e-12)
    np.testing.assert_allclose(est.points[0, :, 0], MARKERS, atol=1e-15)
    cont = get("continuous")(JOINT, samples)
    np.testing.assert_allclose(cont.tip[:, :2] * 0 + cont.points[:, -1, :2], cont.tip[:, :2])
    assert cont.params["sharpness"][1] == pytest.approx(2 * 0.6 / H**2)


def test_planar_cc_is_the_spatial_models_arc_at_phi_zero_to_the_bit():
    """The planar cc estimate takes the arc's in-plane offsets straight from the model: the
    same bits as ``cc.backbone`` at phi = 0, whose (z, x) are the plane's (x, y)."""
    from softlab.estimators._rig import planar_to_points

    alpha = np.random.default_rng(3).uniform(-2.5, 2.5, 257)
    alpha[[0, 7]] = 0.0, np.nan
    samples = _joint_samples(lambda s: np.nan_to_num(alpha) * s / H)
    samples["tip_angle"] = alpha
    est = get("cc")(JOINT, samples)
    kappa = np.nan_to_num(alpha) / H
    spatial = cc.backbone(kappa, np.zeros_like(kappa), np.full_like(kappa, H),
                          np.append(MARKERS / H, 1.0))
    xy = np.stack([spatial[..., 2], spatial[..., 0]], axis=-1)
    nan = np.where(np.isfinite(alpha), 0.0, np.nan)
    want = planar_to_points(xy) + nan[:, None, None]
    np.testing.assert_array_equal(est.points, want[:, :-1])
    np.testing.assert_array_equal(est.tip, want[:, -1])
    # planar_to_points of x and y given apart is that of them stacked, unknown points included
    xy[3, 2, 1] = np.inf
    np.testing.assert_array_equal(planar_to_points(xy[..., 0], xy[..., 1]), planar_to_points(xy))


def test_non_finite_measurements_are_flagged_never_silent():
    samples = _joint_samples(lambda s: np.array([0.2, 0.3]) * s / H)
    samples["tip_angle"] = np.array([np.nan, 0.3])
    for name in ("lvpcc", "poly", "cc"):
        est = get(name)(JOINT, samples)
        assert np.all(np.isnan(est.points[0])) and np.all(np.isfinite(est.points[1])), name
        assert est.flags[0] & 8 and not est.flags[1] & 8, name


# --- cc on spatial rigs ----------------------------------------------------------------------
def test_cc_with_a_calibration_inverts_the_sensor_lengths():
    rig = load_rig("sperling-arm")
    sensors = [c for c in rig.channels if c.kind == "resistance"]
    rng = np.random.default_rng(3)
    n = 30
    kappa, phi, ell = rng.uniform(0, 15, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(
        0.18, 0.2, n)
    lengths = cc.lengths_from_config(kappa, phi, ell, [c.radius_m for c in sensors],
                                     [c.angle_rad for c in sensors])
    cal = FakeCalibration({c.name: lengths[:, i] for i, c in enumerate(sensors)})
    samples = {"t": np.zeros(n), **{c.name: np.full(n, 1000.0) for c in rig.channels}}
    est = get("cc")(rig, samples, cal)
    np.testing.assert_allclose(est.tip, cc.tip(kappa, phi, ell), atol=1e-12)
    assert est.point_names == ["tip"] and "calibrated" in est.source


def test_cc_without_calibration_uses_the_motor_counters():
    rig = load_rig("sperling-arm")
    tendons = rig.actuators
    counts = np.array([[0, 0, 0], [300, 0, 0], [120, 80, -5]], dtype=float)
    samples = {"t": np.zeros(3), "count1": counts[:, 0], "count2": counts[:, 1],
               "count3": counts[:, 2], "stretch1": np.ones(3), "stretch2": np.ones(3),
               "stretch3": np.ones(3)}
    est = get("cc")(rig, samples)
    travel = counts * 2 * math.pi * 0.005 / 298.0
    lengths = rig.geometry["length_m"] - np.maximum(travel, 0)
    k, p, e = cc.config_from_lengths(lengths, [a.radius_m for a in tendons],
                                     [a.angle_rad for a in tendons])
    np.testing.assert_allclose(est.tip, cc.tip(k, p, e), atol=1e-15)
    np.testing.assert_array_equal(est.flags, [0, 0, 2])     # the slack tendon is flagged
    assert est.tip[1, 1] > 0.03                               # tendon 1 (90 deg) bends to +y
    assert "counters" in est.source


def test_cc_refits_without_out_of_range_sensors_when_three_remain():
    rig = load_rig("isupport")
    strips = [c for c in rig.channels if c.angle_rad is not None]
    assert len(strips) == 6
    kappa, phi, ell = np.array([6.0, 3.0]), np.array([0.4, 2.0]), np.array([0.2, 0.19])
    lengths = cc.lengths_from_config(kappa, phi, ell, [c.radius_m for c in strips],
                                     [c.angle_rad for c in strips])
    reported = {c.name: lengths[:, i].copy() for i, c in enumerate(strips)}
    reported[strips[0].name][0] = 0.3   # a slack strip reads nonsense, out of its range
    in_range = {c.name: np.ones(2, bool) for c in strips}
    in_range[strips[0].name][0] = False
    samples = {"t": np.zeros(2), **{c.name: np.ones(2) for c in rig.channels}}
    est = get("cc")(rig, samples, FakeCalibration(reported, in_range))
    np.testing.assert_allclose(est.tip, cc.tip(kappa, phi, ell), atol=1e-12)
    np.testing.assert_array_equal(est.flags, [1, 0])


# --- applicability ---------------------------------------------------------------------------
@pytest.mark.parametrize(("model", "rig", "words"), [
    ("lvpcc", "sperling-arm", "does not apply to rig 'sperling-arm'"),
    ("poly", "isupport", "does not apply"),
    ("cc", "isupport", "--calibration"),
    ("cc", "growing-robot", "does not apply"),
    ("continuous", "sperling-arm", "does not apply"),
])
def test_a_model_that_does_not_fit_the_rig_says_why(model, rig, words):
    r = load_rig(rig)
    samples = {"t": np.zeros(2), **{c.name: np.ones(2) for c in r.channels}}
    with pytest.raises(BadInput, match=words.replace("(", r"\(").replace("'", "'")):
        get(model)(r, samples)


def test_registry_lists_the_new_estimator():
    assert {"cc", "lvpcc", "poly", "continuous"} <= set(available())
    with pytest.raises(BadInput, match="unknown model 'spline'"):
        get("spline")


def test_estimate_by_blocks_with_the_models_at_once_is_the_whole_files_figures(monkeypatch):
    # The loaded joint's replay in blocks of 64 samples: the models estimated one after the
    # other and on threads (the next block's estimates running while one is scored) give the
    # same report to the bit; and the block-by-block
    # scoring (running sums, the streaming quantiles, the true tip's span) gives the one-block
    # run's figures: the medians, 95th percentiles and maxima exactly, the means, RMSEs and
    # NRMSEs (over the tip's span, by blocks) to the summation order. (The rod is left out of
    # the comparison with one block: its stream's anchors and warm starts follow the blocks.)
    from softlab.protocols import estimate as est_mod

    from .conftest import REPLAYS

    replay = REPLAYS / "lvpcc-joint-configs.h5"
    monkeypatch.setattr(est_mod, "thread_budget", lambda: 2)
    reports = {}
    for rows, threads in ((64, 1), (64, 2), (64, 0), (1 << 20, 1)):   # 0: one per core
        monkeypatch.setattr(est_mod, "BLOCK_ROWS", rows)
        monkeypatch.setattr(est_mod, "MODEL_THREADS", threads)
        reports[rows, threads] = est_mod.estimate_session(replay, "all").to_json()
    blocks, together, whole = reports[64, 1], reports[64, 2], reports[1 << 20, 1]
    assert blocks["samples"] > 4 * 64
    assert together == blocks == reports[64, 0]
    assert [s["model"] for s in blocks["skipped"]] == ["discs"]   # (found on a pool's thread)
    for got, want in zip(blocks["models"], whole["models"], strict=True):
        assert got["model"] == want["model"]
        if got["model"] == "rod":
            continue
        for key in ("marker_error_median_m", "marker_error_p95_m", "marker_error_max_m",
                    "flags", "evaluated_samples"):
            assert got[key] == want[key], key
        assert got["marker_error_mean_m"] == pytest.approx(want["marker_error_mean_m"],
                                                           rel=1e-12)
        for key in ("tip_rmse_m", "tip_nrmse_percent"):     # (a planar rig: z's NRMSE None)
            for axis in "xyz":
                a, b = got[key][axis], want[key][axis]
                assert (a is None and b is None) or a == pytest.approx(b, rel=1e-12, abs=0)
        assert got["configurations"]["window_marker_error_mean_m"] == pytest.approx(
            want["configurations"]["window_marker_error_mean_m"], rel=1e-12)
