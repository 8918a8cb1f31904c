"""Compiled kernels of the trajectory smoother (:mod:`mocap_fit.fit.smooth`): the roughness term,
the banded factorisations of its normal matrix, the scalar smoothers of the cut-off search and
the posterior's block traces.

Conventions are those of the fit (frames first; quaternions scalar-last; R body -> lab;
lab-frame increments R <- exp([δ]×) R). The entry points run with SIGTERM and SIGINT
deferred (:mod:`mocap_fit.signals`): a Python signal handler must not run inside numba's own C
code; no kernel calls an entry point.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mocap_fit.fit.kernels.linalg import REASSOCIATE, rotate_left_one
from mocap_fit.signals import deferring_signals


@njit(cache=True, fastmath=REASSOCIATE)
def _chol_inverse(a, lo, inv):
    """The lower Cholesky factor lo of the symmetric a (n, n) (lower triangle read) and its
    inverse inv (lower triangular); False if a is not positive definite."""
    n = a.shape[0]
    for j in range(n):
        d = a[j, j]
        for k in range(j):
            d -= lo[j, k] * lo[j, k]
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        lo[j, j] = d
        r = 1.0 / d  # one division a column: n² / 2 of them took a quarter of the time
        for i in range(j + 1, n):
            v = a[i, j]
            for k in range(j):
                v -= lo[i, k] * lo[j, k]
            lo[i, j] = v * r
    inv[:] = 0.0
    for i in range(n):
        di = 1.0 / lo[i, i]
        for k in range(i):
            lik = lo[i, k] * di
            for j in range(k + 1):
                inv[i, j] -= lik * inv[k, j]
        inv[i, i] = di
    return True


@njit(cache=True)
def _roughness_blocks(jm, j0, jp, lam, never, n_f):
    """The roughness term's normal-matrix blocks per segment, (F, S, 3, 3) each: on the diagonal
    (frame t), H_{t+1,t} and H_{t+2,t} (the reference's fit.smooth._prior_blocks, transposed
    below the diagonal), λ_s J_aᵀ J_b from the Jacobians of e(t') with respect to frames t'
    (jm), t' + 1 (j0) and t' + 2 (jp); none for the segments ``never``."""
    m, n_s = jm.shape[0], jm.shape[1]
    dpr = np.zeros((n_f, n_s, 3, 3))
    bpr = np.zeros((n_f, n_s, 3, 3))
    cpr = np.zeros((n_f, n_s, 3, 3))
    for tp in range(m):
        for s in range(n_s):
            if never[s]:
                continue
            ls = lam[s]
            for y in range(3):
                for x in range(3):
                    d0 = 0.0
                    d1 = 0.0
                    d2 = 0.0
                    b0 = 0.0
                    b1 = 0.0
                    c0 = 0.0
                    for k in range(3):
                        d0 += jm[tp, s, k, y] * jm[tp, s, k, x]
                        d1 += j0[tp, s, k, y] * j0[tp, s, k, x]
                        d2 += jp[tp, s, k, y] * jp[tp, s, k, x]
                        b0 += j0[tp, s, k, y] * jm[tp, s, k, x]
                        b1 += jp[tp, s, k, y] * j0[tp, s, k, x]
                        c0 += jp[tp, s, k, y] * jm[tp, s, k, x]
                    dpr[tp, s, y, x] += ls * d0
                    dpr[tp + 1, s, y, x] += ls * d1
                    dpr[tp + 2, s, y, x] += ls * d2
                    bpr[tp, s, y, x] += ls * b0
                    bpr[tp + 1, s, y, x] += ls * b1
                    cpr[tp, s, y, x] = ls * c0
    return dpr, bpr, cpr


@njit(cache=True)
def _penta_factor(hred, jm, j0, jp, lam, never, mu_lm, fac):
    """Block LDLᵀ factorisation H = L D Lᵀ of the smoother's normal matrix, block-pentadiagonal
    over frames with blocks of n = 3S: the frames' reduced marker blocks hred (F, n, n) plus each
    segment's roughness blocks λ_s J_aᵀ J_b from the Jacobians of the second differences e(t'),
    t' = 0 .. F − 3 (centred at t' + 1), with respect to frames t' (jm), t' + 1 (j0) and t' + 2
    (jp), (F − 2, S, 3, 3); none for the segments ``never`` (S,) (held fixed); Marquardt damping
    mu_lm |diag| (+ 1e-12 of its mean) on the diagonal. The same matrix as the reference's
    banded storage (fit.smooth._banded_normal), factored frame by frame with BLAS products.
    With B_t = H_{t+1,t} and C_t = H_{t+2,t}, which come from the roughness term alone (one 3 x 3
    block per segment), L's blocks are L_{t+1,t} = Z_tᵀ and L_{t+2,t} = C_t S_t⁻¹, D = diag(S_t):

        S_t = H_tt − B̄_{t−1} Z_{t−1} − C_{t−2} S_{t−2}⁻¹ C_{t−2}ᵀ,
        B̄_t = B_t − C_{t−1} Z_{t−1},   Z_t = S_t⁻¹ B̄_tᵀ

    three n x n products a frame (S_t⁻¹ from its Cholesky factor, B̄ Z and S⁻¹ B̄ᵀ); the products
    with C are block-diagonal, hence cheap. The factor is computed in float64 and stored in fac
    (F, 2, n, n): fac[t, 0] = S_t⁻¹, fac[t, 1] = Z_t, in fac's dtype (float64, or float32 for
    the smoother's chord steps: half the memory and memory traffic). fac may share hred's
    memory (hred.view(np.float32).reshape(F, 2, n, n)): frame t of hred is read before
    frame t of fac is written (hred is then spent). Returns (ok, fac, C_t blocks
    (F, S, 3, 3)); ok is False if H is not positive definite."""
    n_f, n = hred.shape[0], hred.shape[1]
    n_s = n // 3
    dpr, bpr, cpr = _roughness_blocks(jm, j0, jp, lam, never, n_f)
    tot = 0.0
    for t in range(n_f):
        for i in range(n):
            tot += abs(hred[t, i, i] + dpr[t, i // 3, i % 3, i % 3])
    floor = 1e-12 * tot / (n_f * n) + 1e-30
    sinv = np.zeros((3, n, n))  # S_t⁻¹ of the last three frames, in float64
    zz = np.zeros((2, n, n))  # Z_t and B̄_t of the last two
    bb = np.zeros((2, n, n))
    a = np.empty((n, n))
    lo = np.empty((n, n))
    inv = np.empty((n, n))
    tmp = np.empty((n, n))
    cs = np.empty((n, n))
    for t in range(n_f):
        a[:] = hred[t]
        for s in range(n_s):
            for x in range(3):
                for y in range(3):
                    a[3 * s + x, 3 * s + y] += dpr[t, s, x, y]
        for i in range(n):
            a[i, i] += mu_lm * abs(a[i, i]) + floor
        if t >= 1:
            np.dot(bb[(t - 1) % 2], zz[(t - 1) % 2], tmp)
            a -= tmp
        if t >= 2:  # C S⁻¹ Cᵀ, C block-diagonal (only the lower triangle is read)
            sp = sinv[(t - 2) % 3]
            for s in range(n_s):
                for y in range(3):
                    c0, c1, c2 = cpr[t - 2, s, y, 0], cpr[t - 2, s, y, 1], cpr[t - 2, s, y, 2]
                    for j in range(n):
                        cs[3 * s + y, j] = (c0 * sp[3 * s, j] + c1 * sp[3 * s + 1, j]
                                            + c2 * sp[3 * s + 2, j])
            for i in range(n):
                s2 = i // 3
                y = i % 3
                c0, c1, c2 = cpr[t - 2, s2, y, 0], cpr[t - 2, s2, y, 1], cpr[t - 2, s2, y, 2]
                for j in range(i + 1):
                    a[i, j] -= c0 * cs[j, 3 * s2] + c1 * cs[j, 3 * s2 + 1] + c2 * cs[j, 3 * s2 + 2]
        if not _chol_inverse(a, lo, inv):
            return False, fac, cpr
        st = sinv[t % 3]
        np.dot(inv.T, inv, st)  # S⁻¹ = L⁻ᵀ L⁻¹
        fac[t, 0] = st
        if t + 1 < n_f:
            b = bb[t % 2]
            b[:] = 0.0
            for s in range(n_s):
                for x in range(3):
                    for y in range(3):
                        b[3 * s + x, 3 * s + y] = bpr[t, s, x, y]
            if t >= 1:  # − C_{t−1} Z_{t−1}
                zp = zz[(t - 1) % 2]
                for s in range(n_s):
                    for y in range(3):
                        c0, c1, c2 = cpr[t - 1, s, y, 0], cpr[t - 1, s, y, 1], cpr[t - 1, s, y, 2]
                        for j in range(n):
                            b[3 * s + y, j] -= (c0 * zp[3 * s, j] + c1 * zp[3 * s + 1, j]
                                                + c2 * zp[3 * s + 2, j])
            np.dot(st, b.T, zz[t % 2])
            fac[t, 1] = zz[t % 2]
    return True, fac, cpr


@njit(cache=True, fastmath=REASSOCIATE)
def _penta_solve(fac, cpr, b):
    """x (F, n) float64 solving L D Lᵀ x = b (F, n) with the factor of :func:`penta_factor`:
    forwards z_t = b_t − Z_{t−1}ᵀ z_{t−1} − C_{t−2} y_{t−2} with y_t = S_t⁻¹ z_t, then backwards
    x_t = S_t⁻¹ (z_t − C_tᵀ x_{t+2}) − Z_t x_{t+1}: four matrix-vector products a frame, in
    fac's dtype (BLAS), so to about 1e-6 of x with a float32 factor."""
    n_f, n = b.shape[0], b.shape[1]
    n_s = n // 3
    z = np.empty((n_f, n), fac.dtype)
    y = np.empty((3, n), fac.dtype)
    x = np.empty((n_f, n), fac.dtype)
    w = np.empty(n, fac.dtype)
    for t in range(n_f):
        w[:] = b[t]
        if t >= 1:
            w -= np.dot(z[t - 1], fac[t - 1, 1])  # Z_{t−1}ᵀ z_{t−1}
        if t >= 2:
            yp = y[(t - 2) % 3]
            for s in range(n_s):
                for k in range(3):
                    w[3 * s + k] -= (cpr[t - 2, s, k, 0] * yp[3 * s] + cpr[t - 2, s, k, 1]
                                     * yp[3 * s + 1] + cpr[t - 2, s, k, 2] * yp[3 * s + 2])
        z[t] = w
        y[t % 3] = np.dot(fac[t, 0], w)
    for t in range(n_f - 1, -1, -1):
        w[:] = z[t]
        if t + 2 < n_f:
            for s in range(n_s):  # − C_tᵀ x_{t+2}
                for k in range(3):
                    w[3 * s + k] -= (cpr[t, s, 0, k] * x[t + 2, 3 * s] + cpr[t, s, 1, k]
                                     * x[t + 2, 3 * s + 1] + cpr[t, s, 2, k] * x[t + 2, 3 * s + 2])
        x[t] = np.dot(fac[t, 0], w)
        if t + 1 < n_f:
            x[t] -= np.dot(fac[t, 1], x[t + 1])
    out = np.empty((n_f, n))
    out[:] = x
    return out


@njit(cache=True)
def _left_rotate(q, delta):
    """exp(δ) ⊗ q, normalised with w ≥ 0, for q (F, S, 4) and lab-frame increments δ (F, S, 3)
    (the numpy form: canonical_sign(quat_normalize(quat_mul(rotvec_quat(δ), q))))."""
    out = np.empty_like(q)
    for t in range(q.shape[0]):
        for s in range(q.shape[1]):
            rotate_left_one(delta[t, s, 0], delta[t, s, 1], delta[t, s, 2], q[t, s], out[t, s])
    return out


@njit(cache=True)
def _roughness(q, lam, with_jac):
    """The smoother's roughness term at the orientations q (F, S, 4), F ≥ 3: the increments
    a(t) = log(q(t + 1) ⊗ q(t)*) (F − 1, S, 3), their differences e(t') = a(t' + 1) − a(t')
    (F − 2, S, 3), the cost ½ Σ_s λ_s Σ |e|², the Jacobians of e(t') with respect to the
    increments of frames t', t' + 1 and t' + 2 (F − 2, S, 3, 3 each):

        J(t') = J_r⁻¹(a(t')),   J(t' + 1) = −J_r⁻¹(a(t' + 1)) − J_l⁻¹(a(t')),
        J(t' + 2) = J_l⁻¹(a(t' + 1)),   J_l⁻¹(a) = I − ½[a]× + c(θ)[a]×²,  J_r⁻¹ = J_l⁻ᵀ

    with c(θ) = 1/θ² − (1 + cos θ)/(2θ sin θ) (1/12 below θ = 1e-5; from the quaternion, with no
    further sine or cosine), and the gradient
    Σ λ_s Jᵀ e (F, S, 3) (fit.smooth.increments, jl_inv and smooth_stage1's numpy loop).
    Without ``with_jac`` the Jacobians are not kept (they are returned empty, (0, S, 3, 3)):
    a step of the smoother needs only the gradient."""
    n_f, n_s = q.shape[0], q.shape[1]
    a = np.empty((n_f - 1, n_s, 3))
    jl = np.empty((n_f - 1, n_s, 3, 3))
    for t in range(n_f - 1):
        for s in range(n_s):
            px, py, pz, pw = q[t + 1, s, 0], q[t + 1, s, 1], q[t + 1, s, 2], q[t + 1, s, 3]
            qx, qy, qz, qw = -q[t, s, 0], -q[t, s, 1], -q[t, s, 2], q[t, s, 3]
            x = pw * qx + px * qw + py * qz - pz * qy
            y = pw * qy - px * qz + py * qw + pz * qx
            z = pw * qz + px * qy - py * qx + pz * qw
            w = pw * qw - px * qx - py * qy - pz * qz
            if w < 0:
                x, y, z, w = -x, -y, -z, -w
            sn = np.sqrt(x * x + y * y + z * z)
            if sn > 1e-12:
                k = 2.0 * np.arctan2(sn, w) / sn
            else:
                k = 2.0
            a0, a1, a2 = x * k, y * k, z * k
            a[t, s, 0], a[t, s, 1], a[t, s, 2] = a0, a1, a2
            th = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            if th < 1e-5:
                c = 1.0 / 12.0
            else:  # (1 + cos θ) / (2θ sin θ) = cot(θ/2) / (2θ), cot(θ/2) = w / |v|
                c = 1.0 / th ** 2 - w / (2.0 * th * sn)
            # I − ½[a]× + c [a]×², with [a]×² = a aᵀ − |a|² I
            sq = a0 * a0 + a1 * a1 + a2 * a2
            m = jl[t, s]
            m[0, 0] = 1.0 + c * (a0 * a0 - sq)
            m[1, 1] = 1.0 + c * (a1 * a1 - sq)
            m[2, 2] = 1.0 + c * (a2 * a2 - sq)
            m[0, 1] = 0.5 * a2 + c * a0 * a1
            m[1, 0] = -0.5 * a2 + c * a0 * a1
            m[0, 2] = -0.5 * a1 + c * a0 * a2
            m[2, 0] = 0.5 * a1 + c * a0 * a2
            m[1, 2] = 0.5 * a0 + c * a1 * a2
            m[2, 1] = -0.5 * a0 + c * a1 * a2
    n_e = n_f - 2
    e = np.empty((n_e, n_s, 3))
    n_keep = n_e if with_jac else 0
    jm = np.empty((n_keep, n_s, 3, 3))
    j0 = np.empty((n_keep, n_s, 3, 3))
    jp = np.empty((n_keep, n_s, 3, 3))
    bm = np.empty((3, 3))  # one frame's Jacobians where they are not kept
    b0 = np.empty((3, 3))
    bp = np.empty((3, 3))
    grad = np.zeros((n_f, n_s, 3))
    cost = 0.0
    for t in range(n_e):
        for s in range(n_s):
            ls = lam[s]
            for i in range(3):
                e[t, s, i] = a[t + 1, s, i] - a[t, s, i]
                cost += 0.5 * ls * e[t, s, i] * e[t, s, i]
            um = jm[t, s] if with_jac else bm
            u0 = j0[t, s] if with_jac else b0
            up = jp[t, s] if with_jac else bp
            for i in range(3):
                for j in range(3):
                    um[i, j] = jl[t, s, j, i]
                    u0[i, j] = -jl[t + 1, s, j, i] - jl[t, s, i, j]
                    up[i, j] = jl[t + 1, s, i, j]
            e0, e1, e2 = e[t, s, 0], e[t, s, 1], e[t, s, 2]
            for j in range(3):
                grad[t, s, j] += ls * (um[0, j] * e0 + um[1, j] * e1 + um[2, j] * e2)
                grad[t + 1, s, j] += ls * (u0[0, j] * e0 + u0[1, j] * e1 + u0[2, j] * e2)
                grad[t + 2, s, j] += ls * (up[0, j] * e0 + up[1, j] * e1 + up[2, j] * e2)
    return a, e, cost, jm, j0, jp, grad


@njit(cache=True)
def _takahashi(diag_u, u1, u2, s00, s01, s02):
    """diag(A⁻¹) into s00 of a pentadiagonal A = UᵀU from its upper Cholesky factor (diagonal
    diag_u, U[i, i + 1] = u1[i], U[i, i + 2] = u2[i]) by the recurrence from the last row up,
    Σ_ij = δ_ij / U_ii² − Σ_k>i U_ik Σ_kj / U_ii (Takahashi; s01, s02: work arrays of the same
    length; the reference is fit.smooth._penta_inverse_diagonal)."""
    n = diag_u.shape[0]
    for i in range(n - 1, -1, -1):
        a1 = u1[i] / diag_u[i]
        a2 = u2[i] / diag_u[i]
        s11 = s00[i + 1] if i + 1 < n else 0.0
        s22 = s00[i + 2] if i + 2 < n else 0.0
        s12 = s01[i + 1] if i + 2 < n else 0.0
        s02[i] = -(a1 * s12 + a2 * s22)
        s01[i] = -(a1 * s11 + a2 * s12)
        s00[i] = 1.0 / diag_u[i] ** 2 - (a1 * s01[i] + a2 * s02[i])


@njit(cache=True)
def _scalar_smoothers(h, lam, rhs):
    """S scalar smoothers at once (fit.smooth.presmooth and the posterior SD): for each series
    s, A_s = diag(h[:, s]) + λ_s D2ᵀD2 (F ≥ 3; D2 the second-difference matrix), with 1e-12 of
    its mean diagonal added (fit.smooth._scalar_bands), factored A_s = UᵀU (U upper, bandwidth
    two), the solution x[:, s] of A_s x = rhs[:, s] (rhs (F, S, d)) and the diagonal of A_s⁻¹
    (F, S) by Takahashi's recurrence (:func:`_takahashi`). ok[s] is False where A_s is not
    positive definite (its x and diagonal are then zero). The numpy reference is scipy's
    banded Cholesky (fit.smooth.presmooth, fit.smooth._penta_inverse_diagonal)."""
    n, n_s = h.shape
    n_d = rhs.shape[2]
    x = np.zeros((n, n_s, n_d))
    var = np.zeros((n, n_s))
    ok = np.ones(n_s, np.bool_)
    dd = np.full(n, 6.0)  # D2ᵀD2: diagonal dd, first off-diagonal o1, second 1
    dd[0] = 1.0
    dd[n - 1] = 1.0
    if n > 3:
        dd[1] = 5.0
        dd[n - 2] = 5.0
    else:
        dd[1] = 4.0
    o1 = np.full(n - 1, -4.0)
    o1[0] = -2.0
    o1[n - 2] = -2.0
    u0 = np.empty(n)
    u1 = np.zeros(n)
    u2 = np.zeros(n)
    s00 = np.empty(n)
    s01 = np.empty(n)
    s02 = np.empty(n)
    for s in range(n_s):
        ls = lam[s]
        mean = 0.0
        for i in range(n):
            mean += h[i, s] + ls * dd[i]
        floor = 1e-12 * (mean / n)
        good = True
        for i in range(n):
            d = h[i, s] + ls * dd[i] + floor
            if i >= 1:
                d -= u1[i - 1] * u1[i - 1]
            if i >= 2:
                d -= u2[i - 2] * u2[i - 2]
            if not d > 0.0:
                good = False
                break
            u0[i] = np.sqrt(d)
            if i + 1 < n:
                v = ls * o1[i]
                if i >= 1:
                    v -= u1[i - 1] * u2[i - 1]
                u1[i] = v / u0[i]
            else:
                u1[i] = 0.0
            u2[i] = ls / u0[i] if i + 2 < n else 0.0
        if not good:
            ok[s] = False
            continue
        for i in range(n):  # Uᵀ y = rhs, in x
            for k in range(n_d):
                v = rhs[i, s, k]
                if i >= 1:
                    v -= u1[i - 1] * x[i - 1, s, k]
                if i >= 2:
                    v -= u2[i - 2] * x[i - 2, s, k]
                x[i, s, k] = v / u0[i]
        for i in range(n - 1, -1, -1):  # U x = y
            for k in range(n_d):
                v = x[i, s, k]
                if i + 1 < n:
                    v -= u1[i] * x[i + 1, s, k]
                if i + 2 < n:
                    v -= u2[i] * x[i + 2, s, k]
                x[i, s, k] = v / u0[i]
        _takahashi(u0, u1, u2, s00, s01, s02)
        var[:, s] = s00
    return x, var, ok


@njit(cache=True)
def _inverse_block_traces(h):
    """(F, S) the trace of each 3 x 3 diagonal block of h[f]⁻¹ for h (F, 3S, 3S) symmetric
    positive definite, from its Cholesky factor: (H⁻¹)_kk = Σ_i (L⁻¹)_ik² (the numpy form:
    the block traces of np.linalg.inv(h)); inf where h[f] is not positive definite."""
    n_f, n = h.shape[0], h.shape[1]
    out = np.zeros((n_f, n // 3))
    lo = np.empty((n, n))
    inv = np.empty((n, n))
    for f in range(n_f):
        if not _chol_inverse(h[f], lo, inv):
            out[f] = np.inf
            continue
        for i in range(n):
            for k in range(i + 1):
                out[f, k // 3] += inv[i, k] * inv[i, k]
    return out


@njit(cache=True, fastmath=REASSOCIATE)
def _band4_factor(blk):
    """In place, the block Cholesky factor of a symmetric positive definite matrix that is
    block-banded over frames with blocks n x n up to three frames apart: blk (F, 4, n, n),
    blk[t, k] = A_{t, t+k} (k = 0 the whole diagonal block; zero where t + k ≥ F). The smoother's
    normal matrix with the angular momentum term (:func:`mocap_fit.fit.smooth._normal_blocks`),
    whose Gauss-Newton blocks couple frames t − 1 .. t + 2; the reference is LAPACK's banded
    Cholesky of the same matrix (scipy's cholesky_banded, whose blocked algorithm gives results
    that depend on the number of BLAS threads; this one does not).

    Right-looking over frames, with the Schur complement of frames t .. t + 3 in a window W of
    4 x 4 blocks: L_t = chol(W_00), X_t = L_t⁻¹ W_0,1:4, W_1:4,1:4 −= X_tᵀ X_t (only as far as
    frame t's coupling reaches), then the window moves one frame on. blk[t, 0] becomes L_t⁻¹
    (lower triangular) and blk[t, 1:4] the n x n
    blocks of X_t, so that A = UᵀU with U_tt = L_tᵀ, U_t,t+k = X_t's k-th block. Returns False
    (blk spent) if A is not positive definite."""
    n_f, n = blk.shape[0], blk.shape[2]
    wb = np.zeros((4, 4, n, n))  # the window's blocks, each contiguous
    x = np.zeros((3, n, n))
    lo = np.empty((n, n))
    inv = np.empty((n, n))
    s = np.empty((n, n))
    for a in range(3):  # frames 0 .. 2 of the first window; frame 3 enters in the loop
        for b in range(a, 3):
            if b < n_f:
                wb[a, b] = blk[a, b - a]
                if b > a:
                    wb[b, a] = blk[a, b - a].T
    for t in range(n_f):
        if t + 3 < n_f:  # frame t + 3 enters: its blocks with t .. t + 3, not yet updated
            for a in range(4):
                wb[a, 3] = blk[t + a, 3 - a]
                if a < 3:
                    wb[3, a] = blk[t + a, 3 - a].T
        s[:] = wb[0, 0]
        if not _chol_inverse(s, lo, inv):
            return False
        # only as far as frame t's coupling reaches (outside the momentum term's frames the
        # block three frames on is zero); products of n x n blocks, which BLAS does not split
        # over its threads at this size (as in penta_factor), so that the result does not
        # depend on their number
        nb = 0
        for kb in range(3, 0, -1):
            if np.any(wb[0, kb] != 0.0):
                nb = kb
                break
        for k in range(nb):
            x[k] = np.dot(inv, wb[0, k + 1])
        for k in range(nb, 3):
            x[k] = 0.0
        for k in range(nb):
            for l in range(k, nb):
                wb[k + 1, l + 1] -= np.dot(x[k].T, x[l])
                if l > k:
                    wb[l + 1, k + 1] = wb[k + 1, l + 1].T
        blk[t, 0] = inv
        for k in range(3):
            blk[t, k + 1] = x[k]
        # the window moves one frame on
        wb[:3, :3] = wb[1:, 1:].copy()
        wb[3, :] = 0.0
        wb[:, 3] = 0.0
    return True


@njit(cache=True, fastmath=REASSOCIATE)
def _band4_solve(blk, b):
    """x (F, n) solving A x = b (F, n) with the factor of :func:`band4_factor`: forwards
    z_t = L_t⁻¹ (b_t − Σ_k X_{t−k,k}ᵀ z_{t−k}), backwards
    x_t = L_t⁻ᵀ (z_t − Σ_k X_{t,k} x_{t+k})."""
    n_f, n = b.shape[0], b.shape[1]
    z = np.empty((n_f, n))
    x = np.empty((n_f, n))
    v = np.empty(n)
    for t in range(n_f):  # plain loops, as in band4_factor
        v[:] = b[t]
        for k in range(1, 4):
            if t - k >= 0:
                for i in range(n):
                    c = z[t - k, i]
                    for j in range(n):
                        v[j] -= c * blk[t - k, k, i, j]
        for i in range(n):
            acc = 0.0
            for j in range(i + 1):
                acc += blk[t, 0, i, j] * v[j]
            z[t, i] = acc
    for t in range(n_f - 1, -1, -1):
        v[:] = z[t]
        for k in range(1, 4):
            if t + k < n_f:
                for i in range(n):
                    acc = 0.0
                    for j in range(n):
                        acc += blk[t, k, i, j] * x[t + k, j]
                    v[i] -= acc
        x[t] = 0.0
        for i in range(n):  # L⁻ᵀ v
            c = v[i]
            for j in range(i + 1):
                x[t, j] += blk[t, 0, i, j] * c
    return x


# the entry points, with SIGTERM and SIGINT deferred (mocap_fit.signals)
penta_factor = deferring_signals(_penta_factor)
penta_solve = deferring_signals(_penta_solve)
left_rotate = deferring_signals(_left_rotate)
roughness = deferring_signals(_roughness)
scalar_smoothers = deferring_signals(_scalar_smoothers)
inverse_block_traces = deferring_signals(_inverse_block_traces)
band4_factor = deferring_signals(_band4_factor)
band4_solve = deferring_signals(_band4_solve)
