"""Joint and segment angles: conventions against scipy and physical motions, Vicon's own
Plug-in Gait angles on the shared walks, synthetic truth, and `mocap-fit angles`."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import C3D_DIR, ROOT, require_corpus
from scipy.spatial.transform import Rotation

from mocap_fit.fit.angles import MIRROR, cardan, joint_angles, segment_angles
from mocap_fit.model.body import BodyModel

SAMPLES = ROOT / "sample_trials"


def test_cardan_against_scipy():
    R = Rotation.random(2000, random_state=3)
    zxy = cardan(R.as_matrix(), "ZXY")
    assert np.allclose(zxy, R.as_euler("ZXY"), atol=1e-12)
    yxy = cardan(R.as_matrix(), "YXY")
    assert (yxy[:, 1] <= 0).all()  # ISB's branch: elevation negative
    assert np.allclose(Rotation.from_euler("YXY", yxy).as_matrix(), R.as_matrix(), atol=1e-12)
    nan = cardan(np.full((2, 3, 3), np.nan), "ZXY")
    assert np.isnan(nan).all()


def _standing(model: BodyModel) -> np.ndarray:
    """(1, S, 3, 3) the standing pose of the synthetic body: every frame is the lab's (x
    forward, y left, z up) except the feet (x up, y left, z back)."""
    foot = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    return np.stack([foot if s.name.startswith("foot") else np.eye(3)
                     for s in model.segments])[None]


def _rot(axis: str, deg: float) -> np.ndarray:
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


# (segment moved, lab axis and angle of its rotation, joint, column, expected value): physical
# motions with the Plug-in Gait signs (flexion, adduction, internal rotation positive)
MOTIONS = [
    ("thigh_r", "y", -30, "hip_r", 0, 30),      # knee forward: hip flexion
    ("thigh_l", "y", -30, "hip_l", 0, 30),
    ("thigh_r", "x", 10, "hip_r", 1, 10),       # right knee towards the midline: adduction
    ("thigh_l", "x", -10, "hip_l", 1, 10),      # left knee towards the midline: adduction
    ("thigh_r", "z", 15, "hip_r", 2, 15),       # right thigh's front turned medially
    ("thigh_l", "z", -15, "hip_l", 2, 15),
    ("shank_r", "y", 40, "knee_r", 0, 40),      # ankle backward: knee flexion
    ("shank_l", "y", 40, "knee_l", 0, 40),
    ("foot_r", "y", -20, "ankle_r", 0, 20),     # toes up: dorsiflexion
    ("foot_l", "y", -20, "ankle_l", 0, 20),
    ("forearm_r", "y", -60, "elbow_r", 0, 60),  # hand forward: elbow flexion
    ("head", "y", 20, "neck", 0, 20),           # head forward: neck flexion
]


@pytest.mark.parametrize("seg,axis,deg,joint,col,expected", MOTIONS)
def test_signs_follow_plug_in_gait(seg, axis, deg, joint, col, expected):
    model = BodyModel.from_json(SAMPLES / "jump_model.json")
    R = _standing(model).copy()
    k = model.names.index(seg)
    R[0, k] = _rot(axis, deg) @ R[0, k]
    names, ang = joint_angles(model, R)
    got = ang[0, names.index(joint)]
    assert got[col] == pytest.approx(expected, abs=1e-9)
    assert np.allclose(np.delete(got, col), 0.0, atol=1e-9)
    # the joints that do not touch the segment did not move (the shoulders' Y-X-Y plane of
    # elevation is undefined with the arm at the side: only their elevation is checked)
    for j, jt in enumerate(model.joints):
        if seg in (jt.parent, jt.child):
            continue
        cols = [1] if jt.name.startswith("shoulder") else [0, 1, 2]
        assert np.allclose(ang[0, j, cols], 0.0, atol=1e-9), jt.name


def test_shoulder_is_isb_yxy():
    model = BodyModel.from_json(SAMPLES / "jump_model.json")
    k = model.names.index("upperarm_r")
    for rot, plane in ((_rot("y", -90), 90.0), (_rot("x", -90), 0.0)):  # flexion, abduction
        R = _standing(model).copy()
        R[0, k] = rot @ R[0, k]
        jn, ang = joint_angles(model, R)
        plane_got, elevation, _ = ang[0, jn.index("shoulder_r")]
        assert elevation == pytest.approx(-90.0, abs=1e-6)
        assert plane_got == pytest.approx(plane, abs=1e-6)


def test_left_is_the_mirror_of_right():
    """A motion and its mirror image (through the sagittal plane) give the same angles on the
    two sides."""
    model = BodyModel.from_json(SAMPLES / "jump_model.json")
    rng = np.random.default_rng(5)
    R = np.repeat(_standing(model), 50, axis=0)
    Rm = R.copy()
    lab_mirror = np.diag([1.0, -1.0, 1.0])  # y -> -y: left <-> right
    body_mirror = np.diag([1.0, -1.0, 1.0])  # our frames' y is the left for both sides
    for side, other in (("_l", "_r"),):
        for s in model.segments:
            if not s.name.endswith(side):
                continue
            k, m = model.names.index(s.name), model.names.index(s.name[:-2] + other)
            rot = Rotation.random(50, random_state=rng.integers(1 << 30)).as_matrix()
            rot = Rotation.from_rotvec(0.5 * Rotation.from_matrix(rot).as_rotvec()).as_matrix()
            R[:, k] = rot @ R[:, k]
            Rm[:, m] = lab_mirror @ R[:, k] @ body_mirror
    names, a = joint_angles(model, R)
    _, b = joint_angles(model, Rm)
    for j, n in enumerate(names):
        if n.endswith("_l"):
            assert np.allclose(a[:, j], b[:, names.index(n[:-2] + "_r")], atol=1e-9), n


def _vicon_frame(trial, prefix):
    """Plug-in Gait's own segment frame (virtual points O, A, L, P) on ISB axes."""
    O, A, P = (trial.marker(prefix + s) for s in "OAP")
    y = (P - O) / np.linalg.norm(P - O, axis=-1, keepdims=True)
    x = A - O
    x = x - np.sum(x * y, axis=-1, keepdims=True) * y
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    return np.stack([x, y, np.cross(x, y)], axis=-1)


@pytest.mark.parametrize("name", ["pycgm/Movement_trial.c3d", "btk/PiG_Motion-FlatFoot-Full.c3d"])
def test_our_decomposition_reproduces_vicon_on_vicons_frames(name):
    """Applied to Vicon's own femur, tibia and pelvis frames (stored in the files), our joint
    coordinate systems and signs give Vicon's hip and knee angles."""
    from mocap_fit.io import load_trial

    require_corpus()
    tr = load_trial(C3D_DIR / name)
    for side in "LR":
        for prox, dist, key, sign in (("PEL", f"{side}FE", f"{side}HipAngles", 1.0),
                                      (f"{side}FE", f"{side}TI", f"{side}KneeAngles", -1.0)):
            rel = np.einsum("fji,fjk->fik", _vicon_frame(tr, prox), _vicon_frame(tr, dist))
            if side == "L":
                rel = MIRROR @ rel @ MIRROR
            ours = np.degrees(cardan(rel, "ZXY")) * np.array([sign, 1.0, 1.0])
            vicon = tr.model_outputs[key]
            ok = np.isfinite(vicon).all(axis=1) & (np.abs(vicon).sum(axis=1) > 0)
            assert ok.sum() > 100
            assert np.abs(ours[ok] - vicon[ok]).max() < 0.01, key


WALKS = {"pycgm": ("pycgm/Movement_trial.c3d", None),  # its static's markers were moved
         "btk": ("btk/PiG_Motion-FlatFoot-Full.c3d", "btk/PiG_Calibration-FlatFoot-Full.c3d")}


@pytest.fixture(scope="module")
def walk_angles():
    from mocap_fit.pipeline import fit_trial

    require_corpus()
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, (trial, static) in WALKS.items():
            res = fit_trial(C3D_DIR / trial, static=None if static is None else C3D_DIR / static,
                            sex="male", config="pig_fullbody15")
            out[name] = (res, *res.joint_angles(), *res.segment_angles())
    return out


def _rms(ours, vicon, remove_offset=False):
    ok = np.isfinite(ours) & np.isfinite(vicon) & (vicon != 0)
    d = ours[ok] - vicon[ok]
    if remove_offset:
        d = d - d.mean()
    return float(np.sqrt(np.mean(d ** 2)))


KNEES = [("btk", "l"), ("btk", "r"), ("pycgm", "l"),
         pytest.param("pycgm", "r", marks=pytest.mark.xfail(
             strict=True, reason="7.0° RMS: Vicon's right-knee adduction spans 64° on this "
                                 "trial (flexion leaking into it); see the README's table"))]


# RMS (°) against Vicon as `make tables` prints them (the README's angle table, pig_fullbody15
# rows: btk with its static, pycgm self-calibrated); regression bounds 25 % above, beside the
# acceptance bound of 5°
MEASURED_RMS = {("btk", "knee", "l"): 1.9, ("btk", "knee", "r"): 3.9,
                ("pycgm", "knee", "l"): 3.2, ("pycgm", "knee", "r"): 7.0,
                ("btk", "ankle", "l"): 1.4, ("btk", "ankle", "r"): 1.6,
                ("pycgm", "ankle", "l"): 4.5, ("pycgm", "ankle", "r"): 4.5,
                ("btk", "hip", "l"): 3.0, ("btk", "hip", "r"): 4.0,
                ("pycgm", "hip", "l"): 2.1, ("pycgm", "hip", "r"): 2.9}


@pytest.mark.parametrize("walk,side", KNEES)
def test_knee_flexion_matches_vicon(walk_angles, walk, side):
    res, names, ang, _, _ = walk_angles[walk]
    vicon = res.trial.model_outputs[f"{side.upper()}KneeAngles"][:, 0]
    rms = _rms(ang[:, names.index(f"knee_{side}"), 0], vicon)
    assert rms < 1.25 * MEASURED_RMS[walk, "knee", side], rms
    assert rms < 5.0


def test_pycgm_right_knee_stays_where_it_is(walk_angles):
    """The pycgm right knee misses the 5° acceptance bound (the xfail above); its regression
    bound still holds it near today's 7.0°."""
    res, names, ang, _, _ = walk_angles["pycgm"]
    vicon = res.trial.model_outputs["RKneeAngles"][:, 0]
    assert _rms(ang[:, names.index("knee_r"), 0], vicon) < 1.25 * MEASURED_RMS["pycgm", "knee", "r"]


@pytest.mark.parametrize("walk", ["btk", "pycgm"])
@pytest.mark.parametrize("side", ["l", "r"])
def test_hip_flexion_matches_vicon(walk_angles, walk, side):
    res, names, ang, _, _ = walk_angles[walk]
    vicon = res.trial.model_outputs[f"{side.upper()}HipAngles"][:, 0]
    rms = _rms(ang[:, names.index(f"hip_{side}"), 0], vicon)
    assert rms < 1.25 * MEASURED_RMS[walk, "hip", side], rms


@pytest.mark.parametrize("walk", ["btk", "pycgm"])
@pytest.mark.parametrize("side", ["l", "r"])
def test_ankle_flexion_matches_vicon_without_static_offset(walk_angles, walk, side):
    res, names, ang, _, _ = walk_angles[walk]
    vicon = res.trial.model_outputs[f"{side.upper()}AnkleAngles"][:, 0]
    rms = _rms(ang[:, names.index(f"ankle_{side}"), 0], vicon, remove_offset=True)
    assert rms < 5.0
    assert rms < 1.25 * MEASURED_RMS[walk, "ankle", side], rms


def test_pelvis_and_foot_progression_match_vicon(walk_angles):
    res, _, _, snames, seg = walk_angles["btk"]
    mo = res.trial.model_outputs
    pelvis = seg[:, snames.index("pelvis")]
    for c in range(3):
        assert _rms(pelvis[:, c], mo["RPelvisAngles"][:, c]) < 3.0
    for side in "lr":
        prog = seg[:, snames.index(f"foot_{side}"), 2]
        assert _rms(prog, mo[f"{side.upper()}FootProgressAngles"][:, 2]) < 3.0


@pytest.mark.parametrize("walk", ["btk", "pycgm"])
def test_smoothed_walk_keeps_vicons_angles_and_has_smaller_steps(walk_angles, walk):
    """Issue 17 on the real walks: with ``--smooth 6`` the largest frame-to-frame rotation is
    smaller than the per-frame fit's (btk 4.9° -> 4.3°, pycgm 4.0° -> 3.8° with this body), and
    the hip, knee and ankle flexion stay within 0.3° RMS of the per-frame fit's agreement with
    Vicon (measured: at most 0.24°, btk's right ankle)."""
    from mocap_fit.fit.exact1 import step_angles
    from mocap_fit.pipeline import fit_trial

    per_frame, names, ang, _, _ = walk_angles[walk]
    trial, static = WALKS[walk]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        smoothed = fit_trial(C3D_DIR / trial,
                             static=None if static is None else C3D_DIR / static, sex="male",
                             config="pig_fullbody15", smooth=6.0)
    assert smoothed.smoothing["converged"]
    assert step_angles(smoothed.after.q).max() < step_angles(per_frame.after.q).max()
    ang_s = smoothed.joint_angles()[1]
    mo = per_frame.trial.model_outputs
    for side in "lr":
        for joint, key, offset in (("hip", "HipAngles", False), ("knee", "KneeAngles", False),
                                   ("ankle", "AnkleAngles", True)):
            vicon = mo[f"{side.upper()}{key}"][:, 0]
            j = names.index(f"{joint}_{side}")
            before = _rms(ang[:, j, 0], vicon, offset)
            after = _rms(ang_s[:, j, 0], vicon, offset)
            assert after < before + 0.3, (joint, side, before, after)


@pytest.mark.parametrize("kind", ["jump", "flight"])
def test_synthetic_angles_follow_the_truth(kind):
    from mocap_fit.geometry.quaternion import quat_to_matrix
    from mocap_fit.pipeline import fit_trial

    res = fit_trial(SAMPLES / f"{kind}.c3d", model=SAMPLES / f"{kind}_model.json",
                    flight=[(0.0, 0.8)] if kind == "flight" else None)
    truth = np.load(SAMPLES / f"{kind}_truth.npz")
    names, fitted = res.joint_angles()
    _, true = joint_angles(res.model, quat_to_matrix(truth["q"]))
    d = (fitted - true + 180.0) % 360.0 - 180.0
    rms = np.sqrt(np.mean(d ** 2, axis=0))  # (J, 3)
    for j, n in enumerate(names):
        if n.startswith("shoulder"):  # Y-X-Y: only the elevation is well conditioned near 0
            assert rms[j, 1] < 1.0, n
        else:
            assert rms[j, 0] < 2.5 and rms[j].max() < 5.0, (n, rms[j])


def test_segment_angles_of_standing_are_zero():
    model = BodyModel.from_json(SAMPLES / "jump_model.json")
    R = _standing(model)
    r = np.zeros((1, len(model.segments), 3))
    names, ang = segment_angles(model, R, r)
    assert np.allclose(ang, 0.0, atol=1e-9)
    k = names.index("trunk")
    R2 = R.copy()
    R2[0, k] = _rot("y", 10) @ R2[0, k]  # superior axis forward: anterior tilt
    _, ang = segment_angles(model, R2, r)
    assert ang[0, k, 0] == pytest.approx(10.0)
    R3 = R.copy()
    f = names.index("foot_r")
    R3[0, f] = _rot("z", 12) @ R3[0, f]  # right toes turned medially: toe-in
    _, ang = segment_angles(model, R3, r)
    assert ang[0, f, 2] == pytest.approx(12.0)


def test_angles_command_recomputes_without_refitting(tmp_path):
    from mocap_fit.cli import main
    from mocap_fit.pipeline import fit_trial

    res = fit_trial(SAMPLES / "flight.c3d", model=SAMPLES / "flight_model.json",
                    flight=[(0.0, 0.8)])
    out = res.save(tmp_path / "out", rrd=False)
    original = (out / "angles.csv").read_bytes()
    seg_original = (out / "segment_angles.csv").read_bytes()
    refused = CliRunner().invoke(main, ["angles", str(out)])
    assert refused.exit_code == 2 and "already exists" in refused.output
    (out / "angles.csv").unlink()
    (out / "segment_angles.csv").unlink()
    done = CliRunner().invoke(main, ["angles", str(out), "--force"])
    assert done.exit_code == 0, done.output
    assert (out / "angles.csv").read_bytes() == original
    assert (out / "segment_angles.csv").read_bytes() == seg_original
    assert (out / "plots" / "joint_angles.png").is_file()
    assert not [p for p in out.iterdir() if p.name.startswith(".angles.")]


def test_two_marker_feet_keep_the_roll_priors_residual_inversion(walk_angles):
    """The two-marker Plug-in Gait foot takes its roll from the shank (the roll prior of
    mocap_fit.fit.exact1), against the ankle joint's short lever: what is left of ankle inversion
    is inversely proportional to the prior's weight. Measured on btk (pig_fullbody15): 0.10° and
    0.26° RMS (L, R); doubling the weight halves them (0.05°, 0.13°). Held within 25 % both ways,
    so that a change of the prior's weight shows."""
    res, names, ang, _, _ = walk_angles["btk"]
    for side, measured in (("l", 0.10), ("r", 0.26)):
        inv = ang[:, names.index(f"ankle_{side}"), 1]
        rms = float(np.sqrt(np.nanmean(inv ** 2)))
        assert 0.75 * measured < rms < 1.25 * measured, (side, rms)
