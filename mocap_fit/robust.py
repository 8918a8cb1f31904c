"""The median and quantiles of samples with gaps, as ``np.nanmedian`` and ``np.nanquantile``
give them, at a fraction of their cost.

``np.nanmedian`` of a (frames, ...) array with fewer than 600 frames goes through numpy's masked
arrays (``np.ma.median``), and of more through ``apply_along_axis``: 2-3 ms a call on a walk,
called some 25 times a trial by the outlier tests and the calibration (issue 30). Here the
samples are sorted once along the axis (NaN last) and the middle one or two taken: the same
values, bit for bit (``tests/test_robust.py`` holds them to numpy's), NaN where a slice has no
sample, and no RuntimeWarning. ``np.nanquantile`` along an axis runs its 1-D quantile column
by column (2 ms for the pairs of a walk's segment); :func:`nanquantile` takes the same two
samples from one sort and interpolates between them as numpy's "linear" method does.

Conventions: NaN marks a missing sample.
"""

from __future__ import annotations

import numpy as np


def nanmedian(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """The median along ``axis`` of the samples that are not NaN (``np.nanmedian(x, axis)``):
    the middle sample, or the mean of the two middle ones; NaN where there is none."""
    x = np.moveaxis(np.asarray(x, dtype=float), axis, 0)
    if x.shape[0] == 0:
        return np.full(x.shape[1:], np.nan)
    s = np.sort(x, axis=0)  # NaN sort last
    n = x.shape[0] - np.isnan(x).sum(axis=0)
    lo = np.take_along_axis(s, np.maximum((n - 1) // 2, 0)[None], axis=0)[0]
    hi = np.take_along_axis(s, np.maximum(n // 2, 0)[None], axis=0)[0]
    out = np.where(n % 2 == 1, lo, (lo + hi) / 2.0)
    return np.where(n > 0, out, np.nan)[()]


def nanquantile(x: np.ndarray, q: float, axis: int = 0) -> np.ndarray:
    """The ``q`` quantile (0 ≤ q ≤ 1) along ``axis`` of the samples that are not NaN
    (``np.nanquantile(x, q, axis)``, its default "linear" method: Hyndman and Fan's 7th), the
    same numbers bit for bit: the virtual index (n − 1) q of the n samples sorted, and numpy's
    interpolation between its neighbours; NaN where there is no sample."""
    x = np.moveaxis(np.asarray(x, dtype=float), axis, 0)
    if x.shape[0] == 0:
        return np.full(x.shape[1:], np.nan)
    q = np.float64(q)
    s = np.sort(x, axis=0)  # NaN sort last
    n = x.shape[0] - np.isnan(x).sum(axis=0)
    virtual = (n - 1) * q  # numpy's "linear" virtual index
    prev = np.floor(virtual)
    gamma = virtual - prev
    last = np.maximum(n - 1, 0)
    lo = np.clip(prev, 0, last).astype(np.intp)
    hi = np.clip(prev + 1, 0, last).astype(np.intp)
    lo = np.where(virtual >= n - 1, last, lo)  # past the last sample: the last one
    a = np.take_along_axis(s, lo[None], axis=0)[0]
    b = np.take_along_axis(s, hi[None], axis=0)[0]
    diff = b - a
    out = np.where(gamma >= 0.5, b - diff * (1 - gamma), a + diff * gamma)
    return np.where(n > 0, out, np.nan)[()]
