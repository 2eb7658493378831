"""Values made ready for JSON (``--json`` outputs, session attributes): the one cleaner.

JSON has no NaN or infinity: they become ``null``; numpy scalars and arrays become Python
numbers and lists, paths strings, mapping keys strings, recursively.
"""

from __future__ import annotations

import math
from os import PathLike
from typing import Any


def json_safe(value: Any) -> Any:
    """``value`` with NaN/inf -> None, numpy -> Python, paths -> str, recursively."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        if all(type(v) is int or (type(v) is float and v - v == 0.0) for v in value):
            return list(value)         # plain finite numbers (a column already cleaned)
        return [json_safe(v) for v in value]
    if isinstance(value, PathLike):
        return str(value)
    if hasattr(value, "tolist") and not isinstance(value, str | bytes):  # numpy
        kind = getattr(getattr(value, "dtype", None), "kind", "")
        if kind and (kind in "iub" or (kind == "f" and _all_finite(value))):
            return value.tolist()      # nothing to clean: no walk over every element
        return json_safe(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _all_finite(array) -> bool:
    import numpy as np  # (an array was given: numpy is imported already)

    return bool(np.isfinite(array).all())


__all__ = ["json_safe"]
