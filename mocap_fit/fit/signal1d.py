"""Two one-dimensional signal tools of the events, without scipy.signal and scipy.ndimage.

Importing ``scipy.signal`` costs a fit's process 0.4-1 s (it imports scipy.stats, optimize,
interpolate) and ``scipy.ndimage`` 0.4 s, for one peak search and one moving mean (issue 30).
These are the subsets the events use, with the same results (``tests/test_signal1d.py`` holds
them to scipy's):

- :func:`moving_mean`: ``scipy.ndimage.uniform_filter1d(x, size, axis=0, mode="nearest")``;
- :func:`find_peaks`: ``scipy.signal.find_peaks(x, distance=d, prominence=p)`` (its peaks).

Conventions: the first axis is time (samples).
"""

from __future__ import annotations

import numpy as np


def moving_mean(x: np.ndarray, size: int) -> np.ndarray:
    """The mean over ``size`` samples, the window [i − size // 2, i − size // 2 + size), the ends
    extended by their edge values (as scipy's ``mode="nearest"``), along axis 0."""
    x = np.asarray(x, dtype=float)
    size = int(size)
    if size <= 1:
        return x.copy()
    left, right = size // 2, size - 1 - size // 2
    pad = np.concatenate([np.repeat(x[:1], left, axis=0), x, np.repeat(x[-1:], right, axis=0)])
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(pad, axis=0)])
    return (c[size:] - c[:-size]) / size


def _local_maxima(x: np.ndarray) -> np.ndarray:
    """Indices of the local maxima of x (1-D): samples above their left neighbour and above the
    first different sample to their right; a flat top gives its middle (rounded down)."""
    n = len(x)
    if n < 3:
        return np.zeros(0, dtype=int)
    # runs of equal values: start of each run, its value, and its neighbours' values
    change = np.flatnonzero(np.diff(x) != 0) + 1
    starts = np.concatenate([[0], change])
    stops = np.concatenate([change, [n]])
    vals = x[starts]
    peak = np.zeros(len(starts), dtype=bool)
    peak[1:-1] = (vals[1:-1] > vals[:-2]) & (vals[1:-1] > vals[2:])
    return (starts[peak] + stops[peak] - 1) // 2


def _prominences(x: np.ndarray, peaks: np.ndarray) -> np.ndarray:
    """Each peak's prominence over the whole signal: its height above the higher of the lowest
    points between it and the nearest higher sample on either side (or the signal's end)."""
    out = np.empty(len(peaks))
    for k, p in enumerate(peaks):  # a few peaks a trial; each side searched at once
        higher = np.flatnonzero(x[:p] > x[p])
        lo = higher[-1] + 1 if higher.size else 0
        left = x[lo:p + 1].min()
        higher = np.flatnonzero(x[p + 1:] > x[p])
        hi = p + 1 + higher[0] if higher.size else len(x)
        right = x[p:hi].min()
        out[k] = x[p] - max(left, right)
    return out


def find_peaks(x: np.ndarray, distance: float | None = None,
               prominence: float | None = None) -> np.ndarray:
    """Peaks of x (1-D) as ``scipy.signal.find_peaks(x, distance=..., prominence=...)[0]``: the
    local maxima; then, from the highest down, each keeps the lower ones closer than
    ``distance`` samples out; then those with a prominence under ``prominence`` go."""
    x = np.asarray(x, dtype=float)
    peaks = _local_maxima(x)
    if distance is not None and peaks.size > 1:
        d = np.ceil(distance)
        keep = np.ones(len(peaks), dtype=bool)
        for i in np.argsort(x[peaks])[::-1]:  # scipy's order, ties included
            if not keep[i]:
                continue
            near = np.abs(peaks - peaks[i]) < d
            near[i] = False
            keep &= ~near
        peaks = peaks[keep]
    if prominence is not None and peaks.size:
        peaks = peaks[_prominences(x, peaks) >= prominence]
    return peaks
