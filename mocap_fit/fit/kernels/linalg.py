"""Small dense kernels that the compiled kernels share: 3-vectors and 3x3 matrices, the block
LDLᵀ on a fixed (fill-free) block pattern, and a symmetric eigensolver by Jacobi rotations.

Conventions are those of the fit (quaternions scalar-last, R body -> lab).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# ------------------------------------------------------------------------------------------------
# small dense helpers (3-vectors and 3x3 matrices)



# fastmath flags that let LLVM vectorise reductions (sums reassociated), without assuming that
# no NaN or infinity occurs
REASSOCIATE = {"reassoc", "contract"}


@njit(cache=True, inline="always")
def rotate_left_one(d0, d1, d2, q, out):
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
def quat_to_mat(q, out):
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
def inv3(a, out):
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
def add_sym_block(h, p1, p2, blk):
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
def ldl(a, col_ptr, col_idx, lmat, dinv):
    """Factor the symmetric block matrix a (nb, nb, 3, 3), lower triangle in the pattern, in
    place order 0..nb-1: a = L D Lᵀ. col_idx[col_ptr[p]:col_ptr[p+1]] are the rows i > p of
    column p's non-zero blocks (the pattern after fill, ascending)."""
    nb = a.shape[0]
    for p in range(nb):
        inv3(a[p, p], dinv[p])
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
def ldl_solve(col_ptr, col_idx, lmat, dinv, b, x):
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



@njit(cache=True)
def skew_set(v, out, scale):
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
def jacobi_eigen(a, v):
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
