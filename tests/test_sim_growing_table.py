"""The growing-robot twin's body table: shipped for the built-in rig, computed (and cached) for
any other (the shared machinery is tested in test_sim_arm_table.py)."""

from __future__ import annotations

import dataclasses

import numpy as np

from softlab.device.sim import growing_robot as gr
from softlab.device.sim import tables
from softlab.rigs import load_rig

RIG = load_rig("growing-robot")


def test_shipped_body_table_equals_a_fresh_computation():
    """The built-in rig's key matches the shipped file, whose arrays are the solver's (~1 s)."""
    inputs = gr.body_table_inputs(RIG)
    shipped = tables.read_table(gr.TABLE_PATH, gr.body_table_key(*inputs))
    assert shipped is not None, "the shipped table's key does not match the built-in rig: " \
                                "run `make sim-tables`"
    fresh = gr.compute_body_table(*inputs)
    for name in ("grid", "tension"):
        np.testing.assert_array_equal(fresh[name], shipped[name])
    for name in ("tips", "pulled"):
        np.testing.assert_allclose(fresh[name], shipped[name], rtol=1e-12, atol=1e-15)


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
