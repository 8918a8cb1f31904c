"""Functional joint centres (SCoRE, the sphere fit, SARA) on synthetic ranges of motion with
1.5 mm marker noise, and through calibration."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_fit.model.functional import sara, score, segment_poses, sphere_centre

NOISE = 0.0015


def _star(t):
    """A star-arc range of motion: flexion, abduction and rotation at incommensurate rates."""
    return np.stack([0.45 * np.sin(2 * np.pi * 0.25 * t), 0.7 * np.sin(2 * np.pi * 0.17 * t),
                     0.25 * np.sin(2 * np.pi * 0.31 * t)], axis=1)


def _pelvis_and_thigh(seed=0, n=600):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 100.0
    pel_local = np.array([[0.07, 0.125, 0.0], [0.07, -0.125, 0.0], [-0.10, 0.045, 0.04],
                          [-0.10, -0.045, 0.04]])
    hip_local = np.array([-0.02, 0.085, -0.08])
    Rp = Rotation.from_rotvec(np.stack([0.05 * np.sin(0.7 * t), 0.04 * np.sin(0.5 * t + 1),
                                        0.08 * np.sin(0.3 * t)], axis=1))
    tp = np.stack([0.02 * np.sin(0.4 * t), 0.01 * np.cos(0.6 * t),
                   1.0 + 0.01 * np.sin(0.9 * t)], axis=1)
    Rt = Rp * Rotation.from_euler("xyz", _star(t))
    thigh_local = np.array([[0.05, 0.06, -0.2], [0.0, 0.05, -0.42], [0.06, 0.0, -0.3],
                            [-0.04, 0.03, -0.25]])
    hip = tp + Rp.apply(hip_local)
    pel = tp[:, None] + np.stack([Rp.apply(p) for p in pel_local], axis=1)
    thi = hip[:, None] + np.stack([Rt.apply(p) for p in thigh_local], axis=1)
    return (pel + rng.normal(scale=NOISE, size=pel.shape),
            thi + rng.normal(scale=NOISE, size=thi.shape), hip)


def test_score_and_sphere_fit_find_a_known_hip_within_5_mm():
    pel, thi, hip = _pelvis_and_thigh()
    Rp, tp, _ = segment_poses(pel)
    Rc, tc, _ = segment_poses(thi)
    cp, cc, rms, sigma = score(Rp, tp, Rc, tc)
    est = tp + np.einsum("fij,j->fi", Rp, cp)
    assert np.linalg.norm(est - hip, axis=1).mean() < 0.005 and sigma < 0.002
    est_c = tc + np.einsum("fij,j->fi", Rc, cc)  # the same point, fixed in the thigh
    assert np.linalg.norm(est_c - hip, axis=1).mean() < 0.005
    c, rms, sigma = sphere_centre(Rp, tp, thi[:, :2])  # Plug-in Gait: THI and KNE only
    est = tp + np.einsum("fij,j->fi", Rp, c)
    assert np.linalg.norm(est - hip, axis=1).mean() < 0.005 and sigma < 0.002


def test_a_one_plane_motion_leaves_the_centre_undetermined():
    """Flexion alone (a walk's hip) fixes the centre only up to the flexion axis: the standard
    error says so."""
    pel, thi, _ = _pelvis_and_thigh()
    n = len(pel)
    t = np.arange(n) / 100.0
    rng = np.random.default_rng(2)
    hip = np.array([0.0, 0.1, 1.0])
    flex = Rotation.from_rotvec(np.outer(0.4 * np.sin(2 * np.pi * 0.5 * t), [0.0, 1.0, 0.0]))
    thi = hip + np.stack([flex.apply(p) for p in ([0.05, 0.06, -0.2], [0.0, 0.05, -0.42])], 1)
    pel = np.broadcast_to(np.array([[0.07, 0.125, 1.0], [0.07, -0.125, 1.0],
                                    [-0.10, 0.045, 1.04], [-0.10, -0.045, 1.04]]), (n, 4, 3))
    Rp, tp, _ = segment_poses(pel + rng.normal(scale=NOISE, size=pel.shape))
    _, _, sigma = sphere_centre(Rp, tp, thi + rng.normal(scale=NOISE, size=thi.shape))
    assert sigma > 0.005


def test_sara_finds_a_hinge_axis():
    rng = np.random.default_rng(4)
    n = 500
    t = np.arange(n) / 100.0
    axis = np.array([0.1, 1.0, 0.05])
    axis /= np.linalg.norm(axis)
    centre = np.array([0.0, 0.0, 0.5])
    Rp = Rotation.from_rotvec(np.outer(0.1 * np.sin(t), [0.0, 0.0, 1.0]))
    tp = np.zeros((n, 3))
    Rk = Rp * Rotation.from_rotvec(np.outer(0.8 * (1 - np.cos(2 * np.pi * 0.4 * t)), axis))
    thigh = np.array([[0.05, 0.05, 0.7], [0.06, -0.04, 0.85], [-0.05, 0.0, 0.75]])
    shank = np.array([[0.05, 0.05, 0.3], [0.06, -0.05, 0.15], [-0.05, 0.0, 0.2]])
    p = np.stack([Rp.apply(x) for x in thigh], axis=1) + tp[:, None]
    c = np.stack([Rp.apply(centre) + Rk.apply(x - centre) for x in shank], axis=1)
    Rp_, tp_, _ = segment_poses(p + rng.normal(scale=NOISE, size=p.shape))
    Rc_, tc_, _ = segment_poses(c + rng.normal(scale=NOISE, size=c.shape))
    point, ax, ratio = sara(Rp_, tp_, Rc_, tc_)
    ax_lab = np.einsum("fij,j->fi", Rp_, ax)
    true_lab = Rp.apply(axis)
    assert np.degrees(np.arccos(np.abs(np.sum(ax_lab * true_lab, axis=1)))).mean() < 3.0
    pt_lab = tp_ + np.einsum("fij,j->fi", Rp_, point)
    off = (pt_lab - Rp.apply(centre))
    off -= np.sum(off * true_lab, axis=1, keepdims=True) * true_lab  # distance off the true axis
    assert np.linalg.norm(off, axis=1).mean() < 0.005
    assert ratio < 0.1  # the axis: a singular value an order of magnitude below the next


def test_calibrate_functional_corrects_a_wrong_hip_rule():
    """The synthetic body moves its hips and shoulders through star arcs (1.5 mm noise); calibrated
    with a leg length 13 cm too short (Davis's hip then off by about 2 cm), the functional hips
    come within 5 mm of the true ones."""
    from mocap_fit.model import calibrate
    from mocap_fit.simulate import body14

    body = body14.make_body(medial=False)
    model = body.model
    n = 600
    t = np.arange(n) / 100.0
    k = model.names.index(model.root)
    rots = {}
    for j in model.joints:
        v = _star(t) if j.name.startswith(("hip", "shoulder")) else np.zeros((n, 3))
        rots[j.name] = body14.rotvec_to_matrix(v)
    R, r = body14.forward_kinematics(body, np.broadcast_to(body.rest_R[k], (n, 3, 3)).copy(),
                                     np.broadcast_to(body.rest_r[k], (n, 3)).copy(), rots)
    labels, x = body14.markers_from_poses(model, R, r)
    x = x + np.random.default_rng(1).normal(scale=NOISE, size=x.shape)
    wrong = {**body.subject, "LeftLegLength": 0.80, "RightLegLength": 0.80}
    rom = body14.trial_from_markers(dict(zip(labels, np.swapaxes(x, 0, 1), strict=True)), 100.0,
                                    wrong)
    stand = body14.trial_from_markers(body14.standing_markers(medial=False), 100.0, wrong)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rule = calibrate(stand, None, mass=model.mass, height=model.height, sex="male")
        func = calibrate(stand, None, mass=model.mass, height=model.height, sex="male",
                         functional=rom)
    true = {j.name: j.in_parent for j in model.joints}
    # measured by `make tables` (functional): the README's figures; regression bounds 25 % above
    measured_mm = {"hip_l": 1.10, "hip_r": 0.58, "shoulder_l": 1.44, "shoulder_r": 0.28}
    for j_rule, j_func in zip(rule.joints, func.joints, strict=True):
        if j_rule.name.startswith("hip"):
            assert np.linalg.norm(j_rule.in_parent - true[j_rule.name]) > 0.01
            assert np.linalg.norm(j_func.in_parent - true[j_func.name]) < 0.005, j_func.name
        if j_rule.name in measured_mm:
            err = 1000.0 * np.linalg.norm(j_func.in_parent - true[j_func.name])
            assert err < 1.25 * measured_mm[j_rule.name], (j_rule.name, err)
    assert set(func.functional) == {"hip_l", "hip_r", "shoulder_l", "shoulder_r"}
    # kept in model.json, so that the fit places the functional centres in every frame
    from mocap_fit.model import BodyModel

    again = BodyModel.from_json(func.to_json())
    assert again.functional == func.functional


@pytest.mark.parametrize("walk", ["pycgm/Movement_trial.c3d", "btk/PiG_Motion-FlatFoot-Full.c3d"])
def test_a_walk_does_not_determine_functional_hips(walk):
    """A walk's hips flex in one plane: their centres are rejected (too uncertain) and the rules
    kept. (The arms' swing can pass: btk's right shoulder does, 18 mm from the rule's.)"""
    from conftest import C3D_DIR, require_corpus

    from mocap_fit.io import load_trial
    from mocap_fit.model import calibrate

    require_corpus()
    tr = load_trial(C3D_DIR / walk)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = calibrate(tr, "pig_fullbody15", sex="male", functional="self")
    assert not {"hip_l", "hip_r"} & set(model.functional)
    notes = [n.text for n in model.notes if n.kind == "functional" and ": hip_" in n.text]
    assert len(notes) == 2 and all("not determined by this range of motion" in n for n in notes)


@pytest.mark.parametrize("offset", [0.03, 0.0])
def test_a_knee_marker_off_the_axis_is_corrected_by_the_sphere_fit(offset):
    """Plug-in Gait's two-marker thigh and shank (THI, KNE; TIB, ANK): with each KNE marker
    placed 3 cm above the knee, the chord rule's knee is 3 cm proximal (thigh 0.383 m, true
    0.413). The thigh's cluster with the hip as a third point and the sphere fit to the shank's
    markers (the knee flexing 0-110° with a little ab- and axial rotation, the hips through star
    arcs) find it exactly without noise, and with 1.5 mm noise the thighs come out 0.4122 and
    0.4113 m (measured; the functional hips' own error is in them: with half the hips' range of
    motion they are 11-13 mm short), the shanks within 0.3 mm. With KNE where it belongs, the
    knees keep their rules (the shank's markers keep their distances within 3.1-3.3 mm about
    either centre). The issue-29 case of CMU 85_12's left knee (a 4 cm error would be refused:
    over 40 mm from the rule's)."""
    from mocap_fit.model import calibrate
    from mocap_fit.simulate import body14

    body = body14.make_body(medial=False)
    model = body.model
    for seg in model.segments:
        for lab in list(seg.markers):
            if lab in ("LKNE", "RKNE"):  # 3 cm proximal along the thigh's long axis
                j = next(j for j in model.joints if j.parent == seg.name)
                up = -j.in_parent / np.linalg.norm(j.in_parent)
                seg.markers[lab] = seg.markers[lab] + offset * up
    n = 800
    t = np.arange(n) / 100.0
    k = model.names.index(model.root)

    def poses(moving: bool):
        m = n if moving else 1
        rots = {}
        for j in model.joints:
            v = np.zeros((m, 3))
            if moving and j.name.startswith("knee"):
                v = np.stack([0.05 * np.sin(2 * np.pi * 0.3 * t), 0.95 + 0.95 * np.sin(
                    2 * np.pi * 0.25 * t), 0.12 * np.sin(2 * np.pi * 0.41 * t)], axis=1)
            if moving and j.name.startswith("hip"):
                v = _star(t)
            rots[j.name] = body14.rotvec_to_matrix(v)
        R, r = body14.forward_kinematics(body, np.broadcast_to(body.rest_R[k], (m, 3, 3)).copy(),
                                         np.broadcast_to(body.rest_r[k], (m, 3)).copy(), rots)
        return body14.markers_from_poses(model, R, r)

    labels, x = poses(True)
    x = x + np.random.default_rng(2).normal(scale=NOISE, size=x.shape)
    rom = body14.trial_from_markers(dict(zip(labels, np.swapaxes(x, 0, 1), strict=True)), 100.0,
                                    body.subject)
    labels, xs = poses(False)
    stand = body14.trial_from_markers(dict(zip(labels, xs[0], strict=True)), 100.0,
                                      body.subject)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rule = calibrate(stand, None, mass=model.mass, height=model.height, sex="male")
        func = calibrate(stand, None, mass=model.mass, height=model.height, sex="male",
                         functional=rom)
    if offset == 0.0:  # the rule is right: the sphere fit does not do twice as well
        assert not {"knee_l", "knee_r"} & set(func.functional)
        return
    assert {"knee_l", "knee_r"} <= set(func.functional)
    length = {s.name: s.length for s in model.segments}
    by_rule = {s.name: s.length for s in rule.segments}
    for s in func.segments:
        if s.name.startswith("thigh"):  # the knee's place along the thigh
            assert length[s.name] - by_rule[s.name] > 0.025
            assert abs(s.length - length[s.name]) < 0.003, (s.name, s.length, length[s.name])
        if s.name.startswith("shank"):
            assert abs(s.length - length[s.name]) < 0.001, (s.name, s.length, length[s.name])


def test_cmu_left_knee_is_found_functionally():
    """85_12 calibrated from itself (there is no static): its LKNE-LANK distance shrinks from 475
    to 413 mm as the knee flexes, so the chord rule's left knee is off the axis (the shank's
    markers keep their distances to it within 22.7 mm, to the sphere fit's within 10.5 mm, 37
    mm away) and the left thigh comes out 4 cm shorter than the right; found functionally, the
    two thighs are 0.430 and 0.433 m. The right knee's sphere fit lies 56 mm from the rule's
    (over 40 mm) and is refused. cmu41 asks for this by default (``functional = "self"``)."""
    from dataclasses import replace

    from conftest import C3D_DIR, require_corpus

    from mocap_fit.io import load_trial
    from mocap_fit.model import calibrate
    from mocap_fit.model.config import load_config

    require_corpus()
    tr = load_trial(C3D_DIR / "cmu/85_12.c3d")
    cfg = load_config("cmu41")
    assert cfg.functional == "self"  # the configuration's default: its trial is its own ROM
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rule = calibrate(tr, replace(cfg, functional=None), mass=70.0)
        func = calibrate(tr, "cmu41", mass=70.0)
    assert "knee_l" in func.functional and "knee_r" not in func.functional
    lr = {s.name: s.length for s in rule.segments}
    lf = {s.name: s.length for s in func.segments}
    assert lr["thigh_r"] - lr["thigh_l"] > 0.03
    assert abs(lf["thigh_r"] - lf["thigh_l"]) < 0.005


def test_cmu41_default_falls_back_on_a_short_trial():
    """cmu41's ``functional = "self"`` on a trial too short to be a range of motion (15 frames
    of 85_12): the rules are kept, with a note, and the fit runs (an explicit --functional on it
    is an error)."""
    from dataclasses import replace

    from conftest import C3D_DIR, require_corpus

    from mocap_fit.errors import InputError
    from mocap_fit.io import load_trial
    from mocap_fit.model import calibrate

    require_corpus()
    tr = load_trial(C3D_DIR / "cmu/85_12.c3d")
    short = replace(tr, markers=tr.markers[:15])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = calibrate(short, "cmu41", mass=70.0)
        assert not model.functional
        assert any(n.kind == "functional" and "not used" in n.text for n in model.notes)
        with pytest.raises(InputError, match="too few frames"):
            calibrate(short, "cmu41", mass=70.0, functional="self")
        # a fit's own trial stands for "self" also when it calibrates from another trial
        fitted = calibrate(short, "cmu41", mass=70.0, self_trial=tr)
    assert "knee_l" in fitted.functional
