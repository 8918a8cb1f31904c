"""Compiled kernels (numba) of the fitting core, one frame at a time.

Each kernel computes what a numpy function of the fit computes, and that numpy function stays the
reference (``mocap_fit.jit`` chooses; the tests hold the two equal):

- :func:`gauss_newton` is :func:`mocap_fit.fit.exact1._gauss_newton`, the exact stage 1
  (method.md section 5, "Exact constraints"): the same Gauss-Newton with Newton's second-order
  terms from the third step on, the same Marquardt damping and the same acceptance test, frame by
  frame. What differs is the linear algebra. The normal matrix of the chain is assembled in its
  tree structure: a marker on segment k depends on the orientations of k's ancestors only, so
  block (i, i') is non-zero only where one of the two is an ancestor of the other. With the root
  translation t as one more block (coupled to all), eliminated last, and the segments eliminated
  leaves first, a block LDLᵀ factorisation has no fill. Where the CM reference applies, P = 0
  (Σ μ_i r_i = r_c*) is kept as a linear constraint on (δ, Δt) and solved through its 3×3 Schur
  complement; this is the same step as the reference's, which eliminates t first (the constrained
  problem's reduced Hessian is Zᵀ H Z with Z = [I; −M], M = ∂(Σ μ_i r_i)/∂δ), and the damping is
  put on the reduced diagonal exactly as there.

Conventions are those of the fit (frames first; quaternions scalar-last; R body -> lab;
lab-frame increments R <- exp([δ]×) R).
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit

from mocap_fit.jit import deferring_signals

# ------------------------------------------------------------------------------------------------
# small dense helpers (3-vectors and 3x3 matrices)



# fastmath flags that let LLVM vectorise reductions (sums reassociated), without assuming that
# no NaN or infinity occurs
REASSOCIATE = {"reassoc", "contract"}


@njit(cache=True, inline="always")
def _left_rotate(d0, d1, d2, q, out):
    """out = exp(d) ⊗ q, normalised with w ≥ 0: the lab-frame increment d (rad) of the unit
    quaternion q (4,) (exact1.rotvec_quat, quat_mul, quat_normalize, canonical_sign)."""
    th = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if th > 1e-12:
        kk = np.sin(0.5 * th) / th
    else:
        kk = 0.5
    px, py, pz, pw = d0 * kk, d1 * kk, d2 * kk, np.cos(0.5 * th)
    qx, qy, qz, qw = q[0], q[1], q[2], q[3]
    nx = pw * qx + px * qw + py * qz - pz * qy
    ny = pw * qy - px * qz + py * qw + pz * qx
    nz = pw * qz + px * qy - py * qx + pz * qw
    nw = pw * qw - px * qx - py * qy - pz * qz
    nrm = np.sqrt(nx * nx + ny * ny + nz * nz + nw * nw)
    if nw / nrm < 0:
        nrm = -nrm
    out[0] = nx / nrm
    out[1] = ny / nrm
    out[2] = nz / nrm
    out[3] = nw / nrm


@njit(cache=True, inline="always")
def _quat_to_mat(q, out):
    x, y, z, w = q[0], q[1], q[2], q[3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    out[0, 0] = 1 - 2 * (yy + zz)
    out[0, 1] = 2 * (xy - wz)
    out[0, 2] = 2 * (xz + wy)
    out[1, 0] = 2 * (xy + wz)
    out[1, 1] = 1 - 2 * (xx + zz)
    out[1, 2] = 2 * (yz - wx)
    out[2, 0] = 2 * (xz - wy)
    out[2, 1] = 2 * (yz + wx)
    out[2, 2] = 1 - 2 * (xx + yy)


@njit(cache=True)
def _inv3(a, out):
    """Inverse of a 3x3 matrix by cofactors (zero where the matrix is exactly singular)."""
    c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    c01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    c02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    det = a[0, 0] * c00 + a[0, 1] * c01 + a[0, 2] * c02
    # an exactly singular block (nothing observes it) gets a zero inverse, not a division error
    inv = 1.0 / det if det != 0.0 else 0.0
    out[0, 0] = c00 * inv
    out[1, 0] = c01 * inv
    out[2, 0] = c02 * inv
    out[0, 1] = (a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]) * inv
    out[1, 1] = (a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]) * inv
    out[2, 1] = (a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]) * inv
    out[0, 2] = (a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]) * inv
    out[1, 2] = (a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]) * inv
    out[2, 2] = (a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]) * inv


@njit(cache=True)
def _add_sym_block(h, p1, p2, blk):
    """Add block blk at (p1, p2) of the symmetric block matrix h, and its transpose at
    (p2, p1) (once on the diagonal)."""
    if p1 == p2:
        for a in range(3):
            for b in range(3):
                h[p1, p1, a, b] += blk[a, b]
    else:
        for a in range(3):
            for b in range(3):
                h[p1, p2, a, b] += blk[a, b]
                h[p2, p1, b, a] += blk[a, b]


# ------------------------------------------------------------------------------------------------
# block LDLᵀ on a fixed (fill-free) block pattern


@njit(cache=True)
def _ldl(a, col_ptr, col_idx, lmat, dinv):
    """Factor the symmetric block matrix a (nb, nb, 3, 3), lower triangle in the pattern, in
    place order 0..nb-1: a = L D Lᵀ. col_idx[col_ptr[p]:col_ptr[p+1]] are the rows i > p of
    column p's non-zero blocks (the pattern after fill, ascending)."""
    nb = a.shape[0]
    for p in range(nb):
        _inv3(a[p, p], dinv[p])
        for u in range(col_ptr[p], col_ptr[p + 1]):
            i = col_idx[u]
            for r in range(3):
                for c in range(3):
                    lmat[i, p, r, c] = (a[i, p, r, 0] * dinv[p, 0, c] + a[i, p, r, 1]
                                        * dinv[p, 1, c] + a[i, p, r, 2] * dinv[p, 2, c])
        for u in range(col_ptr[p], col_ptr[p + 1]):
            i = col_idx[u]
            for v in range(col_ptr[p], u + 1):
                k = col_idx[v]  # k <= i
                for r in range(3):
                    for c in range(3):
                        a[i, k, r, c] -= (lmat[i, p, r, 0] * a[k, p, c, 0] + lmat[i, p, r, 1]
                                          * a[k, p, c, 1] + lmat[i, p, r, 2] * a[k, p, c, 2])


@njit(cache=True)
def _ldl_solve(col_ptr, col_idx, lmat, dinv, b, x):
    """x = (L D Lᵀ)⁻¹ b for b, x (nb, 3); b is overwritten."""
    nb = b.shape[0]
    for p in range(nb):
        for u in range(col_ptr[p], col_ptr[p + 1]):
            i = col_idx[u]
            for r in range(3):
                b[i, r] -= lmat[i, p, r, 0] * b[p, 0] + lmat[i, p, r, 1] * b[p, 1] + lmat[
                    i, p, r, 2] * b[p, 2]
    for p in range(nb):
        for r in range(3):
            x[p, r] = dinv[p, r, 0] * b[p, 0] + dinv[p, r, 1] * b[p, 1] + dinv[p, r, 2] * b[p, 2]
    for p in range(nb - 1, -1, -1):
        for u in range(col_ptr[p], col_ptr[p + 1]):
            i = col_idx[u]
            for r in range(3):
                x[p, r] -= lmat[i, p, 0, r] * x[i, 0] + lmat[i, p, 1, r] * x[i, 1] + lmat[
                    i, p, 2, r] * x[i, 2]


# ------------------------------------------------------------------------------------------------
# exact stage 1


@njit(cache=True)
def _evaluate(q, meas, wgt, body, nmk, ref, free_t, parent, child, lpar, lchd, jorder, root, mu,
              roll_ref, roll_rows, roll_w, prior_w, R, lp, lc, r, c, res):
    """Cost of orientations q (S, 4) for one frame; fills R, the joint levers lp = R_p L_pj and
    lc = R_c L_cj, the CMs r (with the root translation), the rotated markers c and the
    residuals res (0 where a marker is missing)."""
    n_s = q.shape[0]
    for s in range(n_s):
        _quat_to_mat(q[s], R[s])
    for j in range(parent.shape[0]):
        p, ch = parent[j], child[j]
        for a in range(3):
            lp[j, a] = R[p, a, 0] * lpar[j, 0] + R[p, a, 1] * lpar[j, 1] + R[p, a, 2] * lpar[j, 2]
            lc[j, a] = R[ch, a, 0] * lchd[j, 0] + R[ch, a, 1] * lchd[j, 1] + R[ch, a, 2] * lchd[
                j, 2]
    for a in range(3):
        r[root, a] = 0.0
    for u in range(jorder.shape[0]):
        j = jorder[u]
        for a in range(3):
            r[child[j], a] = r[parent[j], a] + lp[j, a] - lc[j, a]
    for s in range(n_s):
        for m in range(nmk[s]):
            for a in range(3):
                c[s, m, a] = (R[s, a, 0] * body[s, m, 0] + R[s, a, 1] * body[s, m, 1]
                              + R[s, a, 2] * body[s, m, 2])
    t0 = 0.0
    t1 = 0.0
    t2 = 0.0
    if free_t:
        tot = 0.0
        for s in range(n_s):
            for m in range(nmk[s]):
                w = wgt[s, m]
                if w > 0:
                    tot += w
                    t0 -= w * (r[s, 0] + c[s, m, 0] - meas[s, m, 0])
                    t1 -= w * (r[s, 1] + c[s, m, 1] - meas[s, m, 1])
                    t2 -= w * (r[s, 2] + c[s, m, 2] - meas[s, m, 2])
        if tot > 0:
            t0 /= tot
            t1 /= tot
            t2 /= tot
    else:
        t0, t1, t2 = ref[0], ref[1], ref[2]
        for s in range(n_s):
            t0 -= mu[s] * r[s, 0]
            t1 -= mu[s] * r[s, 1]
            t2 -= mu[s] * r[s, 2]
    cost = 0.0
    for s in range(n_s):
        r[s, 0] += t0
        r[s, 1] += t1
        r[s, 2] += t2
        for m in range(nmk[s]):
            w = wgt[s, m]
            if w > 0:
                e2 = 0.0
                for a in range(3):
                    d = r[s, a] + c[s, m, a] - meas[s, m, a]
                    res[s, m, a] = d
                    e2 += d * d
                cost += 0.5 * w * e2
            else:
                res[s, m, 0] = 0.0
                res[s, m, 1] = 0.0
                res[s, m, 2] = 0.0
    for s in range(n_s):
        rf = roll_ref[s]
        if rf >= 0 and roll_rows[s]:
            e = 0.0
            for a in range(3):
                cv = R[s, a, 0] * roll_w[s, 0] + R[s, a, 1] * roll_w[s, 1] + R[s, a, 2] * roll_w[
                    s, 2]
                e += cv * R[rf, a, 1]
            cost += 0.5 * prior_w[s] * e * e
    return cost


@njit(cache=True)
def _skew_add(h, v, scale):
    """h += scale [v]×."""
    h[0, 1] -= scale * v[2]
    h[0, 2] += scale * v[1]
    h[1, 0] += scale * v[2]
    h[1, 2] -= scale * v[0]
    h[2, 0] -= scale * v[1]
    h[2, 1] += scale * v[0]


@njit(cache=True)
def _sym_outer_add(h, u, v, scale):
    """h += scale (½(u vᵀ + v uᵀ) − (u·v) I)."""
    dot = u[0] * v[0] + u[1] * v[1] + u[2] * v[2]
    for a in range(3):
        for b in range(3):
            h[a, b] += scale * 0.5 * (u[a] * v[b] + v[a] * u[b])
        h[a, a] -= scale * dot


@njit(cache=True)
def _constraint_vectors(lp, lc, mu, pj, path_seg, path_len, mvec):
    """m_s with M_s = [m_s]× = ∂(Σ μ_k r_k)/∂δ_s: the CM constraint's block for segment s."""
    n_s = mvec.shape[0]
    for s in range(n_s):
        for a in range(3):
            mvec[s, a] = 0.0
    for k in range(n_s):
        npath = path_len[k]
        for d in range(npath):
            seg = path_seg[k, d]
            vsum0 = 0.0
            vsum1 = 0.0
            vsum2 = 0.0
            if d < npath - 1:
                jin = pj[seg]
                vsum0 += lc[jin, 0]
                vsum1 += lc[jin, 1]
                vsum2 += lc[jin, 2]
            if d >= 1:
                jout = pj[path_seg[k, d - 1]]
                vsum0 -= lp[jout, 0]
                vsum1 -= lp[jout, 1]
                vsum2 -= lp[jout, 2]
            mvec[seg, 0] += mu[k] * vsum0
            mvec[seg, 1] += mu[k] * vsum1
            mvec[seg, 2] += mu[k] * vsum2


@njit(cache=True)
def _assemble(f, it, newton, wgt, nmk, c, res, R, lp, lc, amat, parent, child, pj, path_seg,
              path_len, pos, roll_ref, roll_rows, roll_w, prior_w, h, g, sr, crt, cmat, cxr, cvec,
              evec, cs, vv, blk, rho, ey, js, grad_only=False, newton_roll=False,
              diag_only=False, pt_blocks=True):
    """Stage 1's Gauss-Newton matrix h (tree blocks, the root translation last) and gradient g
    of frame f from its evaluation (c, res, R, lp, lc), with Newton's second-order terms where
    ``newton`` and it > 2 (see :func:`gauss_newton`): not for a segment whose roll rests on the
    roll prior, unless ``newton_roll`` (the smoother's full Hessian). With ``grad_only`` only g
    and the blocks of h in the root translation's row and column (which eliminating it
    needs; none of them without ``pt_blocks``, for a gradient under the CM reference); with
    ``diag_only`` those and the segments' diagonal blocks. Those passes clear only the blocks
    they write."""
    n_s = nmk.shape[0]
    n_j = parent.shape[0]
    if grad_only or diag_only:  # only the blocks these passes write (and read) are cleared
        pt = pos[n_s]
        if pt_blocks:
            h[pt] = 0.0
            h[:, pt] = 0.0
        if diag_only:
            for s in range(n_s):
                h[pos[s], pos[s]] = 0.0
    else:
        h[:] = 0.0
    g[:] = 0.0
    for k in range(n_s):
        wk = 0.0
        cs0 = 0.0
        cs1 = 0.0
        cs2 = 0.0
        cmat[:] = 0.0
        cxr[:] = 0.0
        for a in range(3):
            sr[k, a] = 0.0
            for bb in range(3):
                crt[k, a, bb] = 0.0
        for m in range(nmk[k]):
            w = wgt[f, k, m]
            if w > 0:
                wk += w
                c0, c1, c2 = c[k, m, 0], c[k, m, 1], c[k, m, 2]
                e0, e1, e2 = res[k, m, 0], res[k, m, 1], res[k, m, 2]
                cs0 += w * c0
                cs1 += w * c1
                cs2 += w * c2
                sr[k, 0] += w * e0
                sr[k, 1] += w * e1
                sr[k, 2] += w * e2
                if not grad_only:
                    cvec[0], cvec[1], cvec[2] = c0, c1, c2
                    evec[0], evec[1], evec[2] = e0, e1, e2
                    for a in range(3):
                        for bb in range(3):
                            cmat[a, bb] += w * cvec[a] * cvec[bb]
                            crt[k, a, bb] += w * cvec[a] * evec[bb]
                cxr[0] += w * (c1 * e2 - c2 * e1)
                cxr[1] += w * (c2 * e0 - c0 * e2)
                cxr[2] += w * (c0 * e1 - c1 * e0)
        if wk == 0.0:
            continue
        cs[0], cs[1], cs[2] = cs0, cs1, cs2
        trc = cmat[0, 0] + cmat[1, 1] + cmat[2, 2]
        npath = path_len[k]
        for d in range(npath):
            seg = path_seg[k, d]
            for a in range(3):
                vv[d, a] = 0.0
            if d < npath - 1:
                jin = pj[seg]
                for a in range(3):
                    vv[d, a] += lc[jin, a]
            if d >= 1:
                jout = pj[path_seg[k, d - 1]]
                for a in range(3):
                    vv[d, a] -= lp[jout, a]
        pt = pos[n_s]
        for d1 in range(npath):
            s1 = path_seg[k, d1]
            p1 = pos[s1]
            va = vv[d1]
            # gradient: −v × Σwρ (+ Σ w c × ρ on the segment itself)
            g[p1, 0] -= va[1] * sr[k, 2] - va[2] * sr[k, 1]
            g[p1, 1] -= va[2] * sr[k, 0] - va[0] * sr[k, 2]
            g[p1, 2] -= va[0] * sr[k, 1] - va[1] * sr[k, 0]
            if d1 == 0:
                for a in range(3):
                    g[p1, a] += cxr[a]
            # block (s1, t): −W [v]× (+ [Σ w c]× on the segment itself)
            if pt_blocks:
                blk[:] = 0.0
                _skew_add(blk, va, -wk)
                if d1 == 0:
                    _skew_add(blk, cs, 1.0)
                _add_sym_block(h, p1, pt, blk)
            if grad_only:
                continue
            for d2 in range(d1 if diag_only else 0, d1 + 1):
                s2 = path_seg[k, d2]
                p2 = pos[s2]
                vb = vv[d2]
                # Σ w J_aᵀ J_b, J = [v]× − δ(own) [c]×, with [x]×ᵀ[y]× = (x·y)I − y xᵀ
                dab = va[0] * vb[0] + va[1] * vb[1] + va[2] * vb[2]
                for a in range(3):
                    for bb in range(3):
                        blk[a, bb] = -wk * vb[a] * va[bb]
                    blk[a, a] += wk * dab
                if d2 == 0:
                    dac = va[0] * cs[0] + va[1] * cs[1] + va[2] * cs[2]
                    for a in range(3):
                        for bb in range(3):
                            blk[a, bb] += cs[a] * va[bb]
                        blk[a, a] -= dac
                if d1 == 0:
                    dcb = cs[0] * vb[0] + cs[1] * vb[1] + cs[2] * vb[2]
                    for a in range(3):
                        for bb in range(3):
                            blk[a, bb] += vb[a] * cs[bb]
                        blk[a, a] -= dcb
                if d1 == 0 and d2 == 0:
                    for a in range(3):
                        for bb in range(3):
                            blk[a, bb] -= cmat[a, bb]
                        blk[a, a] += trc
                _add_sym_block(h, p1, p2, blk)  # block (s1, s2) and its transpose
        for a in range(3):
            if pt_blocks:
                h[pt, pt, a, a] += wk
            g[pt, a] += sr[k, a]
    if newton and it > 2 and not grad_only:
        for k in range(n_s):
            if newton_roll or not roll_rows[f, k]:
                pk = pos[k]
                trr = crt[k, 0, 0] + crt[k, 1, 1] + crt[k, 2, 2]
                for a in range(3):
                    for bb in range(3):
                        h[pk, pk, a, bb] += 0.5 * (crt[k, a, bb] + crt[k, bb, a])
                    h[pk, pk, a, a] -= trr
        for j in range(n_j):
            for a in range(3):
                rho[a] = 0.0
            for k in range(n_s):
                ak = amat[k, j]
                if ak != 0.0:
                    for a in range(3):
                        rho[a] += ak * sr[k, a]
            sp, sc = parent[j], child[j]
            if newton_roll or not roll_rows[f, sp]:
                _sym_outer_add(h[pos[sp], pos[sp]], lp[j], rho, 1.0)
            if newton_roll or not roll_rows[f, sc]:
                _sym_outer_add(h[pos[sc], pos[sc]], lc[j], rho, -1.0)
    for s in range(n_s):
        rf = roll_ref[s]
        if rf >= 0 and roll_rows[f, s]:
            wr = prior_w[f, s]
            for a in range(3):
                cvec[a] = (R[s, a, 0] * roll_w[f, s, 0] + R[s, a, 1] * roll_w[f, s, 1]
                         + R[s, a, 2] * roll_w[f, s, 2])
                ey[a] = R[rf, a, 1]
            e = cvec[0] * ey[0] + cvec[1] * ey[1] + cvec[2] * ey[2]
            js[0] = cvec[1] * ey[2] - cvec[2] * ey[1]
            js[1] = cvec[2] * ey[0] - cvec[0] * ey[2]
            js[2] = cvec[0] * ey[1] - cvec[1] * ey[0]
            ps, pr = pos[s], pos[rf]
            for a in range(3):
                g[ps, a] += wr * e * js[a]
                g[pr, a] -= wr * e * js[a]
            if grad_only:
                continue
            for a in range(3):
                for bb in range(3):
                    jj = wr * js[a] * js[bb]
                    h[ps, ps, a, bb] += jj
                    h[pr, pr, a, bb] += jj
                    if not diag_only:
                        h[ps, pr, a, bb] -= jj
                        h[pr, ps, a, bb] -= jj


@njit(cache=True)
def _evaluation_buffers(n_s, n_j, k_max, width):
    """The work arrays of one frame's :func:`_evaluate` and :func:`_assemble`: R, lp, lc, r, c,
    res, h, g, sr, crt, vv, mvec, rho, ey, cmat, cxr, cvec, evec, cs, blk, js."""
    nb = n_s + 1
    return (np.empty((n_s, 3, 3)), np.empty((n_j, 3)), np.empty((n_j, 3)), np.empty((n_s, 3)),
            np.zeros((n_s, k_max, 3)), np.zeros((n_s, k_max, 3)), np.zeros((nb, nb, 3, 3)),
            np.zeros((nb, 3)), np.zeros((n_s, 3)), np.zeros((n_s, 3, 3)), np.zeros((width, 3)),
            np.zeros((n_s, 3)), np.zeros(3), np.zeros(3), np.zeros((3, 3)), np.zeros(3),
            np.zeros(3), np.zeros(3), np.zeros(3), np.zeros((3, 3)), np.zeros(3))


@njit(cache=True)
def gauss_newton(q0, meas, wgt, body, nmk, ref, free_t, amat, parent, child, lpar, lchd, jorder,
                 root, pj, path_seg, path_len, mu, roll_ref, roll_rows, roll_w, prior_w, pos,
                 col_ptr, col_idx, max_iter, tol, newton, damping, frozen, rows):
    """Exact stage 1 on frames (F, ...): q (F, S, 4), iterations per frame (F,), final cost
    (F,) and the CMs (F, S, 3) of the final orientations under the constraints.

    ``amat`` (S, J) weights the joints' second-order terms (the reference's ``amat``: the path
    matrix with the root free, Ã = A − 1 μᵀA under the CM reference); ``pos`` (S + 1,) is each
    block's place in the elimination order (segments leaves first, then t); ``frozen`` (F, S)
    marks segments whose increment is held at zero (exact1.frozen_segments). The data arrays
    (meas, wgt, ref, roll_rows, roll_w, prior_w, frozen) are the whole trial's, read at the frames
    ``rows`` (one per starting value in q0), so that no copy of them is made."""
    n_f, n_s = q0.shape[0], q0.shape[1]
    n_j = parent.shape[0]
    k_max = body.shape[1]
    nb = n_s + 1
    n = 3 * nb
    q_out = q0.copy()
    iters = np.zeros(n_f, dtype=np.int64)
    final = np.zeros(n_f)
    r_out = np.empty((n_f, n_s, 3))
    (R, lp, lc, r, c, res, h, g, sr, crt, vv, mvec, rho, ey, cmat, cxr, cvec, evec, cs, blk,
     js) = _evaluation_buffers(n_s, n_j, k_max, path_seg.shape[1])
    lmat = np.zeros((nb, nb, 3, 3))
    dinv = np.zeros((nb, 3, 3))
    b = np.zeros((nb, 3))
    x = np.zeros((nb, 3))
    xc = np.zeros((3, nb, 3))
    diag = np.zeros(n)
    q = np.empty((n_s, 4))
    qn = np.empty((n_s, 4))
    schur = np.zeros((3, 3))
    sinv = np.zeros((3, 3))
    cy = np.zeros(3)
    lam = np.zeros(3)
    for fi in range(n_f):
        f = rows[fi]
        for s in range(n_s):
            for a in range(4):
                q[s, a] = q0[fi, s, a]
        mu_lm = 1.0
        its = 0
        have = False  # the buffers hold the evaluation of q
        cost = 0.0
        for it in range(1, max_iter + 1):
            its = it
            if not have:
                cost = _evaluate(q, meas[f], wgt[f], body, nmk, ref[f], free_t, parent, child,
                                 lpar, lchd, jorder, root, mu, roll_ref, roll_rows[f], roll_w[f],
                                 prior_w[f], R, lp, lc, r, c, res)
            _assemble(f, it, newton, wgt, nmk, c, res, R, lp, lc, amat, parent, child, pj,
                      path_seg, path_len, pos, roll_ref, roll_rows, roll_w, prior_w, h, g, sr, crt,
                      cmat, cxr, cvec, evec, cs, vv, blk, rho, ey, js)
            # Marquardt damping on the diagonal of the matrix the reference solves: the full one
            # with the root free, the reduced Zᵀ H Z under the CM reference
            pt = pos[n_s]
            if not free_t:
                _constraint_vectors(lp, lc, mu, pj, path_seg, path_len, mvec)
                ndiag = 3 * n_s
                for s in range(n_s):
                    ps = pos[s]
                    m0, m1, m2 = mvec[s, 0], mvec[s, 1], mvec[s, 2]
                    for a in range(3):
                        # column a of M_s = [m]×: m × e_a
                        if a == 0:
                            col = (0.0, m2, -m1)
                        elif a == 1:
                            col = (-m2, 0.0, m0)
                        else:
                            col = (m1, -m0, 0.0)
                        hd = h[ps, ps, a, a]
                        cross = (h[ps, pt, a, 0] * col[0] + h[ps, pt, a, 1] * col[1]
                                 + h[ps, pt, a, 2] * col[2])
                        quad = 0.0
                        for b1 in range(3):
                            for b2 in range(3):
                                quad += col[b1] * h[pt, pt, b1, b2] * col[b2]
                        diag[3 * s + a] = abs(hd - 2.0 * cross + quad)
            else:
                ndiag = n
                for s in range(nb):
                    ps = pos[s] if s < n_s else pt
                    for a in range(3):
                        diag[3 * s + a] = abs(h[ps, ps, a, a])
            dmean = 0.0
            for i in range(ndiag):
                dmean += diag[i]
            dmean /= ndiag
            extra = mu_lm - 1.0
            if extra < 0.0:
                extra = 0.0
            for s in range(nb if free_t else n_s):
                ps = pos[s] if s < n_s else pt
                for a in range(3):
                    dg = diag[3 * s + a]
                    base = damping * dg + 1e-12 * dmean + 1e-30
                    h[ps, ps, a, a] += base * mu_lm + extra * 1e-6 * dg
            for s in range(n_s):
                if frozen[f, s]:
                    ps = pos[s]
                    for p in range(nb):
                        for a in range(3):
                            for bb in range(3):
                                h[ps, p, a, bb] = 0.0
                                h[p, ps, a, bb] = 0.0
                    for a in range(3):
                        h[ps, ps, a, a] = 1.0
                        g[ps, a] = 0.0
                        mvec[s, a] = 0.0  # its increment is zero: no part in the constraint
            _ldl(h, col_ptr, col_idx, lmat, dinv)
            for p in range(nb):
                for a in range(3):
                    b[p, a] = -g[p, a]
            _ldl_solve(col_ptr, col_idx, lmat, dinv, b, x)
            if not free_t:
                # the constraint C x = 0, C = [M | I]: x = y − X λ, (C X) λ = C y, X = H⁻¹ Cᵀ
                for col in range(3):
                    for p in range(nb):
                        for a in range(3):
                            b[p, a] = 0.0
                    for s in range(n_s):
                        # row col of M_s, as a vector over the block's 3 columns: (Mᵀ)_s e_col
                        m0, m1, m2 = mvec[s, 0], mvec[s, 1], mvec[s, 2]
                        ps = pos[s]
                        # M_s = [m]×; (M_sᵀ)[:, col] = M_s[col, :]
                        if col == 0:
                            b[ps, 0], b[ps, 1], b[ps, 2] = 0.0, -m2, m1
                        elif col == 1:
                            b[ps, 0], b[ps, 1], b[ps, 2] = m2, 0.0, -m0
                        else:
                            b[ps, 0], b[ps, 1], b[ps, 2] = -m1, m0, 0.0
                    b[pt, col] = 1.0
                    _ldl_solve(col_ptr, col_idx, lmat, dinv, b, xc[col])
                schur[:] = 0.0
                cy[:] = 0.0
                for row in range(3):
                    for s in range(n_s):
                        m0, m1, m2 = mvec[s, 0], mvec[s, 1], mvec[s, 2]
                        ps = pos[s]
                        if row == 0:
                            mr = (0.0, -m2, m1)
                        elif row == 1:
                            mr = (m2, 0.0, -m0)
                        else:
                            mr = (-m1, m0, 0.0)
                        for a in range(3):
                            cy[row] += mr[a] * x[ps, a]
                            for col in range(3):
                                schur[row, col] += mr[a] * xc[col, ps, a]
                    cy[row] += x[pt, row]
                    for col in range(3):
                        schur[row, col] += xc[col, pt, row]
                _inv3(schur, sinv)
                for a in range(3):
                    lam[a] = sinv[a, 0] * cy[0] + sinv[a, 1] * cy[1] + sinv[a, 2] * cy[2]
                for s in range(n_s):
                    ps = pos[s]
                    for a in range(3):
                        x[ps, a] -= xc[0, ps, a] * lam[0] + xc[1, ps, a] * lam[1] + xc[
                            2, ps, a] * lam[2]
            size = 0.0
            for s in range(n_s):
                ps = pos[s]
                d0, d1, d2 = x[ps, 0], x[ps, 1], x[ps, 2]
                for dd in (d0, d1, d2):
                    if abs(dd) > size:
                        size = abs(dd)
                _left_rotate(d0, d1, d2, q[s], qn[s])
            ok = True
            have = False
            if size > 1e-3 or it <= 3:
                cost_new = _evaluate(qn, meas[f], wgt[f], body, nmk, ref[f], free_t, parent,
                                     child, lpar, lchd, jorder, root, mu, roll_ref, roll_rows[f],
                                     roll_w[f], prior_w[f], R, lp, lc, r, c, res)
                ok = cost_new <= cost * (1 + 1e-12) + 1e-30
                if ok:
                    have = True
                    cost = cost_new
            if ok:
                for s in range(n_s):
                    for a in range(4):
                        q[s, a] = qn[s, a]
            if ok:
                mu_lm = max(mu_lm / 3.0, 1.0)
            else:
                mu_lm = mu_lm * 10.0
            if (ok and size <= tol) or mu_lm > 1e12:
                break
        if not have:
            cost = _evaluate(q, meas[f], wgt[f], body, nmk, ref[f], free_t, parent, child, lpar,
                             lchd, jorder, root, mu, roll_ref, roll_rows[f], roll_w[f],
                             prior_w[f], R, lp, lc, r, c, res)
        for s in range(n_s):
            for a in range(4):
                q_out[fi, s, a] = q[s, a]
            for a in range(3):
                r_out[fi, s, a] = r[s, a]
        iters[fi] = its
        final[fi] = cost
    return q_out, iters, final, r_out


# ------------------------------------------------------------------------------------------------
# set-up in Python: the tree, the elimination order and the fill-free pattern


def tree_layout(parent: np.ndarray, child: np.ndarray, n_s: int, roll_ref: np.ndarray) -> dict:
    """:func:`_tree_layout`, computed once per tree (its arrays are shared: do not modify)."""
    return _tree_layout_cached(tuple(int(p) for p in parent), tuple(int(c) for c in child),
                               int(n_s), tuple(int(r) for r in roll_ref))


@functools.lru_cache(maxsize=32)
def _tree_layout_cached(parent: tuple, child: tuple, n_s: int, roll_ref: tuple) -> dict:
    # (not made read-only: numba would compile a second signature for read-only arrays)
    return _tree_layout(np.array(parent, dtype=np.int64), np.array(child, dtype=np.int64), n_s,
                        np.array(roll_ref, dtype=np.int64))


def _tree_layout(parent: np.ndarray, child: np.ndarray, n_s: int, roll_ref: np.ndarray) -> dict:
    """The arrays :func:`gauss_newton` needs about the tree: joints in topological order, the
    root, each segment's parent joint, its path to the root, and the block pattern of the
    normal matrix (ancestor pairs, roll-prior pairs, the root translation coupled to all) with
    its elimination order (deepest segments first, t last) and the fill of that order."""
    parent = np.asarray(parent, dtype=np.int64)
    child = np.asarray(child, dtype=np.int64)
    pj = np.full(n_s, -1, dtype=np.int64)
    for j, ch in enumerate(child):
        pj[ch] = j
    roots = np.flatnonzero(pj < 0)
    root = int(roots[0])
    depth = np.zeros(n_s, dtype=np.int64)
    paths = []
    for s in range(n_s):
        path = [s]
        while pj[path[-1]] >= 0:
            path.append(int(parent[pj[path[-1]]]))
        paths.append(path)
        depth[s] = len(path) - 1
    jorder = np.array(sorted(range(len(parent)), key=lambda j: depth[child[j]]), dtype=np.int64)
    width = max(len(p) for p in paths)
    path_seg = np.full((n_s, width), -1, dtype=np.int64)
    path_len = np.array([len(p) for p in paths], dtype=np.int64)
    for s, p in enumerate(paths):
        path_seg[s, :len(p)] = p
    nb = n_s + 1
    order = sorted(range(n_s), key=lambda s: (-depth[s], s)) + [n_s]
    pairs = [(a, b) for p in paths for a in p for b in p]
    pairs += [(n_s, s) for s in range(n_s)]
    pairs += [(s, int(roll_ref[s])) for s in range(n_s) if roll_ref[s] >= 0]
    pos, col_ptr, col_idx, fill = block_pattern(pairs, nb, order)
    return {"jorder": jorder, "root": root, "pj": pj, "path_seg": path_seg,
            "path_len": path_len, "pos": pos, "col_ptr": col_ptr, "col_idx": col_idx,
            "fill": fill, "depth": depth}


def block_pattern(pairs: list[tuple[int, int]], nb: int, order: list[int]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The lower-triangle pattern of a symmetric block matrix with non-zero blocks ``pairs``,
    in elimination ``order`` (block b is eliminated at place pos[b]), after the fill of that
    order: pos (nb,), col_ptr (nb + 1,), col_idx, and the number of non-zero blocks."""
    pos = np.empty(nb, dtype=np.int64)
    pos[np.asarray(order)] = np.arange(nb)
    pat = np.eye(nb, dtype=bool)
    for a, b in pairs:
        pat[pos[a], pos[b]] = pat[pos[b], pos[a]] = True
    for p in range(nb):  # symbolic elimination
        rows = np.flatnonzero(pat[p + 1:, p]) + p + 1
        pat[np.ix_(rows, rows)] = True
    col_ptr = np.zeros(nb + 1, dtype=np.int64)
    idx: list[int] = []
    for p in range(nb):
        rows = np.flatnonzero(pat[p + 1:, p]) + p + 1
        idx.extend(rows.tolist())
        col_ptr[p + 1] = len(idx)
    return pos, col_ptr, np.array(idx, dtype=np.int64), int(pat.sum())


def joint_layout(parent: np.ndarray, child: np.ndarray, depth: np.ndarray) -> dict:
    """Block pattern of stage 2's Schur complement A W⁻¹ Aᵀ: one block per joint (joints that
    share a segment are coupled), then L and H (coupled to all); joints eliminated from the
    leaves, L and H last."""
    n_j = len(parent)
    segs = [{int(parent[j]), int(child[j])} for j in range(n_j)]
    pairs = [(a, b) for a in range(n_j) for b in range(a) if segs[a] & segs[b]]
    pairs += [(n_j + e, x) for e in (0, 1) for x in range(n_j + 2)]
    order = sorted(range(n_j), key=lambda j: (-depth[int(child[j])], j)) + [n_j, n_j + 1]
    pos, col_ptr, col_idx, fill = block_pattern(pairs, n_j + 2, order)
    return {"pos": pos, "col_ptr": col_ptr, "col_idx": col_idx, "fill": fill}


def warm_up() -> None:
    """Compile (or load from the cache) the kernels on a two-segment problem."""
    parent = np.array([0])
    child = np.array([1])
    roll_ref = np.array([-1, -1])
    lay = tree_layout(parent, child, 2, roll_ref)
    body = np.array([[[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]]] * 2)
    q0 = np.zeros((1, 2, 4))
    q0[..., 3] = 1.0
    meas = body[None] + np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -0.3]])[None, :, None]
    wgt = np.ones((1, 2, 3))
    lpar = np.array([[0.0, 0.0, -0.15]])
    lchd = np.array([[0.0, 0.0, 0.15]])
    mu = np.array([0.5, 0.5])
    amat = np.array([[0.0], [1.0]])
    segment_wahba(body, meas, wgt, 1e-6)
    scalar_smoothers(np.ones((3, 2)), np.ones(2), np.zeros((3, 2, 3)))
    inverse_block_traces(np.eye(6)[None])
    jac = np.zeros((1, 2, 3, 3))
    _, *factor = penta_factor(np.eye(6)[None].repeat(3, 0), jac, jac, jac, np.ones(2),
                              np.zeros(2, np.bool_), 1e-6, np.empty((3, 2, 6, 6), np.float32))
    penta_solve(*factor, np.ones((3, 6)))  # the smoother's float32 storage (float64: tests only)
    left_rotate(q0, np.zeros((1, 2, 3)))
    for with_jac in (True, False):
        roughness(np.repeat(q0, 3, axis=0), np.ones(2), with_jac)
    normal_equations(q0, meas, wgt, body, np.array([3, 3]), np.zeros((1, 3)), True, amat, parent,
                     child, lpar, lchd, lay["jorder"], lay["root"], lay["pj"], lay["path_seg"],
                     lay["path_len"], mu, roll_ref, np.zeros((1, 2), bool), np.zeros((1, 2, 3)),
                     np.zeros((1, 2)), lay["pos"], np.zeros(1, np.int64), 4,
                     np.empty((1, 1, 6)), np.zeros(1, np.int64))
    determination(np.broadcast_to(np.eye(3), (1, 2, 3, 3)).copy(), np.zeros((1, 2, 3)), body,
                  wgt, np.ones((2, 2), np.bool_), np.array([-1, 0]), parent, lpar)
    jl = joint_layout(parent, child, lay["depth"])
    rot = np.broadcast_to(np.eye(3), (1, 2, 3, 3)).copy()
    for kinetic in (False, True):
        stage2_exact(rot, np.zeros((1, 2, 3)), np.zeros((1, 2, 3)), np.zeros((1, 2, 3)),
                     np.ones(1, dtype=np.bool_), np.ones(1, dtype=np.bool_), np.zeros((1, 3)),
                     np.zeros((1, 3)), mu,
                     np.broadcast_to(np.eye(3), (2, 3, 3)).copy(), parent, child, lpar, lchd,
                     kinetic, jl["pos"], jl["col_ptr"], jl["col_idx"])
    q_method(np.eye(3)[None])
    for free_t in (True, False):
        normal_equations(q0, meas, wgt, body, np.array([3, 3]), np.zeros((1, 3)), free_t, amat,
                         parent, child, lpar, lchd, lay["jorder"], lay["root"], lay["pj"],
                         lay["path_seg"], lay["path_len"], mu, roll_ref, np.zeros((1, 2), bool),
                         np.zeros((1, 2, 3)), np.zeros((1, 2)), lay["pos"],
                         np.zeros(1, np.int64), 2, np.empty((1, 6, 6)), np.zeros(1, np.int64))
        gauss_newton(q0, meas, wgt, body, np.array([3, 3]), np.zeros((1, 3)), free_t, amat,
                     parent, child, lpar, lchd, lay["jorder"], lay["root"], lay["pj"],
                     lay["path_seg"], lay["path_len"], mu, roll_ref, np.zeros((1, 2), bool),
                     np.zeros((1, 2, 3)), np.zeros((1, 2)), lay["pos"], lay["col_ptr"],
                     lay["col_idx"], 5, 1e-7, True, 1e-9, np.zeros((1, 2), np.bool_),
                     np.zeros(1, np.int64))


# ------------------------------------------------------------------------------------------------
# the independent fit: one Wahba problem per segment and frame (q-method by Jacobi rotations)


@njit(cache=True)
def _jacobi_eigen(a, v):
    """Eigen-decomposition of the symmetric matrix a (n, n) in place by cyclic Jacobi rotations:
    on return its diagonal holds the eigenvalues and the columns of v the eigenvectors."""
    n = a.shape[0]
    for i in range(n):
        for j in range(n):
            v[i, j] = 1.0 if i == j else 0.0
    for _sweep in range(60):
        off = 0.0
        tot = 0.0
        for i in range(n):
            tot += a[i, i] * a[i, i]
            for j in range(i + 1, n):
                off += a[i, j] * a[i, j]
        if off == 0.0 or off <= 1e-34 * (tot + 2.0 * off):
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = a[p, q]
                if apq == 0.0:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / np.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):
                    akp, akq = a[k, p], a[k, q]
                    a[k, p] = c * akp - s * akq
                    a[k, q] = s * akp + c * akq
                for k in range(n):
                    apk, aqk = a[p, k], a[q, k]
                    a[p, k] = c * apk - s * aqk
                    a[q, k] = s * apk + c * aqk
                a[p, q] = 0.0
                a[q, p] = 0.0
                for k in range(n):
                    vkp, vkq = v[k, p], v[k, q]
                    v[k, p] = c * vkp - s * vkq
                    v[k, q] = s * vkp + c * vkq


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
    _jacobi_eigen(kbuf, vbuf)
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
def q_method(bmat):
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
def segment_wahba(body, meas, wgt, tol):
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
            _jacobi_eigen(mm, vm)
            e0, e1, e2 = abs(mm[0, 0]), abs(mm[1, 1]), abs(mm[2, 2])
            hi = max(e0, max(e1, e2))
            lo = min(e0, min(e1, e2))
            mid = e0 + e1 + e2 - hi - lo
            degen[f, s] = (not (mid > tol * max(hi, 1e-300))) or nv < 2
            n_valid[f, s] = nv
            _q_method_one(bmat[f, s], kbuf, vbuf, q[f, s])
    return abar, bbar, bmat, degen, n_valid, scale, q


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
def _skew_set(v, out, scale):
    out[0, 0] = 0.0
    out[1, 1] = 0.0
    out[2, 2] = 0.0
    out[0, 1] = -scale * v[2]
    out[0, 2] = scale * v[1]
    out[1, 0] = scale * v[2]
    out[1, 2] = -scale * v[0]
    out[2, 0] = -scale * v[1]
    out[2, 1] = scale * v[0]


@njit(cache=True)
def stage2_exact(R, r, w0, v0, use, use_h, lref, href, masses, inertia, parent, child, lpar,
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
                _inv3(jw[s], wom[s])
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
            _skew_set(rho, rx[s], masses[s])
        for j in range(n_j):
            p, c = parent[j], child[j]
            for a in range(3):
                lv[a] = R[f, p, a, 0] * lpar[j, 0] + R[f, p, a, 1] * lpar[j, 1] + R[
                    f, p, a, 2] * lpar[j, 2]
            _skew_set(lv, xs[j, 0], -1.0)
            for a in range(3):
                lv[a] = R[f, c, a, 0] * lchd[j, 0] + R[f, c, a, 1] * lchd[j, 1] + R[
                    f, c, a, 2] * lchd[j, 2]
            _skew_set(lv, xs[j, 1], 1.0)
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
                        _add_sym_block(hmat, p1, p2, blk)
                if on:
                    # with L: ε m_s W⁻¹_v ; with H: A_j,ω W⁻¹_ω J_wᵀ + ε W⁻¹_v (m[ρ]×)ᵀ
                    pl, ph = pos[bl], pos[bh]
                    blk = tmp2
                    for a in range(3):
                        for b in range(3):
                            blk[a, b] = eps * masses[s] * wv[s, a, b]
                    _add_sym_block(hmat, pj_, pl, blk)
                    if onh:
                        blk[:] = 0.0
                        _mat3_mul_bt_add(tmp, jw[s], blk, 1.0)
                        _mat3_mul_bt_add(wv[s], rx[s], blk, eps)
                        _add_sym_block(hmat, pj_, ph, blk)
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
                    _add_sym_block(hmat, pl, ph, tmp2)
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
        _ldl(hmat, col_ptr, col_idx, lmat, dinv)
        _ldl_solve(col_ptr, col_idx, lmat, dinv, rhs, lam)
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


# ------------------------------------------------------------------------------------------------
# determination: λ_min of each segment's block of the stage-1 normal equations


@njit(cache=True)
def determination(R, r, body, wgt, member, pivot_joint, parent, lpar):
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
            _jacobi_eigen(h, v)
            lo = min(h[0, 0], min(h[1, 1], h[2, 2]))
            out[f, k] = lo if (np.isfinite(lo) and lo > 0.0) else 0.0
    return out


# ------------------------------------------------------------------------------------------------
# the smoother's blocks (fit.smooth): each frame's reduced normal equations, and the banded matrix


@njit(cache=True)
def normal_equations(q, meas, wgt, body, nmk, ref, free_t, amat, parent, child, lpar, lchd,
                     jorder, root, pj, path_seg, path_len, mu, roll_ref, roll_rows, roll_w,
                     prior_w, pos, rows, with_eq, hred, hrow):
    """Per frame ``rows[i]`` at orientations q[i]: the marker (and roll-prior) cost and the
    CMs (F, S, 3), and stage 1's Gauss-Newton gradient (``with_eq`` ≥ 1) and matrix
    (``with_eq`` = 2; the Hessian, with Newton's second-order terms in every segment, for
    ``with_eq`` = 3), reduced to the 3S orientation increments, in segment order (n = 3S): under
    the CM reference through the constraint's null space Z = [I; −M], with the root free by
    eliminating its translation. The matrix of frame i goes to hred[hrow[i]]; the caller
    allocates hred once, for every frame of the trial. ``with_eq`` = 4: the gradient and only
    the diagonal of Gauss-Newton's reduced matrix, to hred[hrow[i], 0] (hred (·, 1, n)); it
    skips the blocks between segments, which is most of the matrix's assembly."""
    n_f, n_s = q.shape[0], q.shape[1]
    n_j = parent.shape[0]
    k_max = body.shape[1]
    n = 3 * n_s
    cost = np.zeros(n_f)
    gred = np.zeros((n_f if with_eq >= 1 else 0, n))
    r_out = np.empty((n_f, n_s, 3))
    (R, lp, lc, r, c, res, h, g, sr, crt, vv, mvec, rho, ey, cmat, cxr, cvec, evec, cs, blk,
     js) = _evaluation_buffers(n_s, n_j, k_max, path_seg.shape[1])
    mt = np.zeros((n_s, 3, 3))  # Z's lower blocks: −M_s for the CM reference, −H_tt⁻¹ H_ts free
    htt_inv = np.zeros((3, 3))
    wq = np.zeros((n_s, 3, 3))
    it_eq = 3 if with_eq == 3 else 1  # _assemble adds the Newton terms from iteration 3
    grad_only = with_eq < 2
    pt_blocks = free_t or not grad_only  # a gradient under P = 0 needs no block of h
    for i in range(n_f):
        f = rows[i]
        cost[i] = _evaluate(q[i], meas[f], wgt[f], body, nmk, ref[f], free_t, parent, child, lpar,
                            lchd, jorder, root, mu, roll_ref, roll_rows[f], roll_w[f], prior_w[f],
                            R, lp, lc, r, c, res)
        for s in range(n_s):
            for a in range(3):
                r_out[i, s, a] = r[s, a]
        if with_eq == 0:
            continue
        _assemble(f, it_eq, with_eq == 3, wgt, nmk, c, res, R, lp, lc, amat, parent, child, pj,
                  path_seg, path_len, pos, roll_ref, roll_rows, roll_w, prior_w, h, g, sr, crt,
                  cmat, cxr, cvec, evec, cs, vv, blk, rho, ey, js, grad_only, with_eq == 3,
                  with_eq == 4, pt_blocks)
        pt = pos[n_s]
        if free_t:
            if h[pt, pt, 0, 0] + h[pt, pt, 1, 1] + h[pt, pt, 2, 2] > 0.0:
                _inv3(h[pt, pt], htt_inv)
            else:  # no marker in the frame: the translation is not coupled to anything
                htt_inv[:] = 0.0
            for s in range(n_s):
                ps = pos[s]
                for a in range(3):
                    for b in range(3):
                        mt[s, a, b] = -(htt_inv[a, 0] * h[pt, ps, 0, b] + htt_inv[a, 1]
                                        * h[pt, ps, 1, b] + htt_inv[a, 2] * h[pt, ps, 2, b])
        else:
            _constraint_vectors(lp, lc, mu, pj, path_seg, path_len, mvec)
            for s in range(n_s):
                _skew_set(mvec[s], mt[s], -1.0)
        for s in range(n_s):
            ps = pos[s]
            for a in range(3):
                v = g[ps, a]
                for k in range(3):
                    v += mt[s, k, a] * g[pt, k]
                gred[i, 3 * s + a] = v
        if with_eq < 2:
            continue
        hi = hrow[i]
        if with_eq == 4:  # the diagonal of the reduced blocks (s, s) below
            for s in range(n_s):
                ps = pos[s]
                for a in range(3):
                    v = h[ps, ps, a, a]
                    for k in range(3):
                        wk = h[pt, ps, k, a]
                        for m in range(3):
                            wk += h[pt, pt, k, m] * mt[s, m, a]
                        v += h[ps, pt, a, k] * mt[s, k, a] + mt[s, k, a] * wk
                    hred[hi, 0, 3 * s + a] = v
            continue
        # reduced blocks (s, s2): h_ss2 + h_st T_s2 + T_sᵀ (h_ts2 + h_tt T_s2), T = mt
        for s2 in range(n_s):
            p2 = pos[s2]
            for a in range(3):
                for b in range(3):
                    wq[s2, a, b] = h[pt, p2, a, b] + (h[pt, pt, a, 0] * mt[s2, 0, b]
                                                      + h[pt, pt, a, 1] * mt[s2, 1, b]
                                                      + h[pt, pt, a, 2] * mt[s2, 2, b])
        for s in range(n_s):
            ps = pos[s]
            for s2 in range(s, n_s):
                p2 = pos[s2]
                for a in range(3):
                    for b in range(3):
                        v = (h[ps, p2, a, b] + h[ps, pt, a, 0] * mt[s2, 0, b]
                             + h[ps, pt, a, 1] * mt[s2, 1, b] + h[ps, pt, a, 2] * mt[s2, 2, b]
                             + mt[s, 0, a] * wq[s2, 0, b] + mt[s, 1, a] * wq[s2, 1, b]
                             + mt[s, 2, a] * wq[s2, 2, b])
                        hred[hi, 3 * s + a, 3 * s2 + b] = v
                        hred[hi, 3 * s2 + b, 3 * s + a] = v
    return cost, hred, gred, r_out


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
def penta_factor(hred, jm, j0, jp, lam, never, mu_lm, fac):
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
def penta_solve(fac, cpr, b):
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
def left_rotate(q, delta):
    """exp(δ) ⊗ q, normalised with w ≥ 0, for q (F, S, 4) and lab-frame increments δ (F, S, 3)
    (the numpy form: canonical_sign(quat_normalize(quat_mul(rotvec_quat(δ), q))))."""
    out = np.empty_like(q)
    for t in range(q.shape[0]):
        for s in range(q.shape[1]):
            _left_rotate(delta[t, s, 0], delta[t, s, 1], delta[t, s, 2], q[t, s], out[t, s])
    return out


@njit(cache=True)
def roughness(q, lam, with_jac):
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
def scalar_smoothers(h, lam, rhs):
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
def inverse_block_traces(h):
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
def band4_factor(blk):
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
def band4_solve(blk, b):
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


# The entry points run with SIGTERM and SIGINT deferred (mocap_fit.jit.signals_deferred): a Python
# signal handler must not run inside numba's own C code. (No kernel calls another entry point.)
ENTRY_POINTS = ("gauss_newton", "q_method", "segment_wahba", "stage2_exact", "determination",
                "normal_equations", "penta_factor", "penta_solve", "scalar_smoothers",
                "left_rotate", "roughness", "inverse_block_traces", "band4_factor",
                "band4_solve")
for _name in ENTRY_POINTS:
    globals()[_name] = deferring_signals(globals()[_name])
del _name
