"""Stage 1: the paper's Algo_p and the exact method, on the three-link and 14-segment bodies."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_fit.fit.exact1 import exact_stage1
from mocap_fit.fit.independent import independent_fit
from mocap_fit.fit.kinematics import com, joint_gaps
from mocap_fit.fit.problem import build_problem
from mocap_fit.fit.reference import com_reference
from mocap_fit.fit.stage1 import algo_p
from mocap_fit.geometry.quaternion import matrix_to_quat, quat_to_matrix
from mocap_fit.simulate import planar3
from mocap_fit.simulate.body14 import (
    make_body,
    markers_from_poses,
    random_motion,
    trial_from_markers,
)
from mocap_fit.trial import Trial


def _angle(q1, q2):
    """Rotation angle between orientations, precise near zero."""
    from mocap_fit.geometry.quaternion import quat_conj, quat_mul

    d = quat_mul(quat_conj(q1), q2)
    return 2 * np.arctan2(np.linalg.norm(d[..., :3], axis=-1), np.abs(d[..., 3]))


@pytest.fixture(scope="module")
def planar():
    truth = planar3.simulate()
    return truth, planar3.model()


@pytest.fixture(scope="module")
def body():
    return make_body(extra=True)


def _body_trial(body, n=120, noise=0.0, seed=1):
    R, r = random_motion(body, n, seed=seed)
    labels, x = markers_from_poses(body.model, R, r)
    if noise:
        x = x + np.random.default_rng(seed).normal(scale=noise, size=x.shape)
    return trial_from_markers({lab: x[:, i] for i, lab in enumerate(labels)}, 100.0,
                              body.subject), R, r


@pytest.mark.parametrize("method", ["paper", "exact"])
def test_noise_free_planar3_returns_truth(planar, method):
    truth, model = planar
    trial = Trial(labels=[lab for s in model.segments for lab in s.markers], rate=100.0,
                  markers=truth.markers)
    prob = build_problem(model, trial)
    valid = np.ones(trial.n_frames, dtype=bool)
    if method == "paper":
        res = algo_p(prob, truth.com, valid)
    else:
        res = exact_stage1(prob, truth.com, valid)
    assert np.abs(res.r - truth.r).max() < 1e-9
    assert _angle(res.q, truth.q).max() < 1e-9


@pytest.mark.parametrize("method", ["paper", "exact"])
def test_noise_free_14_segments_return_truth(body, method):
    trial, R, r = _body_trial(body)
    prob = build_problem(body.model, trial)
    ref = com(prob, r)
    valid = np.ones(trial.n_frames, dtype=bool)
    res = algo_p(prob, ref, valid) if method == "paper" else exact_stage1(prob, ref, valid)
    assert np.abs(res.r - r).max() < 1e-9
    assert _angle(res.q, matrix_to_quat(R)).max() < 1e-9


def test_paper_noisy_three_link_constraints(planar):
    truth, model = planar
    trial = planar3.noisy_trial(truth)
    prob = build_problem(model, trial)
    ind = independent_fit(prob)
    ref = com_reference(trial, com(prob, ind.r_init), prob.total_mass, flight=[(0.0, 1.0)])
    assert ref.valid.all()
    res = algo_p(prob, ref.com, ref.valid, init=ind)
    gaps = np.linalg.norm(joint_gaps(prob, quat_to_matrix(res.q), res.r), axis=-1)
    p = np.linalg.norm(ref.com - com(prob, res.r), axis=-1)
    assert gaps.max() < 1e-12  # the paper: < 1e-13 m
    assert p.max() < 1e-12  # the paper: < 1e-15 m
    before = np.linalg.norm(joint_gaps(prob, quat_to_matrix(ind.q), ind.r), axis=-1)
    assert before.max() > 1e-3  # the noise really opened the joints


def test_missing_markers_posed_through_joints(body):
    trial, R, r = _body_trial(body, n=100, noise=0.001, seed=5)
    seg = "forearm_l"
    keep = "LWRA"
    drop = [lab for lab in body.model.segment(seg).markers if lab != keep]
    gap = slice(40, 60)
    idx = trial.index()
    for lab in drop:
        trial.markers[gap, idx[lab]] = np.nan
    prob = build_problem(body.model, trial)
    ind = independent_fit(prob)
    s = prob.names.index(seg)
    assert not ind.determined[gap, s].any()  # one marker: reported, not invented
    res = exact_stage1(prob, com(prob, r), np.ones(trial.n_frames, dtype=bool), init=ind)
    err = _angle(res.q[:, s], matrix_to_quat(R[:, s]))
    around = np.concatenate([err[25:40], err[60:75]])
    assert np.isfinite(err[gap]).all()
    assert err[gap].mean() <= 2 * around.mean() + np.radians(0.5)
    cm_err = np.linalg.norm(res.r[:, s] - r[:, s], axis=-1)
    assert cm_err[gap].mean() <= 2 * np.concatenate([cm_err[25:40], cm_err[60:75]]).mean() + 1e-3


def test_exact_beats_independent_fit_on_noisy_body(body):
    trial, R, r = _body_trial(body, n=100, noise=0.002, seed=2)
    prob = build_problem(body.model, trial)
    ind = independent_fit(prob)
    res = exact_stage1(prob, com(prob, r), np.ones(trial.n_frames, dtype=bool), init=ind)
    qt = matrix_to_quat(R)
    before = np.nanmean(_angle(ind.q, qt))
    after = np.mean(_angle(res.q, qt))
    assert after < before
    gaps = np.linalg.norm(joint_gaps(prob, quat_to_matrix(res.q), res.r), axis=-1)
    assert gaps.max() < 1e-12
