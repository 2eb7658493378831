"""The one JSON cleaner: NaN and infinity become null wherever they sit, numpy becomes Python."""
import json
from pathlib import Path

import numpy as np

from softlab.formats.json_values import json_safe


def test_numpy_and_non_finite_values_become_plain_json():
    value = {"a": np.array([1.0, np.nan, -np.inf]), "b": np.arange(3), "c": np.float64("nan"),
             "d": np.float32(1.5), "e": np.array([[1.0, 2.0]]), "f": np.bool_(True),
             "g": [np.nan, 1, (2.5, np.inf)], 3: Path("x/y.h5"), "h": np.array(["x", "y"]),
             "i": np.array([[np.nan], [1.0]])}
    out = json_safe(value)
    assert out == {"a": [1.0, None, None], "b": [0, 1, 2], "c": None, "d": 1.5,
                   "e": [[1.0, 2.0]], "f": True, "g": [None, 1, [2.5, None]], "3": "x/y.h5",
                   "h": ["x", "y"], "i": [[None], [1.0]]}
    assert type(out["b"][0]) is int and type(out["e"][0][0]) is float
    json.dumps(out, allow_nan=False)      # strict JSON
    # plain Python lists: kept as they are only where every value is a finite number
    assert json_safe([1.0, float("inf"), 2]) == [1.0, None, 2]
    assert json_safe([True, 1, 2.5, -0.0]) == [True, 1, 2.5, -0.0]
    assert json_safe((1, 2)) == [1, 2] and type(json_safe((1, 2))) is list
