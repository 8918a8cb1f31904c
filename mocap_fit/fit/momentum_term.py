"""The angular momentum of a trajectory, as a term of the trajectory smoother (issue 26).

In flight the external moment about the whole-body CM is zero, so H is constant: dH/dt = 0
(method.md section 2, "Angular momentum"). Stage 2 used to meet H* by editing each frame's ω, and
the exported ω then no longer integrated to the exported orientations. Here H is a function of
the orientations themselves: with the smoother's own velocities (``mocap_fit.fit.smooth``,
"Velocities") at an interior frame t,

    ω_i(t) = (a_i(t − 1) + a_i(t)) / (2 Δt),   a_i(t) = log(R_i(t + 1) R_i(t)ᵀ),
    ρ_i(t) = r_i(t) − r_c(t) = Σ_j Ã_ij (R_p L_pj − R_c L_cj)(t)        (P = 0: the chain with
    ρ̇_i(t) = (ρ_i(t + 1) − ρ_i(t − 1)) / (2 Δt)                          its root eliminated)
    H(t) = Σ_i m_i ρ_i(t) × ρ̇_i(t) + R_i J_i R_iᵀ ω_i(t),

and the term is ½ w Σ_t |H(t + 1) − H(t)|² over consecutive frames of one flight phase: the
discrete dH/dt = 0, with no H* to estimate (the constant is the trajectory's own). Its Jacobians,
for the lab-frame increments R_i <- exp([δ_i]×) R_i of frames t − 1, t and t + 1, are

    ∂H(t)/∂δ_k(t − 1) = −Σ_i m_i [ρ_i(t)]× D_ik(t − 1) / (2 Δt) − I_k(t) J_r⁻¹(a_k(t − 1)) / (2 Δt)
    ∂H(t)/∂δ_k(t)     = −Σ_i m_i [ρ̇_i(t)]× D_ik(t) + I_k [ω_k]× − [I_k ω_k]×
                        + I_k (J_l⁻¹(a_k(t − 1)) − J_r⁻¹(a_k(t))) / (2 Δt)
    ∂H(t)/∂δ_k(t + 1) = Σ_i m_i [ρ_i(t)]× D_ik(t + 1) / (2 Δt) + I_k(t) J_l⁻¹(a_k(t)) / (2 Δt)

with I_k = R_k J_k R_kᵀ, ρ from the chain and D_ik = ∂ρ_i/∂δ_k = Σ_j Ã_ij (−[R_p L_pj]×
1[k = p_j] + [R_c L_cj]× 1[k = c_j]). ``tests/test_momentum_term.py`` holds them to finite
differences.

Conventions: arrays are (frames, segments, ...); quaternions xyzw; SI units (H in kg m²/s).
"""

from __future__ import annotations

import numpy as np

from mocap_fit.fit.problem import Problem
from mocap_fit.geometry.quaternion import quat_to_matrix, skew


def _orbital_blocks(prob: Problem, y: np.ndarray, up: np.ndarray, uc: np.ndarray) -> np.ndarray:
    """Σ_i m_i [x_i]× D_ik (F, S, 3, 3) from y_j = Σ_i m_i Ã_ij x_i (F, J, 3) and the joints'
    rotated lever arms u_p = R_p L_pj, u_c = R_c L_cj (F, J, 3) of D's frame: each joint adds
    −[y_j]×[u_p]× to its parent's block and [y_j]×[u_c]× to its child's (Σ_i [m_i x_i]× Ã_ij
    = [y_j]×, so D itself (F, S, S, 3, 3) is never formed)."""
    n_s = prob.n_segments
    out = np.zeros(y.shape[:1] + (n_s, 3, 3))
    sy = skew(y)
    np.add.at(out, (slice(None), prob.parent), -(sy @ skew(up)))
    np.add.at(out, (slice(None), prob.child), sy @ skew(uc))
    return out


def momentum_and_jacobian(prob: Problem, q: np.ndarray, a: np.ndarray, jl: np.ndarray,
                          a_tilde: np.ndarray, rate: float
                          ) -> tuple[np.ndarray, np.ndarray]:
    """H(t) (F − 2, 3), kg m²/s, at the interior frames t = 1 .. F − 2 (module docstring), and
    its Jacobians (F − 2, 3, 3, 3S) with respect to the increments of frames t − 1, t and t + 1
    (the second axis), from the orientations q (F, S, 4), their increments a (F − 1, S, 3) and
    J_l⁻¹(a) (F − 1, S, 3, 3)."""
    dt = 1.0 / rate
    n_f, n_s = q.shape[:2]
    R = quat_to_matrix(q)
    up = np.einsum("fjab,jb->fja", R[:, prob.parent], prob.l_parent)
    uc = np.einsum("fjab,jb->fja", R[:, prob.child], prob.l_child)
    rho = np.einsum("ij,fja->fia", a_tilde, up - uc)  # r_i − r_c with P = 0
    m = prob.masses
    ma = m[:, None] * a_tilde  # m_i Ã_ij
    inertia = np.matmul(np.matmul(R, prob.inertia), np.swapaxes(R, -1, -2))  # (F, S, 3, 3)
    w = (a[:-1] + a[1:]) / (2.0 * dt)  # (F − 2, S, 3)
    rho_c = rho[1:-1]
    rhod = (rho[2:] - rho[:-2]) / (2.0 * dt)
    ic = inertia[1:-1]
    iw = np.einsum("fsab,fsb->fsa", ic, w)
    h = np.einsum("s,fsa->fa", m, np.cross(rho_c, rhod)) + iw.sum(axis=1)
    jr = np.swapaxes(jl, -1, -2)
    y_c = np.einsum("ij,fia->fja", ma, rho_c)
    y_d = np.einsum("ij,fia->fja", ma, rhod)
    orbit_m = -_orbital_blocks(prob, y_c, up[:-2], uc[:-2]) / (2.0 * dt)
    orbit_0 = -_orbital_blocks(prob, y_d, up[1:-1], uc[1:-1])
    orbit_p = _orbital_blocks(prob, y_c, up[2:], uc[2:]) / (2.0 * dt)
    spin_m = -ic @ jr[:-1] / (2.0 * dt)
    spin_0 = ic @ skew(w) - skew(iw) + ic @ (jl[:-1] - jr[1:]) / (2.0 * dt)
    spin_p = ic @ jl[1:] / (2.0 * dt)
    jac = np.empty((n_f - 2, 3, 3, 3 * n_s))
    for k, blk in enumerate((orbit_m + spin_m, orbit_0 + spin_0, orbit_p + spin_p)):
        jac[:, k] = np.swapaxes(blk, 1, 2).reshape(n_f - 2, 3, 3 * n_s)
    return h, jac


def flight_pairs(h_mask: np.ndarray, phase_id: np.ndarray, valid_p: np.ndarray) -> np.ndarray:
    """The frames t (P,) whose difference H(t + 1) − H(t) enters the term: t and t + 1 in one
    flight phase (``h_mask`` (F,) True there, ``phase_id`` (F,) the phase of each frame), every
    frame from t − 1 to t + 2 in the trial and under the CM reference (``valid_p``)."""
    n_f = len(h_mask)
    t = np.arange(1, n_f - 2)
    ok = (h_mask[t] & h_mask[t + 1] & (phase_id[t] == phase_id[t + 1])
          & valid_p[t - 1] & valid_p[t] & valid_p[t + 1] & valid_p[t + 2])
    return t[ok]


#: a flight's angular momentum is held only where the jointed fit's own H stays within this RMS
#: of its mean over the flight, as a fraction of m h² per second (2.0 kg m²/s for 70 kg, 1.7 m)
H_TOLERANCE = 0.01


def _departures(prob: Problem, phases, kind: str, ref_valid: np.ndarray, q: np.ndarray,
                r: np.ndarray, rate: float, height: float, tolerance: float,
                impulse: np.ndarray | None = None) -> tuple[list, float]:
    """[(phase, dev)] for the phases of ``kind`` where the reference applies (``ref_valid``):
    the RMS departure (kg m²/s) of the H of the motion q, r, less ``impulse`` (F, 3) where
    given, from its mean over the phase; and the limit, ``tolerance`` m h² per second."""
    from mocap_fit.fit.kinematics import angular_momentum
    from mocap_fit.fit.stage2 import differentiate

    valid = np.asarray(ref_valid, dtype=bool)
    chosen = [p for p in phases if p.kind == kind and valid[p.start:p.stop].any()]
    if not chosen:
        return [], 0.0
    limit = tolerance * prob.total_mass * height ** 2
    w, v = differentiate(q, r, rate)
    h = angular_momentum(prob, quat_to_matrix(q), r, w, v)
    if impulse is not None:
        h = h - impulse
    out = []
    for p in chosen:
        sl = slice(p.start, p.stop)
        hp = h[sl][valid[sl] & np.isfinite(h[sl]).all(axis=1)]
        if len(hp) >= 2:
            out.append((p, float(np.sqrt(np.mean(np.sum((hp - hp.mean(axis=0)) ** 2, axis=1))))))
    return out, limit


def credible_flights(prob: Problem, phases, ref_valid: np.ndarray, q: np.ndarray,
                     r: np.ndarray, rate: float, height: float,
                     tolerance: float = H_TOLERANCE) -> tuple[np.ndarray, list[str]]:
    """(F,) False on the flight phases whose angular momentum is not to be held, and a note for
    each: those where the H of the motion q (F, S, 4), r (F, S, 3) (the jointed fit without the
    CM reference) departs from its mean over the phase by more than ``tolerance`` m h² /s RMS,
    m the body mass and h ``height`` (m). A real flight's H departs by 0.2-0.3 kg m²/s on the
    sample jumps and Sample_Jump2; a "flight" with a contact nobody measured (a hand on the
    floor) or with markers the model cannot follow departs by several, and holding it there
    bends the lightest segments, in their least determined directions, to it. The pipeline
    asks this of the flights found from the markers alone (no plates, no ``--flight``)."""
    found, limit = _departures(prob, phases, "flight", ref_valid, q, r, rate, height, tolerance)
    keep = np.ones(len(ref_valid), dtype=bool)
    notes: list[str] = []
    for p, dev in found:
        if dev > limit:
            keep[p.start:p.stop] = False
            notes.append(f"{p.start / rate:.3f}-{(p.stop - 1) / rate:.3f} s: the jointed fit's "
                         f"angular momentum departs from a constant by {dev:.1f} kg m²/s RMS "
                         f"(over {limit:.1f}: a contact not measured, or markers the model cannot "
                         "follow?): its angular momentum is not held there")
    return keep, notes


def conserved_pairs(phases, ref_valid: np.ndarray, valid_p: np.ndarray,
                    contact_held: np.ndarray | None = None) -> np.ndarray:
    """:func:`flight_pairs` of a fit's phases (``Phase`` objects with start, stop, kind): the
    frames t where the trajectory conserves its angular momentum from t to t + 1, both in one
    flight phase where the reference applies (``ref_valid`` (F,)), the CM held from t − 1 to
    t + 2 (``valid_p`` (F,)). With ``contact_held`` (F,), also the frames of the contact phases
    where it is True, whose H then follows the plates' angular impulse
    (:func:`credible_contacts`): a held contact and a flight beside it are one run, so that H
    is held across the take-off and the landing too."""
    n_f = len(ref_valid)
    held = np.zeros(n_f, dtype=bool)
    phase = np.full(n_f, -1)
    for k, p in enumerate(phases):
        phase[p.start:p.stop] = k
        if p.kind == "flight":
            held[p.start:p.stop] = True
        elif p.kind == "contact" and contact_held is not None:
            held[p.start:p.stop] = contact_held[p.start:p.stop]
    if contact_held is not None:
        phase = np.cumsum(np.r_[True, held[1:] != held[:-1]])  # runs of held frames
    return flight_pairs(held & np.asarray(ref_valid, dtype=bool), phase,
                        np.asarray(valid_p, dtype=bool))


def flight_free_impulse(phases, impulse: np.ndarray) -> np.ndarray:
    """The angular impulse (F, 3) with its increments zero between two frames of one flight
    phase (what the plates read in flight is their noise, not a moment on the body)."""
    inc = np.diff(np.nan_to_num(impulse), axis=0)
    for p in phases:
        if p.kind == "flight":
            inc[p.start:max(p.start, p.stop - 1)] = 0.0
    return np.concatenate([np.zeros((1, 3)), np.cumsum(inc, axis=0)])


def credible_contacts(prob: Problem, phases, ref_valid: np.ndarray, q: np.ndarray,
                      r: np.ndarray, impulse: np.ndarray, rate: float, height: float,
                      tolerance: float = H_TOLERANCE) -> tuple[np.ndarray, list[str]]:
    """(F,) True on the contact phases (every contact measured by the plates) whose angular
    momentum is to follow the plates' angular impulse ``impulse`` (F, 3), ∫ M_ext dt about the
    CM reference: those where the H of the jointed fit q, r (without the CM reference) less the
    impulse departs from its mean over the phase by at most ``tolerance`` m h²/s RMS, as
    :func:`credible_flights` asks of a flight. A model whose CM sits a centimetre off under a
    body's weight makes the impulse drift by several kg m²/s over a stance (the shared walks:
    3.3-3.4 kg m²/s, over 1.1-2.4); there H is left free and the note says so."""
    found, limit = _departures(prob, phases, "contact", ref_valid, q, r, rate, height,
                               tolerance, impulse)
    valid = np.asarray(ref_valid, dtype=bool)
    held = np.zeros(len(valid), dtype=bool)
    notes: list[str] = []
    for p, dev in found:
        if dev <= limit:
            held[p.start:p.stop] = valid[p.start:p.stop]
        else:
            notes.append(f"{p.start / rate:.3f}-{(p.stop - 1) / rate:.3f} s: the jointed fit's "
                         f"angular momentum departs from the plates' angular impulse by "
                         f"{dev:.1f} kg m²/s RMS (over {limit:.1f}: the model's CM off?): it is "
                         "not made to follow it there (the residual moment reports it)")
    return held, notes


def difference_terms(h: np.ndarray, jac: np.ndarray, pairs: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """e_p = H(t + 1) − H(t) (P, 3) for the pairs t (frame indices, H and jac indexed from
    frame 1) and their Jacobians (P, 3, 4, 3S) with respect to frames t − 1 .. t + 2."""
    i = pairs - 1  # row of frame t in h and jac
    e = h[i + 1] - h[i]
    g = np.zeros((len(pairs), 3, 4, jac.shape[-1]))
    g[:, :, 0:3] -= np.swapaxes(jac[i], 1, 2)
    g[:, :, 1:4] += np.swapaxes(jac[i + 1], 1, 2)
    return e, g
