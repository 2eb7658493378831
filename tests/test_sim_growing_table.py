"""The growing-robot twin's body table: shipped for the built-in rig, computed (and cached) for
any other (the shared machinery is tested in test_sim_arm_table.py)."""

from __future__ import annotations

import dataclasses

import numpy as np

from softlab.device.sim import growing_robot as gr
from softlab.device.sim import tables
from softlab.rigs import load_rig

RIG = load_rig("growing-robot")


#: How close a fresh body table must come to the shipped one: 2 µm (m) and 2 µrad (rad), a
#: hundredth of the rig's tracker noise (0.2 mm and 0.2° rms per frame, data/rigs). The solver
#: iterates until a curvature change is below 1e-7 1/m, and which iteration first gets there
#: depends on the last bits of the CPU's sin/cos/cumsum kernels (an AVX-512 Xeon differs from
#: the machine that wrote the file by up to 1.4e-7 m), so bit-equality is not what the twin needs.
TABLE_AGREEMENT = 2e-6


def test_shipped_body_table_equals_a_fresh_computation():
    """The built-in rig's key matches the shipped file, whose arrays are the solver's (~1 s)."""
    inputs = gr.body_table_inputs(RIG)
    shipped = tables.read_table(gr.TABLE_PATH, gr.body_table_key(*inputs))
    assert shipped is not None, "the shipped table's key does not match the built-in rig: " \
                                "run `make sim-tables`"
    fresh = gr.compute_body_table(*inputs)
    for name in ("grid", "tension", "turns"):  # the table's inputs: exact
        np.testing.assert_array_equal(fresh[name], shipped[name])
    for name in ("tips", "pulled", "release_tips", "release_pulled"):  # m (tips: x, y; rad)
        np.testing.assert_allclose(fresh[name], shipped[name], rtol=0, atol=TABLE_AGREEMENT)
    # Not vacuous: the body bends by centimetres over the table, far beyond the tolerance.
    assert np.ptp(shipped["tips"][..., 1]) > 1000 * TABLE_AGREEMENT


def test_another_body_computes_its_table_once(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    calls = []
    real = gr.compute_body_table

    def counting(*args):
        calls.append(args)
        return real(*args)

    monkeypatch.setattr(gr, "compute_body_table", counting)
    gr._body_table.cache_clear()
    body, low, high = gr.body_table_inputs(RIG)
    stiffer = (dataclasses.replace(body, stiffness=body.stiffness * 1.5), low, high)
    try:
        first = gr._body_table(*stiffer)
        assert len(calls) == 1
        assert len(list((tmp_path / "softlab").glob("growing-robot-table-*.npz"))) == 1
        gr._body_table.cache_clear()
        again = gr._body_table(*stiffer)          # read back from the user's cache
        gr._body_table(*gr.body_table_inputs(RIG))  # the built-in rig: shipped
        assert len(calls) == 1
        for a, b in zip(first, again, strict=True):
            np.testing.assert_array_equal(a, b)
    finally:
        gr._body_table.cache_clear()
