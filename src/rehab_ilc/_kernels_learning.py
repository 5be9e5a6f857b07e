"""Compiled core of the zero-phase Q-filter (:mod:`rehab_ilc.control.learning`); kept apart
so that importing the learning module does not load numba."""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, parallel=True)
def filtfilt_rows(b, a, zi, x, out):
    """Forward then backward filtering of every row of ``x`` by (b, a), a[0] = 1, each pass
    starting from ``zi`` times its first sample. The recurrence is scipy's ``lfilter``
    (direct form II transposed) with the same order of operations."""
    nz = b.shape[0] - 1
    n = x.shape[1]
    for row in prange(x.shape[0]):  # rows are independent: members and parameters, on every core
        z = np.empty(nz)
        y = np.empty(n)
        r = np.empty(n)
        for pass_ in range(2):
            src = x[row] if pass_ == 0 else r
            for j in range(nz):
                z[j] = zi[j] * src[0]
            for k in range(n):
                xn = src[k]
                yn = z[0] + b[0] * xn
                for j in range(nz - 1):
                    z[j] = z[j + 1] + xn * b[j + 1] - yn * a[j + 1]
                z[nz - 1] = xn * b[nz] - yn * a[nz]
                y[k] = yn
            if pass_ == 0:
                for k in range(n):
                    r[k] = y[n - 1 - k]
        for k in range(n):
            out[row, k] = y[n - 1 - k]
    return out
