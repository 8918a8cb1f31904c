"""Batched rigid registration: the per-segment rigid fit (method.md section 3a with W1 = 0).

For each frame, minimise ``Σ_s X_s |b_s − r − R a_s|²`` over R and r: r = b̄ − R ā with weighted
centroids, and R from the Wahba problem of the centred vectors, solved by the q-method. Shapes:
template ``a`` (n, 3) or (frames, n, 3), points ``b`` (frames, n, 3) with NaN where missing,
weights (n,) or (frames, n).
"""

from __future__ import annotations

import numpy as np

from mocap_fit.geometry.quaternion import attitude_profile, degenerate, q_method, quat_rotate


def register(a: np.ndarray, b: np.ndarray, w: np.ndarray | None = None,
             min_points: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rigid fit of template ``a`` to points ``b`` per frame.

    Returns
    -------
    q : (frames, 4) quaternions (xyzw), NaN where undetermined
    r : (frames, 3) translation (the template origin in the lab), NaN where undetermined
    ok : (frames,) bool, False where fewer than ``min_points`` valid points or they are collinear
    """
    b = np.asarray(b, dtype=float)
    n_frames, n = b.shape[:2]
    a = np.broadcast_to(np.asarray(a, dtype=float), b.shape)
    valid = np.isfinite(b).all(axis=-1) & np.isfinite(a).all(axis=-1)
    ww = np.ones((n_frames, n)) if w is None else np.broadcast_to(w, (n_frames, n)).astype(float)
    ww = np.where(valid, ww, 0.0)
    bz = np.where(valid[..., None], b, 0.0)
    az = np.where(valid[..., None], a, 0.0)
    tot = ww.sum(axis=1)
    safe = np.where(tot > 0, tot, 1.0)
    abar = np.einsum("fn,fni->fi", ww, az) / safe[:, None]
    bbar = np.einsum("fn,fni->fi", ww, bz) / safe[:, None]
    ac = np.where(valid[..., None], az - abar[:, None], 0.0)
    bc = np.where(valid[..., None], bz - bbar[:, None], 0.0)
    q, _ = q_method(attitude_profile(ac, bc, ww))
    ok = (valid.sum(axis=1) >= min_points) & ~degenerate(ac, ww)
    r = bbar - quat_rotate(q, abar)
    q = np.where(ok[:, None], q, np.nan)
    r = np.where(ok[:, None], r, np.nan)
    return q, r, ok
