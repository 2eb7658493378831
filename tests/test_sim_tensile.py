"""The simulated tensile tester and simulated Electrolycra: crosshead kinematics, the material's
known branches, readout through the divider, determinism and limits."""

from __future__ import annotations

import numpy as np
import pytest

from softlab.device import open_device
from softlab.device.sim import tensile as sim
from softlab.errors import LimitError
from softlab.rigs import load_rig

RIG = load_rig("tensile")
V_MAX = RIG.actuators[0].parameters["max_speed_m_per_s"]
GAUGE = RIG.geometry["gauge_length_m"]


def _ramp(url, speed_m_per_s, target_m, seconds, rate=100):
    with open_device(url) as dev:
        dev.start_stream(rate)
        dev.set_speeds([speed_m_per_s / V_MAX])
        dev.set_targets([round(target_m * 1e6)])
        batches = []
        while dev.clock.now() < seconds:
            batches.append(dev.read_batch(0.2))
            dev.keepalive()
        plant = dev.link.transport.board.plant
        names = dev.channel_names
    values = np.concatenate([b.values for b in batches])
    t = np.concatenate([b.board_time for b in batches])
    return t, {n: values[:, i] for i, n in enumerate(names)}, plant


def test_crosshead_ramps_at_the_set_speed_and_stops_exactly_at_the_target():
    speed = 300 / 60000                                       # 300 mm/min
    t, data, _ = _ramp("sim://tensile?seed=1&clock=virtual&noise=0", speed, 0.02, 6.0)
    moving = (data["crosshead"] > 0) & (data["crosshead"] < 0.02)
    # Linear at 5 mm/s: 50 um per 10 ms sample, to the micrometre (the encoder's step) ...
    np.testing.assert_allclose(np.diff(data["crosshead"][moving]), speed / 100, atol=1.01e-6)
    # ... for exactly the time the 20 mm take.
    assert (t[moving][-1] - t[moving][0]) == pytest.approx(0.02 / speed - 0.01, abs=0.011)
    assert data["crosshead"].max() == pytest.approx(0.02, abs=1e-9)
    assert data["crosshead"][-1] == pytest.approx(0.02, abs=1e-9)  # holds there
    np.testing.assert_allclose(data["specimen_length"], GAUGE + data["crosshead"], atol=1e-6)


def _material(gain=(1.0,)):
    return sim.Electrolycra(sim.Material.from_geometry(RIG.geometry), np.array(gain))


def test_electrolycra_follows_its_closed_form_branches_quasi_statically():
    """Steps so slow that every Maxwell branch has relaxed: the closed-form branches."""
    m = _material((1.0, 1.1))
    up = np.linspace(0.0, 0.45, 60)
    down = np.linspace(0.45, 0.0, 60)[1:]
    again = np.linspace(0.0, 0.2, 20)[1:]
    strain = np.r_[up, down, again]
    x = m.ratio(np.column_stack([strain, strain]), np.full(len(strain), 1e7))
    for j, gain in enumerate((1.0, 1.1)):
        e = strain * gain
        np.testing.assert_allclose(x[:60, j], m.x_load(e[:60]), atol=1e-6)
        np.testing.assert_allclose(x[60:119, j], m.x_unload(e[60:119], 0.45 * gain), atol=1e-6)
        # stretched again below the old peak, once the Bouc-Wen state has come round (3 z_s):
        # softened (Mullins), it reads above the virgin curve
        again_ = slice(119 + int(np.ceil(3 * m.material.zs / (0.2 / 19))), None)
        assert np.all(x[again_, j] > m.x_load(e[again_]))
    # The virgin load branch keeps the shape of Table I's load curve (its offset at R0 removed):
    # within 0.09 in R/R0 over 0-50 % strain (the one-off fit's worst point, near 0)
    poly = np.poly1d(RIG.geometry["load_curve_coefficients_ratio"])
    grid = np.linspace(1.0, 0.2, 2001)
    table = np.maximum.accumulate(poly(grid) - poly(1.0))
    e = np.linspace(0.0, 0.5, 51)
    np.testing.assert_allclose(m.x_load(e), np.interp(e, table, grid), atol=0.09)
    assert m.x_load(0.0) == 1.0
    # Released, a strip reads lower than when stretched to the same strain (hysteresis), and a
    # little after the reversal it has barely moved.
    e = np.array([0.05, 0.2, 0.4])
    assert np.all(m.x_unload(e, 0.45) < m.x_load(e))
    assert m.x_unload(0.45, 0.45) == pytest.approx(m.x_load(0.45))
    assert m.x_unload(0.44, 0.45) == pytest.approx(m.x_load(0.45), abs=1e-3)


def test_maxwell_branches_relax_as_their_closed_form():
    """A ramp to e0 in T, then a hold: each branch's elastic strain is tau e0/T (1 - e^(-T/tau))
    at the end of the ramp and decays as e^(-t/tau); the stress is e + sum r_k e_k."""
    m = _material()
    mat = m.material
    e0, ramp, dt = 0.3, 0.5, 0.01
    n = int(round(ramp / dt))
    t_hold = np.arange(1, 3001) * dt
    strain = np.r_[np.linspace(0.0, e0, n + 1)[1:], np.full(len(t_hold), e0)]
    stress = m.maxwell(strain[:, None], np.full(len(strain), dt))[:, 0]
    expected = e0 + sum(r * tau * e0 / ramp * (1.0 - np.exp(-ramp / tau)) * np.exp(-t_hold / tau)
                        for r, tau in zip(mat.shares, mat.times, strict=True))
    np.testing.assert_allclose(stress[n:], expected, rtol=1e-12)
    # during the ramp: e + sum r_k tau rate (1 - e^(-t/tau))
    t = np.arange(1, n + 1) * dt
    ramped = e0 * t / ramp + sum(r * tau * e0 / ramp * (1.0 - np.exp(-t / tau))
                                 for r, tau in zip(mat.shares, mat.times, strict=True))
    np.testing.assert_allclose(stress[:n], ramped, rtol=1e-12)


def test_the_first_cycle_reads_more_than_the_next_mullins():
    m = _material()
    cycle = np.r_[np.linspace(0.0, 0.4, 200), np.linspace(0.4, 0.0, 200)[1:]]
    x = m.ratio(np.r_[cycle, cycle[1:]][:, None], np.full(2 * len(cycle) - 1, 0.02))[:, 0]
    first, second = x[100], x[len(cycle) - 1 + 100]     # both at 20 % strain, stretching
    assert second > first + 0.01


def test_stretching_faster_reads_lower_rate_dependence():
    m_slow, m_fast = _material(), _material()
    strain = np.linspace(0, 0.4, 401)[:, None]
    slow = m_slow.ratio(strain, np.full(401, 0.2))          # 0.01 /s
    fast = m_fast.ratio(strain, np.full(401, 0.01))         # 0.25 /s
    assert fast[-1, 0] < slow[-1, 0] < m_slow.x_load(0.4) + 1e-9


def test_reported_resistance_is_r0_times_the_ratio_through_the_12_bit_divider():
    t, data, plant = _ramp("sim://tensile?seed=1&clock=virtual&noise=0", 0.005, 0.02, 5.0)
    conv = RIG.channel("specimen1").conversion
    counts = 4095 * conv["r_fixed_ohm"] / (data["specimen1"] + conv["r_fixed_ohm"])
    np.testing.assert_allclose(counts, np.round(counts), atol=5e-3)   # ADC steps (wire: 10 uohm)
    assert data["specimen1"][0] == pytest.approx(plant.r0[0], rel=2e-3)
    assert np.all(np.diff(data["specimen1"]) <= 1e-9)         # falls as it stretches


def test_seeded_and_unit_fixed():
    a = _ramp("sim://tensile?seed=4&clock=virtual", 0.005, 0.01, 2.0)[1]
    b = _ramp("sim://tensile?seed=4&clock=virtual", 0.005, 0.01, 2.0)[1]
    c = _ramp("sim://tensile?seed=5&clock=virtual", 0.005, 0.01, 2.0)[1]
    d = _ramp("sim://tensile?seed=4&clock=virtual&unit=1", 0.005, 0.01, 2.0)[1]
    np.testing.assert_array_equal(a["specimen1"], b["specimen1"])
    assert np.any(a["specimen1"] != c["specimen1"])           # noise from the seed
    assert abs(np.mean(a["specimen1"]) - np.mean(d["specimen1"])) > 0.01  # constants from unit


def test_targets_beyond_the_travel_are_refused_before_the_wire():
    with open_device("sim://tensile?clock=virtual") as dev:
        with pytest.raises(LimitError, match="outside its limits"):
            dev.set_targets([40000])
        with pytest.raises(LimitError):
            dev.set_speeds([1.5])
