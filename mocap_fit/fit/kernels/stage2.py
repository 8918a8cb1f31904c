"""Compiled kernel of exact stage 2 (:mod:`mocap_fit.fit.stage2`): the KKT solve of every frame
through its block-sparse Schur complement (:func:`stage2_exact`).

Conventions are those of the fit (frames first; quaternions scalar-last; R body -> lab;
lab-frame increments R <- exp([δ]×) R). The entry points run with SIGTERM and SIGINT
deferred (:mod:`mocap_fit.signals`): a Python signal handler must not run inside numba's own C
code; no kernel calls an entry point.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mocap_fit.fit.kernels.linalg import add_sym_block, inv3, ldl, ldl_solve, skew_set
from mocap_fit.signals import deferring_signals

# ------------------------------------------------------------------------------------------------
# exact stage 2: the KKT solve of every frame through its block-sparse Schur complement


@njit(cache=True)
def _mat3_mul(a, b, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@njit(cache=True)
def _mat3_mul_bt_add(a, b, out, scale):
    """out += scale · a bᵀ."""
    for i in range(3):
        for j in range(3):
            out[i, j] += scale * (a[i, 0] * b[j, 0] + a[i, 1] * b[j, 1] + a[i, 2] * b[j, 2])


@njit(cache=True)
def _stage2_exact(R, r, w0, v0, use, use_h, lref, href, masses, inertia, parent, child, lpar,
                 lchd, kinetic, pos, col_ptr, col_idx):
    """Velocities (ω, v) (F, S, 3) closest to (w0, v0) in the metric W (identity, or the
    kinetic-energy metric) with Δv_j = 0 and, where ``use``, ΔL = 0 and, where also ``use_h``,
    ΔH = 0 exactly:
    :func:`mocap_fit.fit.stage2._exact_stage2` frame by frame, with the Schur complement
    A W⁻¹ Aᵀ assembled block by block and factored on its fill-free pattern (``joint_layout``)."""
    n_f, n_s = r.shape[0], r.shape[1]
    n_j = parent.shape[0]
    nb = n_j + 2
    bl, bh = n_j, n_j + 1
    w_out = np.empty((n_f, n_s, 3))
    v_out = np.empty((n_f, n_s, 3))
    jw = np.empty((n_s, 3, 3))
    wom = np.empty((n_s, 3, 3))  # W⁻¹ blocks, ω
    wv = np.empty((n_s, 3, 3))  # W⁻¹ blocks, v
    xs = np.empty((n_j, 2, 3, 3))  # A_j,ω_s for the joint's parent (0) and child (1)
    rx = np.empty((n_s, 3, 3))  # m_s [ρ_s]×
    tmp = np.empty((3, 3))
    tmp2 = np.empty((3, 3))
    hmat = np.zeros((nb, nb, 3, 3))
    lmat = np.zeros((nb, nb, 3, 3))
    dinv = np.zeros((nb, 3, 3))
    rhs = np.zeros((nb, 3))
    lam = np.zeros((nb, 3))
    x0w = np.empty((n_s, 3))
    x0v = np.empty((n_s, 3))
    rho = np.empty(3)
    lv = np.empty(3)
    total = 0.0
    for s in range(n_s):
        total += masses[s]
    for f in range(n_f):
        for s in range(n_s):
            for a in range(3):
                x0w[s, a] = w0[f, s, a] if np.isfinite(w0[f, s, a]) else 0.0
                x0v[s, a] = v0[f, s, a] if np.isfinite(v0[f, s, a]) else 0.0
            _mat3_mul(R[f, s], inertia[s], tmp)
            for a in range(3):
                for b in range(3):
                    jw[s, a, b] = (tmp[a, 0] * R[f, s, b, 0] + tmp[a, 1] * R[f, s, b, 1]
                                   + tmp[a, 2] * R[f, s, b, 2])
            if kinetic:
                inv3(jw[s], wom[s])
                for a in range(3):
                    for b in range(3):
                        wv[s, a, b] = 0.0
                    wv[s, a, a] = 1.0 / masses[s]
            else:
                for a in range(3):
                    for b in range(3):
                        wom[s, a, b] = 0.0
                        wv[s, a, b] = 0.0
                    wom[s, a, a] = 1.0
                    wv[s, a, a] = 1.0
        rc0 = 0.0
        rc1 = 0.0
        rc2 = 0.0
        for s in range(n_s):
            rc0 += masses[s] * r[f, s, 0]
            rc1 += masses[s] * r[f, s, 1]
            rc2 += masses[s] * r[f, s, 2]
        rc0 /= total
        rc1 /= total
        rc2 /= total
        for s in range(n_s):
            rho[0], rho[1], rho[2] = r[f, s, 0] - rc0, r[f, s, 1] - rc1, r[f, s, 2] - rc2
            skew_set(rho, rx[s], masses[s])
        for j in range(n_j):
            p, c = parent[j], child[j]
            for a in range(3):
                lv[a] = R[f, p, a, 0] * lpar[j, 0] + R[f, p, a, 1] * lpar[j, 1] + R[
                    f, p, a, 2] * lpar[j, 2]
            skew_set(lv, xs[j, 0], -1.0)
            for a in range(3):
                lv[a] = R[f, c, a, 0] * lchd[j, 0] + R[f, c, a, 1] * lchd[j, 1] + R[
                    f, c, a, 2] * lchd[j, 2]
            skew_set(lv, xs[j, 1], 1.0)
        hmat[:] = 0.0
        rhs[:] = 0.0
        on = use[f]
        onh = on and use_h[f]
        # joint rows: A_j x0 and the blocks between joints that share a segment
        for j in range(n_j):
            pj_ = pos[j]
            segs = (parent[j], child[j])
            for e in range(2):
                s = segs[e]
                eps = 1.0 if e == 0 else -1.0
                for a in range(3):
                    rhs[pj_, a] += (xs[j, e, a, 0] * x0w[s, 0] + xs[j, e, a, 1] * x0w[s, 1]
                                    + xs[j, e, a, 2] * x0w[s, 2]) + eps * x0v[s, a]
                _mat3_mul(xs[j, e], wom[s], tmp)  # A_j,ω_s W⁻¹_ω
                for j2 in range(j + 1):
                    segs2 = (parent[j2], child[j2])
                    for e2 in range(2):
                        if segs2[e2] != s:
                            continue
                        eps2 = 1.0 if e2 == 0 else -1.0
                        p1, p2 = pos[j], pos[j2]
                        blk = tmp2
                        blk[:] = 0.0
                        _mat3_mul_bt_add(tmp, xs[j2, e2], blk, 1.0)
                        for a in range(3):
                            for b in range(3):
                                blk[a, b] += eps * eps2 * wv[s, a, b]
                        add_sym_block(hmat, p1, p2, blk)
                if on:
                    # with L: ε m_s W⁻¹_v ; with H: A_j,ω W⁻¹_ω J_wᵀ + ε W⁻¹_v (m[ρ]×)ᵀ
                    pl, ph = pos[bl], pos[bh]
                    blk = tmp2
                    for a in range(3):
                        for b in range(3):
                            blk[a, b] = eps * masses[s] * wv[s, a, b]
                    add_sym_block(hmat, pj_, pl, blk)
                    if onh:
                        blk[:] = 0.0
                        _mat3_mul_bt_add(tmp, jw[s], blk, 1.0)
                        _mat3_mul_bt_add(wv[s], rx[s], blk, eps)
                        add_sym_block(hmat, pj_, ph, blk)
        pl, ph = pos[bl], pos[bh]
        if on:
            for s in range(n_s):
                m = masses[s]
                for a in range(3):
                    rhs[pl, a] += m * x0v[s, a]
                    if onh:
                        rhs[ph, a] += (jw[s, a, 0] * x0w[s, 0] + jw[s, a, 1] * x0w[s, 1]
                                       + jw[s, a, 2] * x0w[s, 2] + rx[s, a, 0] * x0v[s, 0]
                                       + rx[s, a, 1] * x0v[s, 1] + rx[s, a, 2] * x0v[s, 2])
                    for b in range(3):
                        hmat[pl, pl, a, b] += m * m * wv[s, a, b]
                if onh:
                    # L–H: m W⁻¹_v (m[ρ]×)ᵀ
                    tmp2[:] = 0.0
                    _mat3_mul_bt_add(wv[s], rx[s], tmp2, m)
                    add_sym_block(hmat, pl, ph, tmp2)
                    # H–H: J_w W⁻¹_ω J_wᵀ + (m[ρ]×) W⁻¹_v (m[ρ]×)ᵀ
                    _mat3_mul(jw[s], wom[s], tmp)
                    _mat3_mul_bt_add(tmp, jw[s], hmat[ph, ph], 1.0)
                    _mat3_mul(rx[s], wv[s], tmp)
                    _mat3_mul_bt_add(tmp, rx[s], hmat[ph, ph], 1.0)
            for a in range(3):
                rhs[pl, a] -= lref[f, a]
                if onh:
                    rhs[ph, a] -= href[f, a]
                else:
                    hmat[ph, ph, a, a] = 1.0  # no H row: λ_H = 0
        else:
            for a in range(3):
                hmat[pl, pl, a, a] = 1.0
                hmat[ph, ph, a, a] = 1.0
        ldl(hmat, col_ptr, col_idx, lmat, dinv)
        ldl_solve(col_ptr, col_idx, lmat, dinv, rhs, lam)
        # x = x0 − W⁻¹ Aᵀ λ
        for s in range(n_s):
            for a in range(3):
                w_out[f, s, a] = 0.0
                v_out[f, s, a] = 0.0
        for j in range(n_j):
            lj = lam[pos[j]]
            segs = (parent[j], child[j])
            for e in range(2):
                s = segs[e]
                eps = 1.0 if e == 0 else -1.0
                for a in range(3):
                    w_out[f, s, a] += (xs[j, e, 0, a] * lj[0] + xs[j, e, 1, a] * lj[1]
                                       + xs[j, e, 2, a] * lj[2])
                    v_out[f, s, a] += eps * lj[a]
        if on:
            ll, lh = lam[pl], lam[ph]
            for s in range(n_s):
                for a in range(3):
                    w_out[f, s, a] += jw[s, 0, a] * lh[0] + jw[s, 1, a] * lh[1] + jw[
                        s, 2, a] * lh[2]
                    v_out[f, s, a] += masses[s] * ll[a] + (rx[s, 0, a] * lh[0] + rx[s, 1, a]
                                                           * lh[1] + rx[s, 2, a] * lh[2])
        for s in range(n_s):
            for a in range(3):
                lv[a] = w_out[f, s, a]
            for a in range(3):
                w_out[f, s, a] = x0w[s, a] - (wom[s, a, 0] * lv[0] + wom[s, a, 1] * lv[1]
                                              + wom[s, a, 2] * lv[2])
            for a in range(3):
                lv[a] = v_out[f, s, a]
            for a in range(3):
                v_out[f, s, a] = x0v[s, a] - (wv[s, a, 0] * lv[0] + wv[s, a, 1] * lv[1]
                                              + wv[s, a, 2] * lv[2])
    return w_out, v_out


# the entry points, with SIGTERM and SIGINT deferred (mocap_fit.signals)
stage2_exact = deferring_signals(_stage2_exact)
