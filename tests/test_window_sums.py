"""Per-configuration sums over blocks: a block's share made apart (on a model's thread) and added
later is the running sum's to the bit, and both are the plain per-configuration sums."""
import numpy as np
import pytest

from softlab.numerics import metrics


@pytest.mark.parametrize("ordered", [True, False])
def test_block_shares_added_later_are_the_running_sums(ordered):
    rng = np.random.default_rng(7)
    n, count = 1000, 6
    values = rng.normal(size=(n, 4, 3))
    values[rng.random(size=values.shape) < 0.02] = np.nan
    labels = np.repeat(np.arange(-1, count), n // (count + 1) + 1)[:n]
    if not ordered:
        labels = rng.permutation(labels)
    running = (np.zeros((count, 4, 3)), np.zeros((count, 4, 3)))
    later = (np.zeros((count, 4, 3)), np.zeros((count, 4, 3)))
    for lo in range(0, n, 128):
        block = slice(lo, lo + 128)
        metrics.window_sums(values[block], labels[block], count, into=running)
        part = metrics.block_window_sums(values[block], labels[block], count)
        metrics.add_window_sums(later, part)
    assert np.array_equal(running[0], later[0]) and np.array_equal(running[1], later[1])
    # the plain reference: each configuration's finite values summed and counted
    for k in range(count):
        rows = values[labels == k]
        assert np.array_equal(later[1][k], np.isfinite(rows).sum(axis=0))
        np.testing.assert_allclose(later[0][k], np.nansum(rows, axis=0), rtol=1e-12, atol=1e-12)
    whole = metrics.window_sums(values, labels, count)
    np.testing.assert_allclose(whole[0], later[0], rtol=1e-12, atol=1e-12)


def test_a_block_outside_every_configuration_adds_nothing():
    into = (np.ones((3, 2)), np.ones((3, 2)))
    assert metrics.block_window_sums(np.zeros((5, 2)), np.full(5, -1), 3) is None
    metrics.add_window_sums(into, None)
    assert np.array_equal(into[0], np.ones((3, 2)))
