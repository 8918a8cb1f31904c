"""Issue 26: the angular momentum as a term of the trajectory smoother, its block Cholesky, and
the dynamic-consistency measures."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import cho_solve_banded, cholesky_banded
from scipy.spatial.transform import Rotation

from mocap_fit import jit
from mocap_fit.fit.consistency import integration_error, momentum_rate
from mocap_fit.fit.exact1 import rotvec_quat, stage1_setup
from mocap_fit.fit.kinematics import angular_momentum
from mocap_fit.fit.momentum_term import difference_terms, flight_pairs, momentum_and_jacobian
from mocap_fit.fit.smooth import _banded_normal, _normal_blocks, increments, jl_inv
from mocap_fit.geometry.quaternion import quat_mul, quat_to_matrix
from mocap_fit.pipeline import fit_trial

SAMPLE = Path(__file__).resolve().parents[1] / "sample_trials"


@pytest.fixture(scope="module")
def flight():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = fit_trial(SAMPLE / "flight.c3d", model=SAMPLE / "flight_model.json",
                        smooth="none")
    prob = res.problem
    a_tilde = stage1_setup(prob)[2]
    return res, prob, a_tilde


def _h(prob, q, a_tilde, rate):
    a = increments(q)
    return momentum_and_jacobian(prob, q, a, jl_inv(a), a_tilde, rate)


def test_momentum_is_the_angular_momentum_of_the_smoothers_velocities(flight):
    """H(t) of the term equals kinematics.angular_momentum of the same orientations with the
    smoother's own velocities: ω the central mean of the increments, v the central difference
    of the chained CMs (P = 0, the CM at the reference)."""
    res, prob, a_tilde = flight
    q, rate = res.after.q[30:60], res.trial.rate
    h, _ = _h(prob, q, a_tilde, rate)
    a = increments(q)
    w = (a[:-1] + a[1:]) * rate / 2.0
    r = res.after.r[30:60]  # the per-frame fit's CMs, P = 0 in flight
    v = (r[2:] - r[:-2]) * rate / 2.0
    want = angular_momentum(prob, quat_to_matrix(q[1:-1]), r[1:-1], w, v)
    assert np.abs(h - want).max() < 1e-9 * np.abs(want).max()


def test_momentum_jacobian_against_central_differences(flight):
    """Each Jacobian block (frames t − 1, t, t + 1) against central differences of H for
    lab-frame increments, to 1e-7 of the block's size."""
    res, prob, a_tilde = flight
    q, rate = res.after.q[40:50].copy(), res.trial.rate
    _, jac = _h(prob, q, a_tilde, rate)
    n = 3 * prob.n_segments
    eps = 1e-6
    worst = 0.0
    for frame in (3, 4, 5):
        for k in range(0, n, 5):
            d = np.zeros((prob.n_segments, 3))
            d.flat[k] = eps
            qp, qm = q.copy(), q.copy()
            qp[frame] = quat_mul(rotvec_quat(d), q[frame])
            qm[frame] = quat_mul(rotvec_quat(-d), q[frame])
            fd = (_h(prob, qp, a_tilde, rate)[0] - _h(prob, qm, a_tilde, rate)[0]) / (2 * eps)
            for t in range(frame - 2, frame + 1):  # rows of H(t + 1) that frame touches
                off = frame - (t + 1) + 1
                scale = np.abs(jac[t, off]).max()
                worst = max(worst, np.abs(fd[t] - jac[t, off][:, k]).max() / scale)
    assert worst < 1e-7, worst


def test_difference_terms_and_pairs():
    """Pairs stay inside one flight phase and under the CM reference from t − 1 to t + 2; the
    differences' Jacobians are the two H Jacobians shifted by a frame."""
    f = 12
    h_mask = np.zeros(f, dtype=bool)
    h_mask[2:9] = True
    phase = np.zeros(f, dtype=int)
    phase[6:] = 1  # a phase boundary inside the flight mask
    valid = np.ones(f, dtype=bool)
    valid[8] = False
    assert flight_pairs(h_mask, phase, valid).tolist() == [2, 3, 4]
    rng = np.random.default_rng(0)
    h, jac = rng.normal(size=(f - 2, 3)), rng.normal(size=(f - 2, 3, 3, 6))
    e, g = difference_terms(h, jac, np.array([3]))
    assert np.allclose(e[0], h[3] - h[2])
    assert np.allclose(g[0, :, 0], -jac[2, 0])
    assert np.allclose(g[0, :, 1], jac[3, 0] - jac[2, 1])
    assert np.allclose(g[0, :, 3], jac[3, 2])


@pytest.mark.skipif(jit.backend("numba") != "numba", reason="numba not importable")
def test_block_cholesky_equals_lapacks_banded_one():
    """The normal matrix with the momentum term: its blocks (_normal_blocks) are the banded
    reference's matrix, and the compiled block Cholesky solves it as LAPACK's banded Cholesky
    does, to rounding."""
    rng = np.random.default_rng(1)
    n_f, n_s = 9, 4
    n = 3 * n_s
    a = rng.normal(size=(n_f, n, n))
    hred = a @ np.swapaxes(a, 1, 2) + np.eye(n)
    jac = tuple(rng.normal(size=(n_f - 2, n_s, 3, 3)) for _ in range(3))
    lam = rng.uniform(0.5, 2.0, n_s)
    never = np.array([], dtype=int)
    mom = (np.array([1, 2, 3, 5]), rng.normal(size=(4, 3, 4, n)), 0.7)
    ab = _banded_normal(hred, jac, lam, never, 1e-6, mom)
    u = ab.shape[0] - 1
    dense = np.zeros((n_f * n, n_f * n))
    for d in range(u + 1):
        idx = np.arange(d, n_f * n)
        dense[idx - d, idx] = ab[u - d, d:]
    blk = _normal_blocks(hred, jac, lam, never, 1e-6, mom)
    from_blocks = np.zeros_like(dense)
    for t in range(n_f):
        for k in range(4):
            if t + k < n_f:
                from_blocks[t * n:(t + 1) * n, (t + k) * n:(t + k + 1) * n] = blk[t, k]
    assert np.abs(np.triu(from_blocks) - np.triu(dense)).max() < 1e-12 * np.abs(dense).max()
    b = rng.normal(size=(n_f, n))
    want = cho_solve_banded((cholesky_banded(ab), False), b.ravel()).reshape(n_f, n)
    kernels = jit.kernels()
    assert kernels.band4_factor(blk)
    got = kernels.band4_solve(blk, b)
    assert np.abs(got - want).max() < 1e-12 * np.abs(want).max()


def test_integration_error_against_scipy():
    """The ω integration check composes scipy's rotations the same way (lab frame, trapezoid):
    on a random motion its angle equals one computed with scipy's Rotation, window by window;
    with ω the exact constant rate of a uniform rotation it is zero."""
    rng = np.random.default_rng(2)
    rate, n_f = 100.0, 40
    rv = np.cumsum(rng.normal(scale=0.05, size=(n_f, 1, 3)), axis=0)
    q = Rotation.from_rotvec(rv.reshape(-1, 3)).as_quat().reshape(n_f, 1, 4)
    w = rng.normal(scale=2.0, size=(n_f, 1, 3))
    err = integration_error(q, w, rate, 0.1)
    rot = Rotation.from_quat(q[:, 0])
    for t0 in (0, 7, 29):
        acc = Rotation.identity()
        for j in range(t0, t0 + 10):
            acc = Rotation.from_rotvec(0.5 * (w[j, 0] + w[j + 1, 0]) / rate) * acc
        want = np.degrees((acc * (rot[t0 + 10] * rot[t0].inv()).inv()).magnitude())
        assert abs(err[t0, 0] - want) < 1e-9
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    t = np.arange(n_f) / rate
    q = Rotation.from_rotvec(np.outer(4.0 * t, axis)).as_quat()[:, None]
    w = np.tile(4.0 * axis, (n_f, 1, 1))
    assert np.nanmax(integration_error(q, w, rate)) < 1e-9
    w[5, 0, 0] = np.nan
    assert np.isnan(integration_error(q, w, rate)[:6]).all()
    assert momentum_rate(np.array([[0.0, 0, 0], [0, 0, 1.0]]), 100.0)[0] == pytest.approx(100.0)
