"""Marker-to-curve distance (Sorensen & Killpack Fig. 6) against closed forms, and the
per-configuration report and box plots on the shipped LVPCC replay."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from softlab.numerics.configurations import CURVE_POINTS
from softlab.numerics.metrics import curve_distances
from softlab.protocols.estimate import configuration_errors

from .conftest import REPLAYS, assert_one_line_error

JOINT = REPLAYS / "lvpcc-joint-configs.h5"


def _arc(radius, start, stop, count, centre=(0.0, 0.0)):
    theta = np.linspace(start, stop, count)
    return np.stack([centre[0] + radius * np.cos(theta), centre[1] + radius * np.sin(theta)],
                    axis=-1)


def test_distance_to_a_circular_arc_matches_the_closed_form():
    radius, d_theta = 0.1, (np.pi / 2) / 4000
    arc = _arc(radius, 0.0, np.pi / 2, 4001)
    rng = np.random.default_rng(4)
    # Points within the arc's angular span: |rho - R|; beyond it: the distance to the nearer end.
    rho = rng.uniform(0.0, 0.3, 200)
    phi = rng.uniform(-np.pi / 2, np.pi, 200)
    points = np.stack([rho * np.cos(phi), rho * np.sin(phi)], axis=-1)
    ends = arc[[0, -1]]
    to_ends = np.linalg.norm(points[:, None, :] - ends[None], axis=-1).min(axis=1)
    inside = (phi >= 0) & (phi <= np.pi / 2)
    expected = np.where(inside, np.abs(rho - radius), to_ends)
    got = curve_distances(points, arc)
    sagitta = radius * (1 - np.cos(d_theta / 2))  # how far the polyline lies inside the arc
    assert sagitta < 2e-9
    np.testing.assert_allclose(got, expected, rtol=0, atol=sagitta + 1e-15)
    # Beyond the span the nearest point is exactly an end vertex: no discretization at all.
    np.testing.assert_allclose(got[~inside & (to_ends < radius)],
                               expected[~inside & (to_ends < radius)], rtol=0, atol=1e-15)


def test_distance_in_3d_broadcasts_and_skips_unknown_values():
    # A straight segment along z: the distance is exactly the radial offset.
    line = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.1], [0.0, 0.0, 0.2]])
    pts = np.array([[0.03, 0.04, 0.05], [0.0, 0.0, 0.25], [0.0, 0.01, -0.02]])
    np.testing.assert_allclose(curve_distances(pts, line), [0.05, 0.05, np.hypot(0.01, 0.02)],
                               rtol=1e-14)
    # Leading sample axes broadcast: 2 samples' markers against one curve, then each its own.
    both = curve_distances(np.stack([pts, pts + [0.0, 0.0, 0.1]]), line)
    assert both.shape == (2, 3)
    np.testing.assert_allclose(both[1], [0.05, 0.15, 0.01], rtol=1e-14)
    shifted = np.stack([line, line + [0.05, 0.0, 0.0]])
    np.testing.assert_allclose(curve_distances(pts[None, :1], shifted)[:, 0],
                               [0.05, np.hypot(0.02, 0.04)], rtol=1e-14)
    # A NaN marker gives NaN; a NaN vertex removes its two segments only.
    holes = line.copy()
    holes[2] = np.nan
    got = curve_distances(np.array([[np.nan, 0, 0], [0.0, 0.0, 0.25]]), holes)
    assert np.isnan(got[0]) and got[1] == pytest.approx(0.15)
    assert np.isnan(curve_distances(pts, np.full((3, 3), np.nan))).all()
    with pytest.raises(ValueError, match="same D"):
        curve_distances(pts, line[:, :2])


def test_cc_marker_to_curve_on_the_replay_is_the_distance_to_its_circle():
    report = configuration_errors(JOINT, ["cc", "lvpcc"])
    assert report.configurations == 4 and len(report.point_names) == 10
    cc, lvpcc = report.models
    # Independent closed form: cc is the arc of curvature mean(alpha) / h from the base along x,
    # centre (0, 1 / kappa); a marker near the arc is | |p - c| - 1 / |kappa| | from it.
    with h5py.File(JOINT) as f:
        t = f["samples/t"][:]
        alpha = f["samples/tip_angle"][:]
        phases = [(tt, json.loads(d)) for tt, k, d in zip(f["events/t"][:], f["events/kind"][:],
                                                          f["events/detail"][:], strict=True)
                  if k == b"phase"]
    starts = [tt for tt, d in phases if d.get("name") == "configuration"]
    after = [min([tt for tt, _ in phases if tt > s] + [np.inf]) for s in starts]
    h = 0.25
    for k, (a, b) in enumerate(zip(starts, after, strict=True)):
        kappa = alpha[(t >= a) & (t < b)].mean() / h
        centre = np.array([0.0, 1.0 / kappa])
        markers = report.truth[k, :, :2]
        rho = np.linalg.norm(markers - centre, axis=-1)
        span = abs(kappa) * h  # the angle the arc turns; beyond it the nearest point is the tip
        swept = np.arctan2(markers[:, 0], np.sign(kappa) * (centre[1] - markers[:, 1]))
        tip = np.array([np.sin(kappa * h) / kappa, (1 - np.cos(kappa * h)) / kappa])
        expected = np.where(swept <= span, np.abs(rho - 1 / abs(kappa)),
                            np.linalg.norm(markers - tip, axis=-1))
        assert np.all(swept >= 0) and (swept <= span).sum() >= 8
        sagitta = (1 - np.cos(span / (CURVE_POINTS - 1) / 2)) / abs(kappa)  # polyline vs arc
        assert sagitta < 2e-8   # 1.0e-8 on the joint replay of issue 21 (more bent: pot springs)
        np.testing.assert_allclose(cc.curve[k], expected, rtol=0, atol=sagitta + 1e-12)
    for m in (cc, lvpcc):
        assert np.all(m.curve <= m.point + 1e-15)  # a marker's own point lies on the curve
    s = lvpcc.summary()
    assert s["curve_average_median_m"] < 0.004 < 0.010 < cc.summary()["curve_average_median_m"]


def test_cli_table_json_and_fig6(tmp_path, cli):
    png = tmp_path / "fig6.png"
    res = cli("configuration-errors", JOINT, "--plot", png)
    assert res.code == 0, res
    assert "lvpcc" in res.out and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = cli("configuration-errors", JOINT, "--json", "-m", "lvpcc")
    data = json.loads(res.out)
    (m,) = data["models"]
    assert m["model"] == "lvpcc" and len(m["curve_median_m"]) == 4
    assert m["curve_average_median_m"] == pytest.approx(np.mean(m["curve_median_m"]))
    assert_one_line_error(cli("configuration-errors", REPLAYS / "sperling-arm-pull.h5"), 2,
                          "no configurations")
    assert_one_line_error(cli("configuration-errors", JOINT, "-m", "nope"), 2)
