"""Small recursive filters in plain numpy (no scipy.signal: importing it costs ~1.5 s, and the
simulated boards run one on every batch before the first sample)."""

from __future__ import annotations

import numpy as np

#: Rows per block of :func:`first_order_filter` (ak**BLOCK stays far from underflow).
BLOCK = 64


def first_order_filter(x: np.ndarray, ak: float, zi: np.ndarray) -> np.ndarray:
    """``y[k] = ak * y[k-1] + (1 - ak) * x[k]`` along axis 0, with ``ak * y[-1] = zi``.

    The same as ``scipy.signal.lfilter([1 - ak], [1, -ak], x, axis=0, zi=zi[None, :])[0]``
    (to rounding, ~1e-15 relative), computed block by block as a lower-triangular Toeplitz
    product, so a long stream costs a few matrix products, not a Python loop per sample.

    x : ndarray, shape (n, m);  ak : float in [0, 1);  zi : ndarray, shape (m,)
    returns : ndarray, shape (n, m)
    """
    x = np.asarray(x, dtype=float)
    n = len(x)
    out = np.empty_like(x)
    if n == 0:
        return out
    k = np.arange(min(n, BLOCK))
    lag = k[:, None] - k[None, :]
    toeplitz = np.where(lag >= 0, ak ** np.maximum(lag, 0), 0.0) * (1.0 - ak)
    powers = ak ** k  # y[k] gets ak**k * (ak * y[-1]) = ak**k * zi
    carry = np.asarray(zi, dtype=float)
    for start in range(0, n, BLOCK):
        block = x[start:start + BLOCK]
        size = len(block)
        out[start:start + size] = toeplitz[:size, :size] @ block + powers[:size, None] * carry
        carry = ak * out[start + size - 1]
    return out
