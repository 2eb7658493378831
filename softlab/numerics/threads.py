"""How many threads a batch may start.

A compiled batch (``softlab.models.rod``'s kernel) splits its samples over the cores it may run
on. A caller that already runs several batches at once gives each of its threads or processes
its share instead (:func:`limit_threads`, a pool's initializer: one core per thread of
``softlab estimate``'s model threads, the cores over the workers of ``--jobs``): threads inside
threads would only take turns on the same cores, and pay for it (a million samples of
``estimate --model all`` on two cores, four runs each taking turns: 18.9 CPU s with the rod's
kernel on its model's thread, 20.2 with it on two threads of its own beside the model threads).
"""
from __future__ import annotations

import os
import threading

__all__ = ["limit_threads", "thread_budget", "usable_cores"]

_here = threading.local()


def usable_cores() -> int:
    """The cores this process may run on (its affinity where the system tells it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:      # not on Linux
        return os.cpu_count() or 1


def thread_budget() -> int:
    """Threads a batch started from the calling thread may use: the usable cores, or its share
    where a pool runs other work beside it (:func:`limit_threads`)."""
    return getattr(_here, "budget", None) or usable_cores()


def limit_threads(count: int = 1) -> None:
    """A pool's initializer: what the calling thread starts uses at most ``count`` threads
    (one, the default: it stays on that thread)."""
    _here.budget = max(1, int(count))
