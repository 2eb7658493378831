"""Threads inside threads: a pool that runs models side by side keeps each batch on its thread."""
from concurrent.futures import ThreadPoolExecutor

from softlab.models import rod
from softlab.numerics.threads import limit_threads, thread_budget, usable_cores


def test_a_pools_thread_gives_its_batches_one_thread(monkeypatch):
    monkeypatch.setattr("softlab.numerics.threads.usable_cores", lambda: 4)
    n = 8 * rod.KERNEL_BLOCK
    assert thread_budget() == 4 and rod._threads(n) == 4
    with ThreadPoolExecutor(2, initializer=limit_threads) as pool:
        assert pool.submit(thread_budget).result() == 1
        assert pool.submit(rod._threads, n).result() == 1
    with ThreadPoolExecutor(1) as plain:                 # any other thread: the cores
        assert plain.submit(rod._threads, n).result() == 4
    assert rod._threads(n) == 4                           # and the caller's own is untouched
    assert rod._threads(rod.KERNEL_BLOCK // 2) == 1       # too few samples to split
    with ThreadPoolExecutor(1, initializer=limit_threads, initargs=(2,)) as share:
        assert share.submit(rod._threads, n).result() == 2   # a --jobs worker's share


def test_the_estimates_threads_keep_to_the_callers_budget(monkeypatch):
    from softlab.protocols import estimate

    monkeypatch.setattr(estimate, "MODEL_THREADS", 0)
    monkeypatch.setattr("softlab.numerics.threads.usable_cores", lambda: 4)
    pool = estimate._model_pool(5)
    assert pool._max_workers == 4
    pool.shutdown()
    with ThreadPoolExecutor(1, initializer=limit_threads) as worker:   # one thread: no pool
        assert worker.submit(estimate._model_pool, 5).result() is None


def test_usable_cores_is_at_least_one():
    assert usable_cores() >= 1
