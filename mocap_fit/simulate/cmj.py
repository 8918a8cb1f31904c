"""A countermovement jump whose feet stand on their plates: ``mocap-fit simulate cmj``.

The motion is made of four joint coordinates c(t), each a rotation pattern about the lab's
lateral axis scaled in time (:data:`PATTERNS`): the legs' flexion s (hips, knees and ankles in
the squat's proportions, :data:`mocap_fit.simulate.physics.SQUAT_LEGS`), an extra hip flexion φ,
the arms' swing a (shoulders, with the elbows), and a lean λ at the ankles. The same on both
sides, so that the motion is left-right symmetric.

- **On the plates** (t < take-off, and after the landing) both feet stay flat at their standing
  poses, and the root's pose follows from the left leg's chain
  (:func:`mocap_fit.simulate.physics.planted_poses`), as in the squat. The plates carry what the
  motion requires: F = M (a_c − g), half on each foot, with centres of pressure and free moments
  such that dH/dt = Σ (COP_k − r_c) × F_k + T_k e_z.
- **Take-off** at T0: the coordinates' values there are chosen (:data:`TAKEOFF`, the arms' rate
  :data:`ARM_RATE`); their rates solve v_cx = 0, H_y = 0 and v_cz = g (T_a − T0), and their
  accelerations a_cx = 0, dH_y/dt = 0 and a_cz = −g, so that the plates' force falls to zero
  continuously, the body leaves with no angular momentum, and the ballistic CM reaches its apex at
  T_a.
- **Flight** (T0 ≤ t < T1): the CM is ballistic and the root's orientation follows from H = 0
  (the ODE of :func:`mocap_fit.simulate.physics.integrate_flight`).
- **Landing** is the take-off run backwards: every coordinate is symmetric about the apex,
  c(T_a + u) = c(T_a − u). With H = 0 and no horizontal velocity the flight is symmetric too (its
  root's rate at T_a + u is minus that at T_a − u), so at T1 = 2 T_a − T0 the body is back in the
  pose it left in, its feet on their plates with zero velocity, and the ODE's flight meets the
  planted pose (to 1e-9 m: ``tests/test_simulate.py``).

Between quiet stance and take-off each coordinate is a sextic from rest (to its third
derivative) to its take-off value, rate and acceleration, plus Σ_j β_kj τ⁴ (1 − τ)³ τ^j (τ the
phase's fraction, j = 0..3), terms that leave both ends as they are; in flight a sextic that
continues it to the third derivative and reaches :data:`APEX` with zero rate and third
derivative. The 16 β (:data:`SHAPE`) were found once by least squares
(:func:`fit_shape`): centres of pressure near a path from under the standing CM forward to the
forefoot, vertical force at least 0.35 body weights in the countermovement and 1.2 in the
push-off, postures near a natural arm swing and trunk. The trial: 0.45 s of quiet stance, a
countermovement of 23 cm (unweighting to 0.38 body weights), push-off to 2.4, take-off at 1.30 s
at 1.57 m/s, a flight of 0.32 s, the landing that mirrors it, quiet stance at the end: 2.92 s at
200 Hz. The coordinates are C³ everywhere, so the plates' force is continuous; at take-off it
falls to zero along a line over its last 25 ms (its rate jumps there: the flat feet leave the
floor at once), and rises from zero so at the landing.

Conventions: arrays are (times, segments, ...) or (times, joints, 3); lab frame Z-up, facing +X,
left +Y; SI units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocap_fit.geometry.quaternion import matrix_to_quat, quat_to_matrix
from mocap_fit.simulate.body14 import Body
from mocap_fit.simulate.physics import (
    G0,
    SQUAT_LEGS,
    G,
    Truth14,
    _assemble,
    _root_rates,
    exact_accelerations,
    foot_plates,
    integrate_flight,
    momentum_about_cm,
    planted_poses,
    planted_wrench,
    spin_vector,
    true_joint_loads,
)

#: the four coordinates' rotation patterns, per joint kind: rad per unit of the coordinate about
#: the lab's lateral axis (the child's rotation in the parent's frame)
PATTERNS = (
    dict(SQUAT_LEGS),  # s: the legs' flexion
    {"hip": -1.0},  # φ: hip flexion beyond the legs' pattern (the trunk forward)
    {"shoulder": -1.0, "elbow": 0.3},  # a: the arms forward (shoulder flexion), elbows bent
    {"ankle": -1.0},  # λ: a lean forward over the ankles
)
#: the coordinates (s, φ, a, λ) at take-off, and the arms' rate there (1/s)
TAKEOFF = (0.5, 0.0, 0.6, 0.0)
ARM_RATE = 2.0
#: the coordinates at the apex, where their rates and third derivatives are zero: the legs
#: nearly straight (they stop the take-off's extension, at up to 220 rad/s² at the knees), the
#: arms on up
APEX = (0.15, 0.0, 0.75, 0.0)
#: β_kj of the push-off's shape terms (module docstring), coordinates by rows; :func:`fit_shape`
SHAPE = np.array([
    (-62.70162, 207.63399, -177.763504, -15.601539),
    (-100.353147, 186.202653, 52.128209, -105.756052),
    (-321.444512, 707.758473, -56.172256, -411.567314),
    (46.166194, -121.32228, 121.503832, -61.698592),
])


@dataclass
class CmjPlan:
    rate: float = 200.0
    analog_ratio: int = 5
    stance: float = 0.45  # quiet stance before the countermovement, s
    takeoff: float = 1.30  # T0, s
    apex: float = 1.46  # T_a, s: the motion is symmetric about it; it ends at 2 T_a
    plate_half: float = 0.3

    @property
    def landing(self) -> float:
        return 2.0 * self.apex - self.takeoff

    @property
    def end(self) -> float:
        return 2.0 * self.apex


def _basis(body: Body) -> np.ndarray:
    """(4, J, 3) each coordinate's rotation vector per joint, in the joint's parent frame."""
    model = body.model
    idx = {n: i for i, n in enumerate(model.names)}
    lateral = np.array([0.0, 1.0, 0.0])
    out = np.zeros((len(PATTERNS), len(model.joints), 3))
    for j, jt in enumerate(model.joints):
        axis = body.rest_R[idx[jt.parent]].T @ lateral  # mirrored frames: the same axis
        kind = jt.name.split("_")[0]
        for k, pattern in enumerate(PATTERNS):
            out[k, j] = pattern.get(kind, 0.0) * axis
    return out


def _hermite(h: float, start, end) -> np.ndarray:
    """Coefficients in τ ∈ [0, h] of the polynomial of the least degree with the conditions
    ``start`` and ``end``, [(derivative order, value)] at τ = 0 and τ = h."""
    n = len(start) + len(end)
    rows, rhs = [], []
    for tau, conds in ((0.0, start), (h, end)):
        for order, val in conds:
            row = np.zeros(n)
            for k in range(order, n):
                row[k] = np.prod(np.arange(k - order + 1, k + 1)) * tau ** (k - order)
            rows.append(row)
            rhs.append(val)
    return np.linalg.solve(np.array(rows), np.array(rhs, dtype=float))


def _poly(c: np.ndarray, tau: np.ndarray, d: int) -> np.ndarray:
    out = np.zeros_like(tau)
    for k in range(d, len(c)):
        out = out + c[k] * np.prod(np.arange(k - d + 1, k + 1)) * tau ** (k - d)
    return out


def _shape_basis(tau: np.ndarray, length: float, d: int) -> np.ndarray:
    """(T, 4) the d-th time derivative of τ⁴ (1 − τ)³ τ^j, j = 0..3, τ = (t − t_s) / length:
    zero with three derivatives at the start and two at take-off."""
    P = np.polynomial.polynomial
    out = []
    for j in range(SHAPE.shape[1]):
        c = P.polymul(P.polypow([0.0, 1.0], 4 + j), P.polypow([1.0, -1.0], 3))
        out.append(P.polyval(tau, P.polyder(c, d) if d else c) / length ** d)
    return np.stack(out, axis=-1)


class Profile:
    """The coordinates c(t) (module docstring) and the joint rotation vectors they make;
    ``at(t)`` gives (rotation vectors, their rates), as the flight's ODE asks of a motion."""

    def __init__(self, body: Body, plan: CmjPlan, shape: np.ndarray = SHAPE,
                 takeoff: tuple | None = None):
        self.basis = _basis(body)
        self.plan = plan
        self.shape = np.asarray(shape, dtype=float)
        c0, c1, c2 = takeoff if takeoff is not None else takeoff_state(body, plan)
        self.takeoff = (c0, c1, c2)
        length = plan.takeoff - plan.stance
        flight = plan.apex - plan.takeoff
        self.push = [_hermite(length, [(0, 0), (1, 0), (2, 0), (3, 0)],
                              [(0, c0[k]), (1, c1[k]), (2, c2[k])]) for k in range(len(c0))]
        # the flight's pieces continue the push-off's third derivative: the coordinates are C³
        jerk = (np.array([_poly(c, np.array([length]), 3)[0] for c in self.push])
                + _shape_basis(np.array([1.0]), length, 3)[0] @ self.shape.T)
        self.flight = [_hermite(flight, [(0, c0[k]), (1, c1[k]), (2, c2[k]), (3, jerk[k])],
                                [(0, APEX[k]), (1, 0.0), (3, 0.0)]) for k in range(len(c0))]

    def coords(self, t: np.ndarray, d: int = 0) -> np.ndarray:
        """(T, 4) the d-th derivative of the coordinates at times ``t`` (s)."""
        p = self.plan
        t = np.atleast_1d(np.asarray(t, dtype=float))
        u = np.where(t > p.apex, 2.0 * p.apex - t, t)  # the landing mirrors the take-off
        length = p.takeoff - p.stance
        tau = np.clip((u - p.stance) / length, 0.0, 1.0)
        out = np.zeros((len(t), len(self.push)))
        push = (u >= p.stance) & (u < p.takeoff)
        fl = u >= p.takeoff
        for k in range(len(self.push)):
            out[push, k] = _poly(self.push[k], tau[push] * length, d)
            out[fl, k] = _poly(self.flight[k], u[fl] - p.takeoff, d)
        out[push] += _shape_basis(tau[push], length, d) @ self.shape.T
        if d % 2:
            out = np.where((t > p.apex)[:, None], -out, out)
        return out

    def rotvecs(self, t: np.ndarray) -> np.ndarray:
        return np.einsum("tk,kja->tja", self.coords(t), self.basis)

    def at(self, t):
        return self.rotvecs(t), np.einsum("tk,kja->tja", self.coords(t, 1), self.basis)


def _path_state(body: Body, basis: np.ndarray, c0, c1, c2, step: float = 2e-3,
                inner: float = 1e-5):
    """r_c, v_c, a_c, H, dH/dt (3,) of the planted body moving along c(τ) = c0 + c1 τ + c2 τ²/2
    at τ = 0: central differences of the exact planted poses (velocities ±``inner`` along the
    path's tangent, rates over τ ±2 ``step``, fourth order)."""
    m = body.model.masses
    mass = m.sum()

    def at(tau):
        c = c0 + c1 * tau + 0.5 * c2 * tau ** 2
        cd = c1 + c2 * tau
        poses = [planted_poses(body, np.einsum("k,kja->ja", c + e * inner * cd, basis)[None])
                 for e in (0.0, 1.0, -1.0)]
        (R, r), (Rp, rp), (Rm, rm) = poses
        v = (rp - rm) / (2 * inner)
        w = spin_vector((Rp - Rm) / (2 * inner), R)
        rc = np.einsum("s,tsa->ta", m, r) / mass
        vc = np.einsum("s,tsa->ta", m, v) / mass
        return rc[0], vc[0], momentum_about_cm(body.model, R, r, w, v, rc, vc)[0]

    vals = [at(k * step) for k in (-2, -1, 0, 1, 2)]
    d1 = np.array([1, -8, 0, 8, -1.0]) / (12 * step)
    vc = np.array([x[1] for x in vals])
    H = np.array([x[2] for x in vals])
    return vals[2][0], vals[2][1], d1 @ vc, vals[2][2], d1 @ H


def takeoff_state(body: Body, plan: CmjPlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The coordinates, rates and accelerations (4,) at take-off (module docstring): the values
    :data:`TAKEOFF`, the arms' rate :data:`ARM_RATE` and acceleration 0; the other rates solve
    v_cx = 0, H_y = 0, v_cz = g (T_a − T0), the other accelerations a_cx = 0, dH_y/dt = 0,
    a_cz = −g (both systems are linear: velocities are linear in the rates, accelerations
    affine in the accelerations)."""
    basis = _basis(body)
    c0 = np.array(TAKEOFF, dtype=float)
    n = len(c0)
    free = [0, 1, 3]
    zero = np.zeros(n)
    eye = np.eye(n)

    def vel(c1):
        _, vc, _, H, _ = _path_state(body, basis, c0, c1, zero)
        return np.array([vc[0], H[1], vc[2]])

    cols = np.array([vel(eye[k]) for k in range(n)]).T  # linear in the rates
    c1 = np.zeros(n)
    c1[2] = ARM_RATE
    want = np.array([0.0, 0.0, G0 * (plan.apex - plan.takeoff)])
    c1[free] = np.linalg.solve(cols[:, free], want - cols[:, 2] * ARM_RATE)

    def acc(c2):
        _, _, ac, _, hd = _path_state(body, basis, c0, c1, c2)
        return np.array([ac[0], hd[1], ac[2]])

    base = acc(zero)
    cols = np.array([acc(eye[k]) - base for k in free]).T
    c2 = np.zeros(n)
    c2[free] = np.linalg.solve(cols, np.array([0.0, 0.0, -G0]) - base)
    return c0, c1, c2


def _planted_wrench(body: Body, profile: Profile, t: np.ndarray, knots):
    """:func:`mocap_fit.simulate.physics.planted_wrench` of the body standing on the plates
    with ``profile``'s joint rotations."""
    return planted_wrench(body.model, lambda tt: planted_poses(body, profile.rotvecs(tt)), t,
                          knots)


def cmj(body: Body, plan: CmjPlan | None = None, seed: int = 0):
    """The countermovement jump of the module docstring on two force plates (left, right foot).
    ``seed`` is unused (the motion is one; the measurement's noise takes the seed).

    Returns (truth, plates) as :func:`mocap_fit.simulate.physics.jump` does."""
    del seed
    plan = plan or CmjPlan()
    model = body.model
    m = model.masses
    mass = m.sum()
    names = model.names
    idx = {n: i for i, n in enumerate(names)}
    feet = [idx["foot_l"], idx["foot_r"]]
    foot_y = float(abs(body.rest_r[feet[0], 1]))
    profile = Profile(body, plan)
    t0, t1 = plan.takeoff, plan.landing
    n = int(round(plan.end * plan.rate)) + 1
    t = np.arange(n) / plan.rate
    knots = [0.0, plan.stance, t0, t1, plan.end - plan.stance, plan.end]
    on = (t < t0 - 1e-12) | (t >= t1 - 1e-12)
    S = len(names)
    R = np.empty((n, S, 3, 3))
    r = np.empty((n, S, 3))
    v = np.empty((n, S, 3))
    w = np.empty((n, S, 3))
    a = np.empty((n, S, 3))
    al = np.empty((n, S, 3))
    f = np.zeros((n, 3))
    pbar = np.full((n, 3), np.nan)
    tz = np.zeros(n)
    R[on], r[on], v[on], w[on], a[on], al[on], _, _, f[on], pbar[on], tz[on] = _planted_wrench(
        body, profile, t[on], knots)
    # the flight: from the planted state at take-off, H and the CM's path as it left
    Rt, rt, vt, wt, *_ = _planted_wrench(body, profile, np.array([t0]), knots)
    rc0 = np.einsum("s,sa->a", m, rt[0]) / mass
    vc0 = np.einsum("s,sa->a", m, vt[0]) / mass
    H0 = momentum_about_cm(model, Rt, rt, wt, vt, rc0[None], vc0[None])[0]
    root = idx[model.root]
    q0 = matrix_to_quat(Rt[0, root] @ body.rest_R[root].T)
    fl = ~on
    tf = np.concatenate([t[fl], [t1]])  # t[fl] starts at the take-off
    _, _, sol = integrate_flight(body, profile, tf, q0, H0, dense=True)

    def flight_state(tt):
        q = sol(tt).T
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        dt = tt - t0
        rc = rc0 + vc0 * dt[:, None] + 0.5 * G * dt[:, None] ** 2
        vc = vc0 + G * dt[:, None]
        st = _assemble(body, profile, tt, quat_to_matrix(q),
                       _root_rates(body, profile, tt, q, H0), rc, vc, np.ones(len(tt)))
        return st

    st = flight_state(t[fl])
    R[fl], r[fl], v[fl], w[fl] = quat_to_matrix(st.q), st.r, st.v, st.w

    def rates_flight(tt):
        s = flight_state(tt)
        return s.v, s.w

    a[fl], al[fl] = exact_accelerations(rates_flight, t[fl], [t0, t1])
    rc = np.einsum("s,tsa->ta", m, r) / mass
    vc = np.einsum("s,tsa->ta", m, v) / mass
    ac = np.einsum("s,tsa->ta", m, a) / mass
    side = np.array([[0.0, foot_y, 0.0], [0.0, -foot_y, 0.0]])
    loaded = on & np.isfinite(pbar).all(axis=1)
    cop = np.where(loaded[:, None, None], pbar[:, None] + side[None], np.nan)
    truth = Truth14(time=t, q=matrix_to_quat(R), r=r, w=w, v=v, com=rc, com_vel=vc, com_acc=ac,
                    H=momentum_about_cm(model, R, r, w, v, rc, vc), phase=(~on).astype(float),
                    grf=np.stack([0.5 * f] * 2, axis=1), cop=cop,
                    free=np.stack([0.5 * tz] * 2, axis=1), acc=a, alpha=al,
                    plate_segment=np.array(feet))
    truth.joint_force, truth.joint_moment = true_joint_loads(
        model, R, r, w, a, al, truth.grf, truth.cop, truth.free, truth.plate_segment)
    # the plates at the analog rate, from the same planted motion at the analog samples
    ta = np.arange(n * plan.analog_ratio) / (plan.rate * plan.analog_ratio)
    on_a = (ta < t0 - 1e-12) | (ta >= t1 - 1e-12)
    fa = np.zeros((len(ta), 3))
    pa = np.full((len(ta), 3), np.nan)
    tza = np.zeros(len(ta))
    sel = np.flatnonzero(on_a)
    for chunk in np.array_split(sel, max(1, len(sel) // 500)):
        *_, fc, pc, tc = _planted_wrench(body, profile, ta[chunk], knots)
        fa[chunk], pa[chunk], tza[chunk] = fc, pc, tc
    load = on_a & np.isfinite(pa).all(axis=1)
    plates = [{"corners": corners, "origin": np.zeros(3), "force": 0.5 * fa,
               "cop": np.where(load[:, None], pa + side[k], np.nan), "free": 0.5 * tza}
              for k, corners in enumerate(foot_plates(body, plan.plate_half))]
    return truth, plates


def shape_residuals(body: Body, plan: CmjPlan | None = None):
    """The residuals r(β) whose least squares :func:`fit_shape` solves (β flattened, (16,)):
    over the frames at 100 Hz between quiet stance and take-off, each plate's centre of pressure
    near a path from under the standing CM (x = 1.1 cm) forward by 7 cm (weighted by
    F_z / (F_z + 0.15 M g), 2 cm a unit), the vertical force at least 0.35 body weights (and 1.2
    after 0.97 s, the push-off), the legs' flexion at most 0.85 deeper than needed, the hips
    within 0.15 × s of the legs' pattern, the arms near a swing back by 0.5 rad and forward to
    their take-off value, no lean (a third of a radian a unit), and the coefficients small."""
    plan = plan or CmjPlan()
    mass = body.model.masses.sum()
    weight = mass * G0
    takeoff = takeoff_state(body, plan)
    length = plan.takeoff - plan.stance
    t = plan.stance + np.arange(1, int(round(length * 100))) / 100.0
    x = (t - plan.stance) / length
    arms = (-0.5 * np.sin(np.pi * np.clip(x / 0.6, 0, 1)) ** 2
            + np.where(x > 0.6, TAKEOFF[2] * np.sin(0.5 * np.pi * (x - 0.6) / 0.4) ** 2, 0.0))
    path = 0.011 + 0.07 * x
    push = (t > 0.97) & (t < plan.takeoff - 0.07)
    knots = [plan.stance, plan.takeoff]

    def residuals(beta):
        prof = Profile(body, plan, beta.reshape(SHAPE.shape), takeoff)
        *_, f, pbar, _ = _planted_wrench(body, prof, t, knots)
        c = prof.coords(t)
        fz = f[:, 2]
        cop = np.nan_to_num(pbar[:, 0], nan=path[0])
        return np.concatenate([
            (cop - path) * fz / (fz + 0.15 * weight) / 0.02,
            np.maximum(0.0, 0.35 - fz / weight) * 20,
            [(c[:, 0].max() - 0.85) * 10],
            3 * (c[:, 1] - 0.15 * c[:, 0]), 3 * (c[:, 2] - arms), 3 * c[:, 3],
            np.maximum(0.0, 1.2 - fz[push] / weight) * 10,
            0.002 * beta])

    return residuals


def fit_shape(body: Body, plan: CmjPlan | None = None, max_nfev: int = 3000) -> np.ndarray:
    """The push-off's shape coefficients β (4, 4) by least squares of :func:`shape_residuals`
    (how :data:`SHAPE` was found, with the defaults; about 10 s), Levenberg-Marquardt from the
    Hermite profile's dip."""
    from scipy.optimize import least_squares

    plan = plan or CmjPlan()
    takeoff = takeoff_state(body, plan)
    length = plan.takeoff - plan.stance
    residuals = shape_residuals(body, plan)
    tau = np.linspace(0.0, 1.0, 200)
    herm = Profile(body, plan, np.zeros_like(SHAPE), takeoff).coords(plan.stance + tau * length)
    dip = np.where(tau < 0.7, 0.85 * np.sin(np.pi * tau / 1.4) ** 2, herm[:, 0])
    beta0 = np.zeros(SHAPE.shape)
    beta0[0] = np.linalg.lstsq(_shape_basis(tau, length, 0), dip - herm[:, 0], rcond=None)[0]
    sol = least_squares(residuals, beta0.ravel(), method="lm", max_nfev=max_nfev,
                        diff_step=1e-4)
    return sol.x.reshape(SHAPE.shape)
