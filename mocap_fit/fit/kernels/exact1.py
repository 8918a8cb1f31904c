"""Compiled kernels of exact stage 1 (:mod:`mocap_fit.fit.exact1`) and of the smoother's marker
pass.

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
- :func:`normal_equations` is :func:`mocap_fit.fit.exact1.normal_equations`: each frame's reduced
  normal equations, the smoother's marker blocks (:mod:`mocap_fit.fit.smooth`).

Conventions are those of the fit (frames first; quaternions scalar-last; R body -> lab;
lab-frame increments R <- exp([δ]×) R). The entry points run with SIGTERM and SIGINT
deferred (:mod:`mocap_fit.signals`): a Python signal handler must not run inside numba's own C
code; no kernel calls an entry point.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mocap_fit.fit.kernels.linalg import (
    add_sym_block,
    inv3,
    ldl,
    ldl_solve,
    quat_to_mat,
    rotate_left_one,
    skew_set,
)
from mocap_fit.signals import deferring_signals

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
        quat_to_mat(q[s], R[s])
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
                add_sym_block(h, p1, pt, blk)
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
                add_sym_block(h, p1, p2, blk)  # block (s1, s2) and its transpose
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
def _gauss_newton(q0, data, free_t, amat, tree, col_ptr, col_idx, max_iter, tol, newton, damping,
                  frozen, rows):
    """Exact stage 1 on frames (F, ...): q (F, S, 4), iterations per frame (F,), final cost
    (F,) and the CMs (F, S, 3) of the final orientations under the constraints.

    ``amat`` (S, J) weights the joints' second-order terms (the reference's ``amat``: the path
    matrix with the root free, Ã = A − 1 μᵀA under the CM reference); ``pos`` (S + 1,) is each
    block's place in the elimination order (segments leaves first, then t); ``frozen`` (F, S)
    marks segments whose increment is held at zero (exact1.frozen_segments). The data arrays
    (meas, wgt, ref, roll_rows, roll_w, prior_w, frozen) are the whole trial's, read at the frames
    ``rows`` (one per starting value in q0), so that no copy of them is made."""
    meas, wgt, body, nmk, ref = data  # fit.tree.MarkerData
    (parent, child, lpar, lchd, jorder, root, pj, path_seg, path_len, mu, roll_ref, roll_rows,
     roll_w, prior_w, pos) = tree  # fit.tree.ChainArrays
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
            ldl(h, col_ptr, col_idx, lmat, dinv)
            for p in range(nb):
                for a in range(3):
                    b[p, a] = -g[p, a]
            ldl_solve(col_ptr, col_idx, lmat, dinv, b, x)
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
                    ldl_solve(col_ptr, col_idx, lmat, dinv, b, xc[col])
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
                inv3(schur, sinv)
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
                rotate_left_one(d0, d1, d2, q[s], qn[s])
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
# the smoother's blocks (fit.smooth): each frame's reduced normal equations, and the banded matrix


@njit(cache=True)
def _normal_equations(q, data, free_t, amat, tree, rows, with_eq, hred, hrow):
    """Per frame ``rows[i]`` at orientations q[i]: the marker (and roll-prior) cost and the
    CMs (F, S, 3), and stage 1's Gauss-Newton gradient (``with_eq`` ≥ 1) and matrix
    (``with_eq`` = 2; the Hessian, with Newton's second-order terms in every segment, for
    ``with_eq`` = 3), reduced to the 3S orientation increments, in segment order (n = 3S): under
    the CM reference through the constraint's null space Z = [I; −M], with the root free by
    eliminating its translation. The matrix of frame i goes to hred[hrow[i]]; the caller
    allocates hred once, for every frame of the trial. ``with_eq`` = 4: the gradient and only
    the diagonal of Gauss-Newton's reduced matrix, to hred[hrow[i], 0] (hred (·, 1, n)); it
    skips the blocks between segments, which is most of the matrix's assembly."""
    meas, wgt, body, nmk, ref = data  # fit.tree.MarkerData
    (parent, child, lpar, lchd, jorder, root, pj, path_seg, path_len, mu, roll_ref, roll_rows,
     roll_w, prior_w, pos) = tree  # fit.tree.ChainArrays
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
                inv3(h[pt, pt], htt_inv)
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
                skew_set(mvec[s], mt[s], -1.0)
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


# the entry points, with SIGTERM and SIGINT deferred (mocap_fit.signals)
gauss_newton = deferring_signals(_gauss_newton)
normal_equations = deferring_signals(_normal_equations)
