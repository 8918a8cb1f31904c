"""The events' peak search and moving mean equal scipy's (issue 30: the fit no longer imports
scipy.signal and scipy.ndimage)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import uniform_filter1d
from scipy.signal import find_peaks as scipy_find_peaks

from mocap_fit.fit.signal1d import find_peaks, moving_mean


@pytest.mark.parametrize("size", [1, 2, 3, 4, 10, 11])
def test_moving_mean_is_scipys_uniform_filter(size):
    rng = np.random.default_rng(size)
    x = rng.normal(size=(200, 2))
    assert np.allclose(moving_mean(x, size), uniform_filter1d(x, size, axis=0, mode="nearest"),
                       rtol=0, atol=1e-12)
    y = rng.normal(size=300)
    assert np.allclose(moving_mean(y, size), uniform_filter1d(y, size, mode="nearest"),
                       rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", range(12))
def test_find_peaks_is_scipys(seed):
    """Random walks, some with flat stretches (plateaus at peaks and elsewhere), over the
    distances and prominences the events use."""
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.normal(size=400))
    if seed % 2:
        x = np.round(x, 0)  # plateaus
    for distance in (None, 1, 5, 12.3):
        for prominence in (None, 0.5, 2.0):
            want = scipy_find_peaks(x, distance=distance, prominence=prominence)[0]
            assert np.array_equal(find_peaks(x, distance, prominence), want), (distance,
                                                                               prominence)


def test_find_peaks_edges():
    assert find_peaks(np.array([3.0, 1.0, 2.0])).size == 0  # an end is no peak
    assert find_peaks(np.array([0.0, 2.0, 2.0, 2.0, 0.0])).tolist() == [2]  # a flat top: middle
    assert find_peaks(np.array([0.0, 2.0, 2.0])).size == 0  # a plateau to the end
    assert find_peaks(np.array([1.0, 2.0])).size == 0
