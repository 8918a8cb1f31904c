"""Physical quantities of a multibody state (method.md section 1), batched over frames.

Shapes: R (F, S, 3, 3) body->lab, r and v (F, S, 3) CM positions and velocities, w (F, S, 3)
angular velocities in the lab frame. Joint quantities are (F, J, 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocap_fit.fit.memory import chunk_length
from mocap_fit.fit.problem import Problem
from mocap_fit.geometry.quaternion import quat_to_matrix


@dataclass
class State:
    """A multibody state over the trial: q (F, S, 4) scalar-last body->lab, r, w, v (F, S, 3)
    CM positions (m), angular velocities (rad/s, lab frame), CM velocities (m/s); NaN where
    undetermined."""

    q: np.ndarray
    r: np.ndarray
    w: np.ndarray
    v: np.ndarray

    @property
    def R(self) -> np.ndarray:
        return quat_to_matrix(self.q)  # NaN where undetermined


def joint_positions(prob: Problem, R: np.ndarray, r: np.ndarray):
    """Joint centre seen from the parent (r_ci + R_i L_ij) and from the child (F, J, 3) each."""
    from_parent = r[:, prob.parent] + np.einsum("fjab,jb->fja", R[:, prob.parent], prob.l_parent)
    from_child = r[:, prob.child] + np.einsum("fjab,jb->fja", R[:, prob.child], prob.l_child)
    return from_parent, from_child


def joint_gaps(prob: Problem, R: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Δr_ij = (r_ci + R_i L_ij) − (r_cj + R_j L_ji), (F, J, 3)."""
    a, b = joint_positions(prob, R, r)
    return a - b


def gap_velocities(prob: Problem, R, w, v) -> np.ndarray:
    """Δv_ij = (v_ci + ω_i × R_i L_ij) − (v_cj + ω_j × R_j L_ji), (F, J, 3)."""
    lp = np.einsum("fjab,jb->fja", R[:, prob.parent], prob.l_parent)
    lc = np.einsum("fjab,jb->fja", R[:, prob.child], prob.l_child)
    return (v[:, prob.parent] + np.cross(w[:, prob.parent], lp)
            - v[:, prob.child] - np.cross(w[:, prob.child], lc))


def com(prob: Problem, r: np.ndarray) -> np.ndarray:
    """Whole-body CM (F, 3)."""
    return np.einsum("s,fsi->fi", prob.masses, r) / prob.total_mass


def linear_momentum(prob: Problem, v: np.ndarray) -> np.ndarray:
    """Σ m_i v_ci (F, 3), kg m/s."""
    return np.einsum("s,fsi->fi", prob.masses, v)


def world_inertia(prob: Problem, R: np.ndarray) -> np.ndarray:
    """R_i J_i R_iᵀ (F, S, 3, 3). With every J_i diagonal (principal axes, as de Leva's), R_i J_i
    is R_i's columns scaled: the same numbers as the matrix product, for one product less."""
    J = prob.inertia
    diag = np.diagonal(J, axis1=-2, axis2=-1)  # (S, 3)
    if np.array_equal(J, diag[..., :, None] * np.eye(3)):
        return np.matmul(R * diag[:, None, :], np.swapaxes(R, -1, -2))
    return np.matmul(np.matmul(R, J), np.swapaxes(R, -1, -2))


def angular_momentum(prob: Problem, R, r, w, v) -> np.ndarray:
    """H about the whole-body CM: Σ (m_i ρ_i × ρ̇_i + R_i J_i R_iᵀ ω_i), (F, 3), kg m²/s; a long
    trial in chunks of frames (mocap_fit.fit.memory)."""
    n_f, n_s = R.shape[:2]
    step = chunk_length(n_s * 9 * 8 * 4, minimum=256)  # R J Rᵀ and its temporaries, per frame
    if n_f <= step:
        return _angular_momentum(prob, R, r, w, v)
    return np.concatenate([_angular_momentum(prob, R[a:a + step], r[a:a + step], w[a:a + step],
                                             v[a:a + step]) for a in range(0, n_f, step)])


def _angular_momentum(prob: Problem, R, r, w, v) -> np.ndarray:
    rc = com(prob, r)
    vc = np.einsum("s,fsi->fi", prob.masses, v) / prob.total_mass
    rho = r - rc[:, None]
    rhod = v - vc[:, None]
    orbital = np.einsum("s,fsi->fi", prob.masses, np.cross(rho, rhod))
    spin = np.einsum("fsab,fsb->fa", world_inertia(prob, R), w)
    return orbital + spin


def predicted_markers(prob: Problem, R: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Marker positions the model predicts, (F, S, K, 3) like ``prob.meas``."""
    return r[:, :, None] + np.matmul(prob.body[None], np.swapaxes(R, -1, -2))


def marker_residuals(prob: Problem, R, r) -> np.ndarray:
    """|predicted − measured| per marker (F, S, K), NaN where not measured."""
    d = np.linalg.norm(predicted_markers(prob, R, r) - prob.meas, axis=-1)
    return np.where(prob.weight > 0, d, np.nan)
