"""The median of samples with gaps, as ``np.nanmedian`` gives it, at a fraction of its cost.

``np.nanmedian`` of a (frames, ...) array with fewer than 600 frames goes through numpy's masked
arrays (``np.ma.median``), and of more through ``apply_along_axis``: 2-3 ms a call on a walk,
called some 25 times a trial by the outlier tests and the calibration (issue 30). Here the
samples are sorted once along the axis (NaN last) and the middle one or two taken: the same
values, bit for bit (``tests/test_robust.py`` holds them to numpy's), NaN where a slice has no
sample, and no RuntimeWarning.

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
