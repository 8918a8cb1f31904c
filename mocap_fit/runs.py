"""Runs of True in 1-D frame masks (below every layer: the readers, the fit and the report
use them)."""

from __future__ import annotations

import numpy as np


def intervals(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) index pairs (stop exclusive) of the runs of True in a 1-D mask."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(),
                    strict=True))


def longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of True."""
    runs = intervals(mask)
    return max((b - a for a, b in runs), default=0)
