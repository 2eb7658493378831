"""tables.last_call_cache: the sperling arm's spline table, its basis cached for a repeated point
set, gives the uncached table's values to the bit."""

from __future__ import annotations

import numpy as np
import pytest

from softlab.device.sim import sperling_arm as sa
from softlab.device.sim import tables
from softlab.rigs import load_rig


class PlainTable(sa.BicubicTable):
    """The table without the cache its basis has (``last_call_cache``'s ``uncached``)."""
    _basis = sa.BicubicTable._basis.uncached


def _tables():
    data = tables.read_table(sa.TABLE_PATH, sa.table_key(*sa.mechanics_inputs(
        load_rig("sperling-arm"))))
    return (PlainTable(data["tx"], data["ty"], data["c"]),
            sa.BicubicTable(data["tx"], data["ty"], data["c"]))


def test_the_arms_table_caches_its_basis():
    assert sa.BicubicTable._basis.uncached is not sa.BicubicTable._basis


def test_cached_basis_gives_the_same_bits_on_a_sequence_with_repeats():
    plain, cached = _tables()
    rng = np.random.default_rng(3)
    calls = 0
    sets = [(rng.uniform(-0.05, 0.45, n), rng.uniform(-5.0, 65.0, n))
            for n in (9, 40, 125, 126, 1)]
    m, f = sets[1]
    sets.append((m.copy(), f.copy()))              # equal values, other arrays: a hit
    sets.append((m, np.where(f > 30, f, f + 1e-12)))  # one point moved in its last bits
    zero = np.zeros(20)
    sets += [(zero, zero), (-zero, zero), (zero, zero)]   # -0.0 is another point set
    order = [0, 0, 1, 1, 1, 2, 3, 3, 2, 5, 1, 6, 6, 4, 4, 7, 8, 9, 9]
    for k in order:
        x, y = sets[k]
        for which in ((0, 1), (1,), (2, 3), (0, 1, 2, 3)):
            got, want = cached.ev(x, y, which), plain.ev(x, y, which)
            assert got.tobytes() == want.tobytes() and got.shape == want.shape
            calls += 1
    assert calls == 4 * len(order)
    # the last result is kept (the same objects) and cannot be written into
    x, y = sets[1]
    first = cached._basis(x, y)
    assert cached._basis(x.copy(), y.copy()) is first
    with pytest.raises(ValueError, match="read-only"):
        first[0][0, 0, 0] = 1.0
    assert cached._basis(x + 1e-9, y) is not first


def test_cache_is_per_table():
    a, b = _tables()[1], _tables()[1]
    x = np.linspace(0.0, 0.4, 30)
    y = np.linspace(0.0, 60.0, 30)
    assert a._basis(x, y) is not b._basis(x, y)
    assert a._basis(x, y)[0].tobytes() == b._basis(x, y)[0].tobytes()
