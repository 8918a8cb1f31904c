"""Inertia ellipsoids (for drawing segments in Rerun and OpenSim)."""

from __future__ import annotations

import numpy as np


def ellipsoid_half_sizes(inertia: np.ndarray, mass: np.ndarray) -> np.ndarray:
    """Semi-axes (S, 3) of the uniform ellipsoid with the given principal inertia and mass."""
    d = np.einsum("sii->si", inertia)
    a2 = 2.5 / mass[:, None] * (d.sum(axis=1, keepdims=True) - 2 * d)
    return np.sqrt(np.clip(a2, 1e-6, None))
