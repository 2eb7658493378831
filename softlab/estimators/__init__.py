"""Shape estimators: one name, one function, every rig that has the measurements it needs.

An estimator turns a recording's sensor columns into per-sample shape estimates::

    estimate(rig, samples, calibration=None) -> Estimate

``samples`` maps channel names (and ``t``, ``seq``) to arrays of shape (n,), SI units, exactly as
:meth:`softlab.store.SessionReader.stream` returns them. ``calibration`` is a
:class:`softlab.numerics.calibration.Calibration` or None. An estimator that cannot run
on a rig (missing channels or geometry, or a calibration it needs) raises
:class:`~softlab.errors.BadInput` with a one-line reason. Estimators live in modules of this
package; :data:`ESTIMATORS` maps each model
name to ``"module:function"`` (a module not written yet is skipped).
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from softlab.errors import BadInput

#: model name -> "module:function"
ESTIMATORS: dict[str, str] = {
    "cc": "softlab.estimators.cc:estimate",
    "lvpcc": "softlab.estimators.lvpcc:estimate",
    "discs": "softlab.estimators.discs:estimate",
    "continuous": "softlab.estimators.continuous:estimate",
    "poly": "softlab.estimators.poly:estimate",
    "rod": "softlab.estimators.rod:estimate",
}


@dataclass
class Estimate:
    """Per-sample estimates of one model over n samples.

    params  : {name: ndarray (n,)}        model parameters in SI (kappa 1/m, phi rad, ...)
    points  : ndarray (n, M, 3) or None   estimated positions (m) of M tracked points
    point_names : list[str], length M     the truth-channel prefix of each point, so point j
                                          compares with truth columns f"{name}_x", "_y", "_z"
                                          (planar rigs: z = 0)
    tip     : ndarray (n, 3)              estimated tip position, m
    flags   : ndarray (n,) int            model-specific bitmask; 0 = nominal
    flag_names : {bit: name}              what each bit means
    source  : str                         what the estimate was computed from, for a person
    """

    model: str
    params: dict[str, np.ndarray]
    tip: np.ndarray
    points: np.ndarray | None = None
    point_names: list[str] = field(default_factory=list)
    flags: np.ndarray | None = None
    flag_names: dict[int, str] = field(default_factory=dict)
    source: str = ""


Estimator = Callable[..., Estimate]


_expected = 0


def expect_samples(n: int) -> None:
    """Say that the coming estimator calls cover ``n`` samples in all (``softlab estimate``
    hands them over in blocks): an estimator with a one-time start-up cost decides from it
    whether to pay it (the rod's compiled kernel, :func:`softlab.models.rod.expect`)."""
    global _expected
    _expected = int(n)


def expected_samples() -> int:
    """What :func:`expect_samples` was last told (0: nothing)."""
    return _expected


def available() -> list[str]:
    """Model names whose estimator module exists."""
    return [name for name, target in ESTIMATORS.items()
            if importlib.util.find_spec(target.partition(":")[0]) is not None]


def get(name: str) -> Estimator:
    if name not in available():
        raise BadInput(f"unknown model '{name}' (models: {', '.join(available())})")
    module, _, func = ESTIMATORS[name].partition(":")
    return getattr(importlib.import_module(module), func)
