"""Compiled kernel of the determination (:mod:`mocap_fit.fit.determination`): λ_min of each
segment's block of the stage-1 normal equations (:func:`determination`).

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
# determination: λ_min of each segment's block of the stage-1 normal equations


@njit(cache=True)
def _determination(R, r, body, wgt, member, pivot_joint, parent, lpar):
    """λ_min (F, S) of H_kk = Σ w (|d|² I − d dᵀ), d = x − p_k, over the valid markers x of k's
    subtree (``member[k, s]``), p_k its proximal joint centre (``pivot_joint[k]``, seen from the
    parent) or, for the root, the markers' weighted centroid: what
    :func:`mocap_fit.fit.determination.determination` computes with numpy."""
    n_f, n_s = r.shape[0], r.shape[1]
    k_max = body.shape[1]
    out = np.zeros((n_f, n_s))
    x = np.empty((n_s, k_max, 3))
    h = np.empty((3, 3))
    v = np.empty((3, 3))
    p = np.empty(3)
    d = np.empty(3)
    for f in range(n_f):
        for s in range(n_s):
            for m in range(k_max):
                for a in range(3):
                    x[s, m, a] = (r[f, s, a] + R[f, s, a, 0] * body[s, m, 0]
                                  + R[f, s, a, 1] * body[s, m, 1] + R[f, s, a, 2] * body[s, m, 2])
        for k in range(n_s):
            j = pivot_joint[k]
            if j >= 0:
                ps = parent[j]
                for a in range(3):
                    p[a] = (r[f, ps, a] + R[f, ps, a, 0] * lpar[j, 0] + R[f, ps, a, 1] * lpar[j, 1]
                            + R[f, ps, a, 2] * lpar[j, 2])
            else:
                tot = 0.0
                p[:] = 0.0
                for s in range(n_s):
                    if member[k, s]:
                        for m in range(k_max):
                            w = wgt[f, s, m]
                            if w > 0:
                                tot += w
                                for a in range(3):
                                    p[a] += w * x[s, m, a]
                if tot > 0:
                    for a in range(3):
                        p[a] /= tot
            h[:] = 0.0
            for s in range(n_s):
                if member[k, s]:
                    for m in range(k_max):
                        w = wgt[f, s, m]
                        if w > 0:
                            for a in range(3):
                                d[a] = x[s, m, a] - p[a]
                            dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
                            for a in range(3):
                                for b in range(3):
                                    h[a, b] -= w * d[a] * d[b]
                                h[a, a] += w * dd
            jacobi_eigen(h, v)
            lo = min(h[0, 0], min(h[1, 1], h[2, 2]))
            out[f, k] = lo if (np.isfinite(lo) and lo > 0.0) else 0.0
    return out


# the entry points, with SIGTERM and SIGINT deferred (mocap_fit.signals)
determination = deferring_signals(_determination)
