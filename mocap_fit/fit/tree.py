"""The tree set-up of the fit's kernels, in numpy: the joints' order, each segment's path to the
root, and the fill-free block patterns of stage 1's normal matrix and of stage 2's Schur
complement, computed once per tree. Used by the compiled kernels (:mod:`mocap_fit.fit.kernels`)
and their numpy references alike; it imports no numba.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np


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




class MarkerData(NamedTuple):
    """The data the compiled stage-1 kernels read (``mocap_fit.fit.exact1.kernel_arrays``), the
    whole trial's: markers meas (F, S, K, 3) and their weights wgt (F, S, K), the markers' body
    coordinates body (S, K, 3), the markers per segment nmk (S,), the CM reference ref (F, 3)."""

    meas: np.ndarray
    wgt: np.ndarray
    body: np.ndarray
    nmk: np.ndarray
    ref: np.ndarray


class ChainArrays(NamedTuple):
    """The chain and the roll prior, as the compiled stage-1 kernels read them: the joints'
    parent and child segments and lever arms, their order, the root, each segment's parent
    joint and path to the root (:func:`tree_layout`), the mass fractions, the roll prior's
    reference segments, rows and vectors and weights, and the block positions."""

    parent: np.ndarray
    child: np.ndarray
    lpar: np.ndarray
    lchd: np.ndarray
    jorder: np.ndarray
    root: int
    pj: np.ndarray
    path_seg: np.ndarray
    path_len: np.ndarray
    mu: np.ndarray
    roll_ref: np.ndarray
    roll_rows: np.ndarray
    roll_w: np.ndarray
    prior_w: np.ndarray
    pos: np.ndarray
