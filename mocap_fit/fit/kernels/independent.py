"""Compiled kernels of the independent fit (:mod:`mocap_fit.fit.independent`): one Wahba problem
per segment and frame, Davenport's q-method by Jacobi rotations (:func:`segment_wahba`,
:func:`q_method`).

Conventions are those of the fit (frames first; quaternions scalar-last; R body -> lab;
lab-frame increments R <- exp([δ]×) R). The entry points run with SIGTERM and SIGINT
deferred (:mod:`mocap_fit.signals`): a Python signal handler must not run inside numba's own C
code; no kernel calls an entry point.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mocap_fit.fit.kernels.linalg import jacobi_eigen
from mocap_fit.signals import deferring_signals

# ------------------------------------------------------------------------------------------------
# the independent fit: one Wahba problem per segment and frame (q-method by Jacobi rotations)


@njit(cache=True)
def _q_method_one(bmat, kbuf, vbuf, q):
    """Davenport's q-method for one attitude profile B (3, 3): q (4,) with w >= 0; returns the
    eigenvalue gap λ1 − λ2 (geometry.quaternion.q_method)."""
    sigma = bmat[0, 0] + bmat[1, 1] + bmat[2, 2]
    for i in range(3):
        for j in range(3):
            kbuf[i, j] = bmat[i, j] + bmat[j, i]
        kbuf[i, i] -= sigma
    z0 = bmat[1, 2] - bmat[2, 1]
    z1 = bmat[2, 0] - bmat[0, 2]
    z2 = bmat[0, 1] - bmat[1, 0]
    kbuf[0, 3] = kbuf[3, 0] = z0
    kbuf[1, 3] = kbuf[3, 1] = z1
    kbuf[2, 3] = kbuf[3, 2] = z2
    kbuf[3, 3] = sigma
    jacobi_eigen(kbuf, vbuf)
    best = 0
    for i in range(1, 4):
        if kbuf[i, i] > kbuf[best, best]:
            best = i
    second = -np.inf
    for i in range(4):
        if i != best and kbuf[i, i] > second:
            second = kbuf[i, i]
    sign = -1.0 if vbuf[3, best] < 0 else 1.0
    for i in range(4):
        q[i] = sign * vbuf[i, best]
    return kbuf[best, best] - second


@njit(cache=True)
def _q_method(bmat):
    """Batched q-method: bmat (N, 3, 3) -> q (N, 4) (w >= 0) and the eigenvalue gap (N,)."""
    n = bmat.shape[0]
    q = np.empty((n, 4))
    gap = np.empty(n)
    kbuf = np.empty((4, 4))
    vbuf = np.empty((4, 4))
    for i in range(n):
        gap[i] = _q_method_one(bmat[i], kbuf, vbuf, q[i])
    return q, gap


@njit(cache=True)
def _segment_wahba(body, meas, wgt, tol):
    """Per frame and segment: the weighted centroids abar (body) and bbar (lab), the attitude
    profile B = Σ w (a − ā)(b − b̄)ᵀ, whether the centred body points span fewer than two
    directions (second singular value of Σ w (a − ā)(a − ā)ᵀ at most ``tol`` times the first,
    or fewer than two valid points), the number of valid points, Σ w |a − ā|² and the q-method's
    quaternion: what :func:`mocap_fit.fit.independent.independent_fit` computes with numpy."""
    n_f, n_s, k = wgt.shape
    abar = np.zeros((n_f, n_s, 3))
    bbar = np.zeros((n_f, n_s, 3))
    bmat = np.zeros((n_f, n_s, 3, 3))
    degen = np.zeros((n_f, n_s), dtype=np.bool_)
    n_valid = np.zeros((n_f, n_s), dtype=np.int64)
    scale = np.zeros((n_f, n_s))
    q = np.zeros((n_f, n_s, 4))
    mm = np.empty((3, 3))
    vm = np.empty((3, 3))
    kbuf = np.empty((4, 4))
    vbuf = np.empty((4, 4))
    ac = np.empty(3)
    bc = np.empty(3)
    for f in range(n_f):
        for s in range(n_s):
            tot = 0.0
            nv = 0
            for m in range(k):
                w = wgt[f, s, m]
                if w > 0:
                    tot += w
                    nv += 1
                    for a in range(3):
                        abar[f, s, a] += w * body[s, m, a]
                        bbar[f, s, a] += w * meas[f, s, m, a]
            safe = tot if tot > 0 else 1.0
            for a in range(3):
                abar[f, s, a] /= safe
                bbar[f, s, a] /= safe
            mm[:] = 0.0
            for m in range(k):
                w = wgt[f, s, m]
                if w > 0:
                    for a in range(3):
                        ac[a] = body[s, m, a] - abar[f, s, a]
                        bc[a] = meas[f, s, m, a] - bbar[f, s, a]
                    for a in range(3):
                        for b in range(3):
                            bmat[f, s, a, b] += w * ac[a] * bc[b]
                            mm[a, b] += w * ac[a] * ac[b]
            scale[f, s] = mm[0, 0] + mm[1, 1] + mm[2, 2]
            jacobi_eigen(mm, vm)
            e0, e1, e2 = abs(mm[0, 0]), abs(mm[1, 1]), abs(mm[2, 2])
            hi = max(e0, max(e1, e2))
            lo = min(e0, min(e1, e2))
            mid = e0 + e1 + e2 - hi - lo
            degen[f, s] = (not (mid > tol * max(hi, 1e-300))) or nv < 2
            n_valid[f, s] = nv
            _q_method_one(bmat[f, s], kbuf, vbuf, q[f, s])
    return abar, bbar, bmat, degen, n_valid, scale, q


# the entry points, with SIGTERM and SIGINT deferred (mocap_fit.signals)
q_method = deferring_signals(_q_method)
segment_wahba = deferring_signals(_segment_wahba)
