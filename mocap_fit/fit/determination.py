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

from mocap_fit.fit.kinematics import predicted_markers
from mocap_fit.fit.problem import Problem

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


def determination(prob: Problem, R: np.ndarray, r: np.ndarray) -> np.ndarray:
    """λ_min of each segment's normal-equation block (F, S), m² (see the module docstring)."""
    x = predicted_markers(prob, R, r)  # (F, S, K, 3)
    w = prob.weight
    n_f, n_s = w.shape[:2]
    parent_joint = {int(c): j for j, c in enumerate(prob.child)}
    pivot_all = r[:, prob.parent] + np.einsum("fjab,jb->fja", R[:, prob.parent], prob.l_parent)
    out = np.zeros((n_f, n_s))
    eye = np.eye(3)
    for k, sub in enumerate(subtrees(prob)):
        xs = x[:, sub].reshape(n_f, -1, 3)
        ws = w[:, sub].reshape(n_f, -1)
        xs = np.where(ws[..., None] > 0, xs, 0.0)
        if k in parent_joint:
            p = pivot_all[:, parent_joint[k]]
        else:
            tot = ws.sum(axis=1)
            p = np.einsum("fm,fma->fa", ws, xs) / np.where(tot > 0, tot, 1.0)[:, None]
        d = np.where(ws[..., None] > 0, xs - p[:, None], 0.0)
        h = (np.einsum("fm,fm->f", ws, np.einsum("fma,fma->fm", d, d))[:, None, None] * eye
             - np.einsum("fm,fma,fmb->fab", ws, d, d))
        out[:, k] = np.linalg.eigvalsh(h)[:, 0]
    return np.where(np.isfinite(out), np.maximum(out, 0.0), 0.0)
