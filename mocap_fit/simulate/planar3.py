"""The paper's three-link planar free flight (Lee et al. 2011, section 4; method.md section 6).

Three links in the lab's vertical x-z plane (Z up), joined by revolute joints about the lab y
axis, in free flight under gravity with constant joint torques T1 = T2 = 5 N m for 1 s.

Paper values: masses 10 kg each; initial system CM x = z = 0 m (the paper's x, y; we read the
position as that of the system CM), velocity (2, 4) m/s; absolute link angles from the horizontal
θ = (45°, 60°, 75°), rates (20, 50, 75) °/s. Not in the extraction, chosen here: link lengths
0.5 m; uniform rods of radius 2 cm (I_long = m r²/2, I_trans = m (3 r² + l²)/12); four markers
per link in its body frame at (±0.2, 0, 0), (0, 0, 0.08) and (0, 0.08, 0) m (body x along the
link towards the next joint, body z in the plane, body y out of it: a 3-D camera system needs
the out-of-plane marker to see the link's full orientation); 100 samples per second.
Marker noise: "a normal distribution with a mean of 1 cm and a standard deviation of 1 cm", read
literally, per coordinate (seeded); the constant part moves every marker by the same 1 cm in x, y
and z, which changes no joint gap and no momentum.

Dynamics: with absolute angles θ_k, the relative kinetic energy is
T = ½ Σ_kl G_kl cos(θ_k − θ_l) θ̇_k θ̇_l + ½ Σ I_k θ̇_k², G_kl = Σ_i m_i D_ik D_il, where
D_ik are the lever arms of link k's direction in link i's CM relative to the system CM; so
Σ_l M_kl θ̈_l + Σ_l G_kl sin(θ_k − θ_l) θ̇_l² = Q_k with M_kl = G_kl cos(θ_k − θ_l) + I_k δ_kl and
Q = (−T1, T1 − T2, T2). The system CM is an exact parabola. Integrated with DOP853 at rtol 1e-13.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from mocap_fit.io.forceplates import G0
from mocap_fit.model.body import BodyModel, Joint, Note, Segment
from mocap_fit.simulate.record import NpzRecord
from mocap_fit.trial import Trial

G = G0  # standard gravity, m/s²
NAMES = ("link1", "link2", "link3")
MARKERS_BODY = {"A": (-0.2, 0.0, 0.0), "B": (0.2, 0.0, 0.0), "C": (0.0, 0.0, 0.08),
                "D": (0.0, 0.08, 0.0)}


@dataclass
class Planar3Params:
    masses: tuple[float, float, float] = (10.0, 10.0, 10.0)
    lengths: tuple[float, float, float] = (0.5, 0.5, 0.5)
    radius: float = 0.02
    torques: tuple[float, float] = (5.0, 5.0)
    duration: float = 1.0
    rate: float = 100.0
    com0: tuple[float, float] = (0.0, 0.0)
    vel0: tuple[float, float] = (2.0, 4.0)
    theta0_deg: tuple[float, float, float] = (45.0, 60.0, 75.0)
    omega0_deg: tuple[float, float, float] = (20.0, 50.0, 75.0)


@dataclass
class Truth(NpzRecord):
    """Exact ground truth sampled at the trial's frames (SI units, lab frame, Z up)."""

    time: np.ndarray  # (F,)
    q: np.ndarray  # (F, S, 4) body -> lab, xyzw
    R: np.ndarray  # (F, S, 3, 3)
    r: np.ndarray  # (F, S, 3) segment CMs
    w: np.ndarray  # (F, S, 3) angular velocities (lab)
    v: np.ndarray  # (F, S, 3) CM velocities
    com: np.ndarray  # (F, 3)
    com_vel: np.ndarray  # (F, 3)
    H: np.ndarray  # (F, 3) angular momentum about the system CM
    markers: np.ndarray  # (F, M, 3) noise-free



def model(p: Planar3Params | None = None) -> BodyModel:
    """The exact three-link body model (the simulator's own geometry)."""
    p = p or Planar3Params()
    segs, joints = [], []
    for i, name in enumerate(NAMES):
        m, l, rad = p.masses[i], p.lengths[i], p.radius
        inertia = np.diag([m * rad**2 / 2, m * (3 * rad**2 + l**2) / 12,
                           m * (3 * rad**2 + l**2) / 12])
        markers = {f"L{i + 1}{k}": np.array(v) for k, v in MARKERS_BODY.items()}
        segs.append(Segment(name=name, parent=NAMES[i - 1] if i else None, mass=m,
                            inertia=inertia, length=l, markers=markers))
        if i:
            joints.append(Joint(name=f"joint{i}", parent=NAMES[i - 1], child=name,
                                in_parent=np.array([p.lengths[i - 1] / 2, 0, 0]),
                                in_child=np.array([-l / 2, 0, 0])))
    return BodyModel(sex="male", mass=float(sum(p.masses)), height=float(sum(p.lengths)),
                     segments=segs, joints=joints,
                     notes=[Note("info", "three-link planar model (simulator)")])


def _lever_arms(p: Planar3Params) -> np.ndarray:
    l = p.lengths
    c = np.array([[0.0, 0.0, 0.0], [l[0] / 2, l[1] / 2, 0.0], [l[0] / 2, l[1], l[2] / 2]])
    m = np.array(p.masses)
    return c - (m @ c) / m.sum()  # D_ik


def simulate(p: Planar3Params | None = None) -> Truth:
    """Integrate the free flight and sample the exact state at the trial's frames."""
    p = p or Planar3Params()
    m = np.array(p.masses)
    d = _lever_arms(p)
    gmat = np.einsum("i,ik,il->kl", m, d, d)
    inertia = np.array([mi * (3 * p.radius**2 + li**2) / 12 for mi, li in zip(m, p.lengths,
                                                                               strict=True)])
    t1, t2 = p.torques
    q_gen = np.array([-t1, t1 - t2, t2])

    def rhs(_t, y):
        th, om = y[:3], y[3:]
        diff = th[:, None] - th[None, :]
        mm = gmat * np.cos(diff) + np.diag(inertia)
        acc = np.linalg.solve(mm, q_gen - (gmat * np.sin(diff)) @ (om**2))
        return np.concatenate([om, acc])

    n = int(round(p.duration * p.rate)) + 1
    t = np.arange(n) / p.rate
    y0 = np.concatenate([np.radians(p.theta0_deg), np.radians(p.omega0_deg)])
    sol = solve_ivp(rhs, (0.0, t[-1]), y0, method="DOP853", t_eval=t, rtol=1e-13, atol=1e-13)
    th, om = sol.y[:3].T, sol.y[3:].T
    gvec = np.array([0.0, 0.0, -G])
    com = (np.array([p.com0[0], 0.0, p.com0[1]]) + np.outer(t, [p.vel0[0], 0.0, p.vel0[1]])
           + 0.5 * np.outer(t**2, gvec))
    com_vel = np.array([p.vel0[0], 0.0, p.vel0[1]]) + np.outer(t, gvec)
    u = np.stack([np.cos(th), np.zeros_like(th), np.sin(th)], axis=-1)  # (F, 3 links, 3)
    nrm = np.stack([-np.sin(th), np.zeros_like(th), np.cos(th)], axis=-1)
    r = com[:, None] + np.einsum("ik,fkc->fic", d, u)
    v = com_vel[:, None] + np.einsum("ik,fk,fkc->fic", d, om, nrm)
    # R_i = rotation about lab y by −θ_i (body x -> u_i, body z -> in-plane normal)
    c, s = np.cos(-th), np.sin(-th)
    R = np.zeros(th.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 2], R[..., 1, 1], R[..., 2, 0], R[..., 2, 2] = c, s, 1.0, -s, c
    w = np.stack([np.zeros_like(om), -om, np.zeros_like(om)], axis=-1)
    from mocap_fit.geometry.quaternion import matrix_to_quat

    q = matrix_to_quat(R)
    mdl = model(p)
    jw = np.einsum("fsab,sbc,fsdc->fsad", R, mdl.inertias, R)
    rho, rhod = r - com[:, None], v - com_vel[:, None]
    H = np.einsum("s,fsi->fi", m, np.cross(rho, rhod)) + np.einsum("fsab,fsb->fa", jw, w)
    markers = np.stack([r[:, k] + np.einsum("fab,b->fa", R[:, k], a)
                        for k, seg in enumerate(mdl.segments) for a in seg.markers.values()],
                       axis=1)
    return Truth(time=t, q=q, R=R, r=r, w=w, v=v, com=com, com_vel=com_vel, H=H,
                 markers=markers)


def noisy_trial(truth: Truth, p: Planar3Params | None = None, seed: int = 0,
                mean: float = 0.01, sd: float = 0.01) -> Trial:
    """The truth's markers with the paper's noise (per coordinate N(mean, sd²), seeded)."""
    p = p or Planar3Params()
    rng = np.random.default_rng(seed)
    x = truth.markers + rng.normal(mean, sd, size=truth.markers.shape)
    labels = [lab for seg in model(p).segments for lab in seg.markers]
    return Trial(labels=labels, rate=p.rate, markers=x, units_stored="m",
                 subject={"Bodymass": float(sum(p.masses))})
