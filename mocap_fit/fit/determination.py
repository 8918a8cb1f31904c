"""How well each segment's orientation is determined, per frame (issue 11, "determination").

For segment k, the information its orientation receives from the markers, others held fixed, is
the 3 × 3 diagonal block of the stage-1 normal equations (Gauss-Newton, lab-frame increments):

    H_kk = Σ_m X_m ([d_m]×)ᵀ [d_m]× = Σ_m X_m (|d_m|² I − d_m d_mᵀ),   d_m = x_m − p_k

over the valid markers m of k and of every segment distal to it (rotating k about its proximal
joint p_k carries them along; for the root, p_k is the markers' weighted centroid, the root's
translation being free). Its smallest eigenvalue λ_min (m², in units of marker weight) is the
stiffness of the worst-determined rotation: a single marker at distance d from the axis gives
d². Below ``WEAK_M2`` ((1 cm)², one marker 1 cm off the axis) the orientation is weakly
determined: a millimetre of marker error turns it by about 6°. A segment whose roll comes from its
``roll_reference`` (the stage-1 roll prior, e.g. a Plug-in Gait hand or foot) counts as determined
by that rule, as in Plug-in Gait, and is flagged.
"""

from __future__ import annotations

import numpy as np

from mocap_fit import jit
from mocap_fit.fit.kinematics import predicted_markers
from mocap_fit.fit.problem import Problem
from mocap_fit.fit.tree import tree_layout

WEAK_M2 = 1e-4


def subtrees(prob: Problem) -> list[np.ndarray]:
    """Per segment, the indices of itself and every segment distal to it."""
    children: dict[int, list[int]] = {}
    for p, c in zip(prob.parent, prob.child, strict=True):
        children.setdefault(int(p), []).append(int(c))
    out = []
    for k in range(prob.n_segments):
        stack, seen = [k], []
        while stack:
            s = stack.pop()
            seen.append(s)
            stack.extend(children.get(s, []))
        out.append(np.array(sorted(seen)))
    return out


def determination(prob: Problem, R: np.ndarray, r: np.ndarray, backend: str | None = None
                  ) -> np.ndarray:
    """λ_min of each segment's normal-equation block (F, S), m² (see the module docstring).

    ``backend``: the compiled kernel (:func:`mocap_fit.fit.kernels.determination`, one frame at
    a time) or this numpy reference; None: :func:`mocap_fit.jit.backend`.

    Computed from each segment's weighted marker moments (W, Σ w x, Σ w x xᵀ, taken about the
    root's CM so that no large coordinates cancel), summed over its subtree:
    H = (Σ w |x − p|²) I − Σ w (x − p)(x − p)ᵀ expanded about the pivot p."""
    member = np.zeros((prob.n_segments, prob.n_segments), dtype=bool)  # k's subtree holds s
    for k, sub in enumerate(subtrees(prob)):
        member[k, sub] = True
    if jit.backend(backend) == "numba":
        kernels = jit.kernels()
        pivot = tree_layout(prob.parent, prob.child, prob.n_segments,
                                    prob.roll_ref)["pj"]  # each segment's proximal joint
        ca = np.ascontiguousarray
        return kernels.determination(ca(R, dtype=float), ca(r, dtype=float),
                                     ca(prob.body, dtype=float), ca(prob.weight, dtype=float),
                                     member, pivot, prob.parent.astype(np.int64),
                                     ca(prob.l_parent, dtype=float))
    w = np.where(prob.weight > 0, prob.weight, 0.0)
    n_f, n_s = w.shape[:2]
    root = int(np.setdiff1d(np.arange(n_s), prob.child)[0])
    origin = r[:, root][:, None]
    x = predicted_markers(prob, R, r) - origin[:, :, None]  # (F, S, K, 3)
    x = np.where(w[..., None] > 0, x, 0.0)
    m0 = w.sum(axis=-1)  # (F, S)
    xw = x * w[..., None]
    m1 = xw.sum(axis=2)
    m2 = np.matmul(np.swapaxes(xw, -1, -2), x)
    member = member.astype(float)
    s0 = m0 @ member.T  # subtree sums (F, S)
    s1 = np.einsum("ks,fsa->fka", member, m1)
    s2 = np.einsum("ks,fsab->fkab", member, m2)
    parent_joint = {int(c): j for j, c in enumerate(prob.child)}
    pivot_all = (r[:, prob.parent] + np.einsum("fjab,jb->fja", R[:, prob.parent], prob.l_parent)
                 - origin)
    p = np.empty((n_f, n_s, 3))
    for k in range(n_s):
        if k in parent_joint:
            p[:, k] = pivot_all[:, parent_joint[k]]
        else:
            p[:, k] = s1[:, k] / np.where(s0[:, k] > 0, s0[:, k], 1.0)[:, None]
    # Σ w (x − p)(x − p)ᵀ = S2 − S1 pᵀ − p S1ᵀ + S0 p pᵀ
    sp = s1[..., :, None] * p[..., None, :]
    c = s2 - sp - np.swapaxes(sp, -1, -2) + s0[..., None, None] * p[..., :, None] * p[..., None, :]
    h = np.trace(c, axis1=-2, axis2=-1)[..., None, None] * np.eye(3) - c
    out = np.linalg.eigvalsh(h)[..., 0]
    return np.where(np.isfinite(out), np.maximum(out, 0.0), 0.0)
