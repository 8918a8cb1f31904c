"""Stage 1, the paper's Algo_p: coupled Wahba orientations and CM positions (method.md section 3).

One self iteration is an orientation sweep (3a) followed by the CM-position solve (3b):

- 3a. Every segment's Wahba problem with its neighbours held fixed: its markers (a_s, b_s − r_ck,
  weight X_s) and one vector pair per joint (L_ku, d_ku = r_cu + R_u L_uk − r_ck, weight W1),
  solved by the q-method. The tree is two-coloured by depth parity, so all segments of one colour
  are solved at once (their neighbours all have the other colour): a Gauss-Seidel sweep in two
  batched half-sweeps. The solver is QUEST's iteration warm-started from the previous sweep
  (:func:`mocap_fit.geometry.quaternion.quest_step`), whose fixed point is the exact q-method
  solution.
- 3b. min Σ u_i |r_ci − r̃_ci|² + W2 |P|² + W3 Σ |Δr_ij|², linear least squares; per coordinate
  its augmented (KKT-like) system [[diag(u), Cᵀ], [C, −diag(1/W)]] [x; λ] = [u r̃; d] is the same
  for all frames with the same pattern of data, so it is factorised once per pattern. For W → ∞
  it becomes the exactly constrained problem, so huge weights are numerically safe here.

Self iterations repeat until the orientations and CMs stop changing (frames that have converged
leave the active set), at most ``n_self`` times; then the weights rise (weighting iterations).

Weight schedule (the paper's symbols are lost in the extraction; method.md 3c): we read
W_m(κ) = ρ^(−γ_m κ), ρ = 0.01, κ = 1..10, with γ = (5, 2, 2) for the three-link example, so every
weighting iteration multiplies W_m by 100^γ_m. This reading reproduces the paper's rounding-level
gaps and |P| (< 1e-13 m, < 1e-15 m): from κ = 1 on, W2 and W3 ≥ 1e4 and they reach 1e40, i.e. the
CM step enforces the constraints to rounding. W1 is capped at ``w1_max`` = 1e4 (relative to unit
marker weights in m²): the q-method's eigenvector is accurate to about ε W1 / (its eigenvalue gap),
and the gap of a segment with one joint comes from its markers alone (~0.01-0.1 m²), so beyond
that its rotation about the joint would be lost to rounding (at 1e4 it keeps ~1e-11 rad).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mocap_fit.fit.independent import IndependentFit, independent_fit, reference_prior
from mocap_fit.fit.problem import (
    Problem,
    incidence,
    marker_patterns,
    pattern_mask,
    segment_joint_points,
)
from mocap_fit.geometry.quaternion import degenerate, q_method, quat_to_matrix, quest_step


@dataclass
class Schedule:
    """Weighting schedule of stage 1 (see the module docstring)."""

    rho: float = 0.01
    gamma: tuple[float, float, float] = (5.0, 2.0, 2.0)
    kappas: tuple[int, ...] = tuple(range(1, 11))
    n_self: int = 15
    w1_max: float = 1e4
    tol_q: float = 1e-10
    tol_r: float = 1e-10
    reading: str = "exponential"  # W = rho**(-gamma*kappa); "power": W = (kappa/rho)**gamma

    def weights(self, kappa: int) -> tuple[float, float, float]:
        if self.reading == "power":
            w = [(kappa / self.rho) ** g for g in self.gamma]
        else:
            w = [self.rho ** (-g * kappa) for g in self.gamma]
        return min(w[0], self.w1_max), w[1], w[2]


@dataclass
class Stage1Result:
    q: np.ndarray  # (F, S, 4)
    r: np.ndarray  # (F, S, 3)
    independent: IndependentFit
    iterations: list[int] = field(default_factory=list)  # self iterations per weighting step
    history: list[dict] = field(default_factory=list)  # max gap and |P| after each κ
    undetermined: np.ndarray | None = None  # (F, S) orientation not fixed even with joints
    # as exact1.Exact1Result has them (the two stage-1 results share one interface): the paper's
    # penalty iterations re-seed no frame and take no roll from a roll reference
    reseeded: int = 0
    roll_prior: np.ndarray | None = None


def coupled_degenerate(prob: Problem) -> np.ndarray:
    """(F, S): the segment's markers and joint vectors (unit weights) span < 2 directions.

    Computed once per distinct pattern of valid markers (not per frame)."""
    n_frames, n_s, k = prob.weight.shape
    out = np.zeros((n_frames, n_s), dtype=bool)
    bits = marker_patterns(prob)
    for s in range(n_s):
        joints = segment_joint_points(prob, s)
        pats, inv = np.unique(bits[:, s], return_inverse=True)
        vecs, ws = [], []
        for pat in pats:
            mask = pattern_mask(pat, k).astype(float)
            vecs.append(np.concatenate([prob.body[s], joints]))
            ws.append(np.concatenate([mask, np.ones(len(joints))]))
        deg = degenerate(np.array(vecs), np.array(ws))
        out[:, s] = deg[inv]
    return out


class _CMSolver:
    """Factorised augmented systems of step 3b, one per data pattern (prior mask, P present)."""

    def __init__(self, prob: Problem):
        self.prob = prob
        self.cache: dict = {}
        ip, ic = incidence(prob)
        self.c_joint = ip - ic

    def matrix(self, u: tuple, with_p: bool, w2: float, w3: float) -> np.ndarray:
        key = (u, with_p, w2, w3)
        if key not in self.cache:
            prob = self.prob
            rows = [self.c_joint]
            inv_w = [np.full(len(prob.parent), 0.0 if np.isinf(w3) else 1.0 / w3)]
            if with_p:
                rows.append(prob.masses[None, :])
                inv_w.append(np.array([0.0 if np.isinf(w2) else 1.0 / w2]))
            c = np.vstack(rows)
            n_s = prob.n_segments
            diag_u = np.array(u, dtype=float)
            a = np.zeros((n_s + len(c), n_s + len(c)))
            a[:n_s, :n_s] = np.diag(np.where(diag_u > 0, diag_u, 1e-9))
            a[:n_s, n_s:] = c.T
            a[n_s:, :n_s] = c
            a[n_s:, n_s:] = -np.diag(np.concatenate(inv_w))
            self.cache[key] = np.linalg.inv(a)
            if len(self.cache) > 64:
                self.cache.pop(next(iter(self.cache)))
        return self.cache[key]

    def solve(self, R: np.ndarray, r_meas: np.ndarray, ref_com: np.ndarray | None,
              ref_valid: np.ndarray | None, w2: float, w3: float) -> np.ndarray:
        """CM positions (F, S, 3) for orientations R (F, S, 3, 3)."""
        prob = self.prob
        n_f, n_s = r_meas.shape[:2]
        e = (np.einsum("fjab,jb->fja", R[:, prob.parent], prob.l_parent)
             - np.einsum("fjab,jb->fja", R[:, prob.child], prob.l_child))
        u = np.isfinite(r_meas[..., 0])
        prior = np.where(u[..., None], r_meas, 0.0)
        with_p = (np.zeros(n_f, dtype=bool) if ref_valid is None or w2 == 0.0
                  else ref_valid.copy())
        out = np.empty((n_f, n_s, 3))
        keys = np.concatenate([u, with_p[:, None]], axis=1)
        pats, inv = np.unique(keys, axis=0, return_inverse=True)
        inv = inv.ravel()
        for k, pat in enumerate(pats):
            rows = np.flatnonzero(inv == k)
            uk = tuple(pat[:n_s].astype(float))
            wp = bool(pat[n_s])
            ainv = self.matrix(uk, wp, w2, w3)
            rhs = [prior[rows] * np.array(uk)[None, :, None], -e[rows]]
            if wp:
                rhs.append(prob.total_mass * ref_com[rows][:, None, :])
            rhs = np.concatenate(rhs, axis=1)  # (n, S + J (+1), 3)
            sol = np.einsum("ab,nbi->nai", ainv, rhs)
            out[rows] = sol[:, :n_s]
        return out


def algo_p(prob: Problem, ref_com: np.ndarray | None = None, ref_valid: np.ndarray | None = None,
           schedule: Schedule | None = None, init: IndependentFit | None = None,
           progress=None, record: bool = False) -> Stage1Result:
    """Run stage 1 on a problem.

    Parameters
    ----------
    prob : Problem
    ref_com, ref_valid : (F, 3) CM reference r_c*(t) and (F,) where it applies (None: no P term)
    schedule : Schedule (default: the paper's, as read in the module docstring)
    init : the independent fit, if already computed
    progress : callable(kappa, iterations) or None
    record : keep the max joint gap and |P| after each weighting iteration in ``history``
    """
    sch = schedule or Schedule()
    ind = init or independent_fit(prob)
    q = ind.q_init.copy()
    r_meas = ind.r  # the measured CMs r̃ (NaN where undetermined)
    r = ind.r_init.copy()
    w = prob.weight
    bz = np.where(w[..., None] > 0, prob.meas, 0.0)
    p1 = np.einsum("fsk,ski,fskj->fsij", w, prob.body, bz)  # Σ w a bᵀ
    p2 = np.einsum("fsk,ski->fsi", w, prob.body)  # Σ w a
    scale = np.einsum("fsk,ski,ski->fs", w, prob.body, prob.body)
    ip, ic = incidence(prob)
    deg = coupled_degenerate(prob)
    roll_rows = deg & (prob.roll_ref[None, :] >= 0)
    jl_norm = (np.einsum("js,j->s", ip, (prob.l_parent ** 2).sum(1))
               + np.einsum("js,j->s", ic, (prob.l_child ** 2).sum(1)))
    cm = _CMSolver(prob)
    ip_t = [ip[:, c].T.copy() for c in prob.colours]  # (|C|, J) incidence per colour
    ic_t = [ic[:, c].T.copy() for c in prob.colours]
    result = Stage1Result(q=q, r=r, independent=ind)
    n_f = prob.n_frames
    for kappa in sch.kappas:
        w1, w2, w3 = sch.weights(kappa)
        active = np.arange(n_f)
        its = 0
        for _ in range(sch.n_self):
            its += 1
            qa, ra = q[active], r[active]
            q_old, r_old = qa.copy(), ra.copy()
            ra_m = r_meas[active]
            for ci, colour in enumerate(prob.colours):
                Ra = quat_to_matrix(qa)
                jp = ra[:, prob.parent] + np.einsum("fjab,jb->fja", Ra[:, prob.parent],
                                                    prob.l_parent)
                jc = ra[:, prob.child] + np.einsum("fjab,jb->fja", Ra[:, prob.child],
                                                   prob.l_child)
                # pairs for the parent side: (L_pj, joint seen from the child − r_p), and v.v.
                dp = jc - ra[:, prob.parent]
                dc = jp - ra[:, prob.child]
                nf = len(active)
                outer_p = (prob.l_parent[None, :, :, None] * dp[:, :, None, :]).reshape(nf, -1, 9)
                outer_c = (prob.l_child[None, :, :, None] * dc[:, :, None, :]).reshape(nf, -1, 9)
                # scatter joints to segments with one BLAS product over all frames
                bj = (ip_t[ci] @ np.moveaxis(outer_p, 1, 0).reshape(len(prob.parent), -1)
                      + ic_t[ci] @ np.moveaxis(outer_c, 1, 0).reshape(len(prob.parent), -1))
                bj = np.moveaxis(bj.reshape(len(colour), nf, 3, 3), 1, 0)
                bm = (p1[active][:, colour]
                      - p2[active][:, colour][..., :, None] * ra[:, colour][..., None, :])
                bmat = bm + w1 * bj
                rr = roll_rows[active][:, colour]
                if rr.any():
                    refs = prob.roll_ref[colour]
                    tot = scale[active][:, colour] + w1 * jl_norm[colour][None, :]
                    extra = reference_prior(qa[:, np.maximum(refs, 0)], tot)
                    bmat = bmat + np.where(rr[..., None, None], extra, 0.0)
                qa[:, colour] = _solve(bmat, qa[:, colour])
            ra = cm.solve(quat_to_matrix(qa), ra_m, None if ref_com is None else ref_com[active],
                          None if ref_valid is None else ref_valid[active], w2, w3)
            q[active], r[active] = qa, ra
            dq = np.minimum(np.abs(qa - q_old).max(axis=(1, 2)),
                            np.abs(qa + q_old).max(axis=(1, 2)))
            dr = np.abs(ra - r_old).max(axis=(1, 2))
            still = (dq > sch.tol_q) | (dr > sch.tol_r)
            active = active[still]
            if progress is not None:
                progress(kappa, its, len(active))
            if active.size == 0:
                break
        result.iterations.append(its)
        if record:
            from mocap_fit.fit.kinematics import com, joint_gaps

            gaps = np.linalg.norm(joint_gaps(prob, quat_to_matrix(q), r), axis=-1)
            entry = {"kappa": kappa, "W1": w1, "W2": w2, "W3": w3,
                     "gap_max_m": float(gaps.max()), "self_iterations": its}
            if ref_com is not None:
                p = np.linalg.norm(ref_com - com(prob, r), axis=-1)
                entry["P_max_m"] = float(np.nanmax(np.where(ref_valid, p, np.nan)))
            result.history.append(entry)
    result.q, result.r = q, r
    result.undetermined = deg & (prob.roll_ref[None, :] < 0)
    return result


def _solve(bmat: np.ndarray, q0: np.ndarray) -> np.ndarray:
    """The warm-started q-method (QUEST iteration from the previous sweep); where it moves the
    orientation by more than 0.1 rad (a start too far for its local iteration), the exact
    eigen-solution is used instead."""
    q = quest_step(bmat, q0, iters=2)
    dot = np.abs(np.einsum("...i,...i->...", q, q0))
    far = ~(dot > np.cos(0.05)) | ~np.isfinite(dot)
    if far.any():
        qe, _ = q_method(bmat[far])
        q[far] = qe
    return q
