"""Motion limits shared by the moving protocols (``move``, ``growing-steering``).

Per counted actuator, the travel per count and the top speed (:func:`actuator_motion`, from
the plan module, whose one limit check, :func:`~softlab.protocols.runner.check_limits` with
``start_counts``, also checks the travel and the speed each move needs); the time to allow for
a move (:func:`auto_time`).
A shared module of the protocol layer (``tests/test_layers.py``): protocols import it, not each
other.
"""

from __future__ import annotations

import math

import numpy as np

from softlab.protocols.runner import actuator_motion


def auto_time(distance_counts: np.ndarray, motion) -> float:
    """Time to allow for a move: the slowest actuator at full speed, x 1.5, plus 1 s."""
    need = 0.0
    for i, (_name, per, speed, (lo, hi), _a) in enumerate(motion[:len(distance_counts)]):
        top = speed * max(abs(lo), abs(hi))
        need = max(need, abs(distance_counts[i]) * per / top if top > 0 else math.inf)
    return 1.5 * need + 1.0


__all__ = ["actuator_motion", "auto_time"]
