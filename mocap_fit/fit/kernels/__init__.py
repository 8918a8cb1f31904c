"""Compiled kernels (numba) of the fitting core, one frame at a time: one module per numpy module
it mirrors, each numpy function staying the reference (``mocap_fit.jit`` chooses; the tests hold
the two equal).

- :mod:`.exact1`: :func:`gauss_newton` (exact stage 1) and :func:`normal_equations` (the
  smoother's marker blocks), mirroring :mod:`mocap_fit.fit.exact1`;
- :mod:`.independent`: :func:`segment_wahba`, :func:`q_method` (:mod:`mocap_fit.fit.independent`);
- :mod:`.stage2`: :func:`stage2_exact` (:mod:`mocap_fit.fit.stage2`);
- :mod:`.determination`: :func:`determination` (:mod:`mocap_fit.fit.determination`);
- :mod:`.smooth`: the smoother's kernels (:mod:`mocap_fit.fit.smooth`);
- :mod:`.linalg`: the small dense kernels they share.

numba keys each kernel's on-disk cache on its own file only: a change in :mod:`.linalg` would
leave its callers' cache stale. :func:`mocap_fit.jit.kernels_digest` digests every module here,
and :func:`mocap_fit.jit.clear_stale_cache` removes the package's cache where the digest
changed, before this package is imported.
"""

from __future__ import annotations

import numpy as np

from mocap_fit.fit.kernels.determination import determination
from mocap_fit.fit.kernels.exact1 import gauss_newton, normal_equations
from mocap_fit.fit.kernels.independent import q_method, segment_wahba
from mocap_fit.fit.kernels.smooth import (
    band4_factor,
    band4_solve,
    inverse_block_traces,
    left_rotate,
    penta_factor,
    penta_solve,
    roughness,
    scalar_smoothers,
)
from mocap_fit.fit.kernels.stage2 import stage2_exact
from mocap_fit.fit.tree import ChainArrays, MarkerData, joint_layout, tree_layout

__all__ = ["band4_factor", "band4_solve", "determination", "gauss_newton",
           "inverse_block_traces", "left_rotate", "normal_equations", "penta_factor",
           "penta_solve", "q_method", "roughness", "scalar_smoothers", "segment_wahba",
           "stage2_exact", "warm_up"]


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
    data = MarkerData(meas, wgt, body, np.array([3, 3]), np.zeros((1, 3)))
    tree = ChainArrays(parent, child, lpar, lchd, lay["jorder"], lay["root"], lay["pj"],
                       lay["path_seg"], lay["path_len"], mu, roll_ref, np.zeros((1, 2), bool),
                       np.zeros((1, 2, 3)), np.zeros((1, 2)), lay["pos"])
    normal_equations(q0, data, True, amat, tree, np.zeros(1, np.int64), 4, np.empty((1, 1, 6)),
                     np.zeros(1, np.int64))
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
        normal_equations(q0, data, free_t, amat, tree, np.zeros(1, np.int64), 2,
                         np.empty((1, 6, 6)), np.zeros(1, np.int64))
        gauss_newton(q0, data, free_t, amat, tree, lay["col_ptr"], lay["col_idx"], 5, 1e-7, True,
                     1e-9, np.zeros((1, 2), np.bool_), np.zeros(1, np.int64))


