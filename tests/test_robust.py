"""mocap_fit.robust's nanmedian and nanquantile against numpy's (issue 30: the same values, bit
for bit)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from mocap_fit.robust import nanmedian, nanquantile


@pytest.mark.parametrize("shape, axis", [((315, 40, 3), 0), ((4, 314, 40, 3), 0), ((5,), 0),
                                         ((700, 12), 0), ((3, 7), 1), ((1, 3), 0), ((2, 5), 0)])
def test_nanmedian_equals_numpy(shape, axis):
    rng = np.random.default_rng(3)
    x = rng.normal(size=shape)
    x[rng.random(shape) < 0.3] = np.nan
    if len(shape) > 1:
        x[(slice(None),) * axis + (0,)] = np.nan  # a slice with no sample at all
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        want = np.nanmedian(x, axis=axis)
    got = nanmedian(x, axis=axis)
    assert np.shape(got) == np.shape(want)
    assert np.array_equal(got, want, equal_nan=True)


def test_nanmedian_edges():
    assert np.isnan(nanmedian(np.full(4, np.nan)))
    assert nanmedian(np.array([1.0, np.inf, 3.0])) == 3.0
    assert nanmedian(np.array([2.0, np.nan, 1.0, 4.0, 3.0])) == 2.5
    assert nanmedian(np.zeros((0, 3))).shape == (3,)


@pytest.mark.parametrize("shape", [(315, 6), (40, 3), (1, 4), (2, 2), (700, 1), (5, 3, 2)])
@pytest.mark.parametrize("q", [0.0, 0.05, 0.5, 0.95, 0.99, 1.0, 0.3719])
def test_nanquantile_equals_numpy(shape, q):
    rng = np.random.default_rng(7)
    x = rng.normal(size=shape) * 0.01
    x[rng.random(shape) < 0.3] = np.nan
    x[:, 0] = np.nan  # a column with no sample
    if shape[0] > 3:
        x[: shape[0] // 2, -1] = 0.125  # ties
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        want = np.nanquantile(x, q, axis=0)
    got = nanquantile(x, q)
    assert np.shape(got) == np.shape(want)
    assert np.array_equal(got, want, equal_nan=True)
