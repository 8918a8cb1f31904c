"""Shipped marker-set configurations beyond full-body Plug-in Gait, and the configuration language:
helen_hayes on a real jump, pig_lowerbody and pig_fullbody15 on the real walks, cmu41 on a
synthetic CMU-named trial; mass_percent / mass_fraction, rule keys, combined de Leva rows."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import C3D_DIR, require_corpus

from mocap_fit.errors import InputError
from mocap_fit.io import load_trial
from mocap_fit.model import deleva
from mocap_fit.model.config import load_config, shipped_configs
from mocap_fit.pipeline import fit_trial


def _fit(*args, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fit_trial(*args, **kw)


def _steps(res) -> np.ndarray:
    from mocap_fit.geometry.quaternion import rotation_between

    q = res.after.q
    return np.degrees(rotation_between(q[1:], q[:-1]))


def test_shipped_configurations():
    assert {"pig_fullbody", "pig_fullbody15", "pig_lowerbody", "helen_hayes", "cmu41",
            "planar3"} <= set(shipped_configs())
    sizes = {n: len(load_config(n).segments) for n in ("pig_lowerbody", "helen_hayes",
                                                       "pig_fullbody", "pig_fullbody15")}
    assert sizes == {"pig_lowerbody": 7, "helen_hayes": 12, "pig_fullbody": 14,
                     "pig_fullbody15": 15}


def test_helen_hayes_fits_sample_jump2_with_its_flight():
    """No subject data in the file: the mass from the plates' impulse against the markers' CM,
    the plates' 25 N offset removed; the flight found; the CM follows the plates exactly."""
    require_corpus()
    res = _fit(C3D_DIR / "c3d-org/sample00/Sample_Jump2.c3d", config="helen_hayes", sex="male")
    assert len(res.problem.names) == 12
    assert sum(s.mass for s in res.model.segments) == pytest.approx(res.model.mass)
    assert 55.0 < res.model.mass < 70.0
    assert any(w.startswith("mass not given") for w in res.warnings)
    notes = [w for w in res.warnings if w.startswith("force plate") and "nobody on it" in w]
    assert len(notes) == 2, res.warnings
    offsets = [p["offset_n"] for p in res.reference_estimates()[0]["plate_offsets"]]
    assert 25.0 < np.linalg.norm(np.sum(offsets, axis=0)) < 26.5  # the plates' 25 N in flight
    s = res.summary()
    flights = [p for p in s["phases"] if p["kind"] == "flight"]
    assert len(flights) == 1 and 0.45 < flights[0]["end_s"] - flights[0]["start_s"] < 0.5
    assert [r["kind"] for r in s["reference_intervals"]] == ["plates"]
    assert s["after"]["P_max_m"] < 1e-9 and s["after"]["joint_gap_max_m"] < 1e-9
    assert s["after"]["marker_rms_m"] < 0.02
    assert _steps(res).max() < 20.0
    # joint centres against the file's own virtual ones
    tr = res.trial
    jc = res.joint_centres(res.after)
    names = res.problem.joint_names
    for joint, virtual, tol in (("knee_r", "VRKN", 0.012), ("knee_l", "VLKN", 0.012),
                                ("ankle_r", "VRAN", 0.012), ("ankle_l", "VLAN", 0.012),
                                ("hip_r", "VRHI", 0.03), ("hip_l", "VLHI", 0.03)):
        d = np.linalg.norm(jc[:, names.index(joint)] - tr.marker(virtual), axis=1)
        assert d.mean() < tol, (joint, d.mean())


def _flexion_rms_against_vicon(res, kind: str, side: str) -> float:
    """RMS (deg) of our flexion against Vicon's stored Plug-in Gait angle."""
    names, ang = res.joint_angles()
    v = res.trial.model_outputs[f"{side.upper()}{kind.capitalize()}Angles"][:, 0]
    a = ang[:, names.index(f"{kind}_{side}"), 0]
    ok = np.isfinite(a) & (v != 0)
    return float(np.sqrt(np.mean((a[ok] - v[ok]) ** 2)))


WALKS = {"btk": ("btk/PiG_Motion-FlatFoot-Full.c3d", "btk/PiG_Calibration-FlatFoot-Full.c3d"),
         "pycgm": ("pycgm/Movement_trial.c3d", None)}
LOWER = ("LASI", "RASI", "LPSI", "RPSI", "SACR", "LTHI", "LKNE", "LTIB", "LANK", "LHEE", "LTOE",
         "RTHI", "RKNE", "RTIB", "RANK", "RHEE", "RTOE")


def _lower_body(trial):
    """The trial with its lower-body Plug-in Gait markers only."""
    from dataclasses import replace

    keep = [i for i, lab in enumerate(trial.labels) if lab in LOWER]
    return replace(trial, labels=[trial.labels[i] for i in keep],
                   markers=trial.markers[:, keep])


@pytest.mark.parametrize("walk", ["btk", "pycgm"])
def test_pig_lowerbody_on_a_lower_body_walk(walk):
    require_corpus()
    t, s = WALKS[walk]
    trial = _lower_body(load_trial(C3D_DIR / t))
    static = None if s is None else _lower_body(load_trial(C3D_DIR / s))
    res = _fit(trial, static=static, config="pig_lowerbody", sex="male")
    assert res.problem.names == ["pelvis", "thigh_l", "shank_l", "foot_l", "thigh_r", "shank_r",
                                 "foot_r"]
    masses = {sg.name: sg.mass for sg in res.model.segments}
    assert sum(masses.values()) == pytest.approx(res.model.mass)
    assert masses["pelvis"] / res.model.mass == pytest.approx(0.6028, abs=1e-3)
    assert not res.problem.unused_markers
    s = res.summary()
    assert s["reference_intervals"] and s["after"]["P_max_m"] < 1e-9
    assert _steps(res).max() < 20.0
    if walk == "btk":  # pycgm's right knee: see test_angles (Vicon's own cross-talk)
        for side in "lr":
            assert _flexion_rms_against_vicon(res, "knee", side) < 5.0


def test_pig_fullbody15_hips_relative_to_the_pelvis():
    """With a pelvis of its own the hip angles are Plug-in Gait's (btk walk, its static)."""
    require_corpus()
    t, s = WALKS["btk"]
    res = _fit(C3D_DIR / t, static=C3D_DIR / s, config="pig_fullbody15", sex="male")
    assert res.model.root == "pelvis"
    assert [j.parent for j in res.model.joints if j.name.startswith("hip")] == ["pelvis"] * 2
    for side in "lr":
        assert _flexion_rms_against_vicon(res, "hip", side) < 5.0
    m = {sg.name: sg.mass for sg in res.model.segments}
    trunk = deleva.row("trunk", "male").mass / 100.0 * res.model.mass
    assert m["pelvis"] + m["thorax"] == pytest.approx(trunk, rel=1e-3)


CMU = {"LASI": "LFWT", "RASI": "RFWT", "LPSI": "LBWT", "RPSI": "RBWT", "RBAK": "RBAC",
       "LTIB": "LSHN", "RTIB": "RSHN"}


def test_cmu41_on_a_synthetic_cmu_trial():
    """The synthetic body with the CMU database's 41 markers (no subject data in the file)."""
    from mocap_fit.geometry.quaternion import matrix_to_quat, rotation_between
    from mocap_fit.model import calibrate
    from mocap_fit.simulate import body14

    body = body14.make_body(medial=False, extra=True)
    model = body.model
    R, r = body14.random_motion(body, 150, rate=100.0, seed=3)
    labels, x = body14.markers_from_poses(model, R, r)
    keep = [i for i, lab in enumerate(labels) if lab[1:] not in ("MH2", "MH5")]
    labels = [CMU.get(labels[i], labels[i]) for i in keep]
    assert len(labels) == 41
    x = x[:, keep] + np.random.default_rng(0).normal(scale=0.001, size=x[:, keep].shape)
    trial = body14.trial_from_markers(dict(zip(labels, np.swapaxes(x, 0, 1), strict=True)),
                                      100.0)
    stand = body14.trial_from_markers(
        {CMU.get(k, k): v for k, v in body14.standing_markers(medial=False, extra=True).items()
         if k[1:] not in ("MH2", "MH5")}, 100.0)
    # given the synthetic subject's measurements, the CMU calibration has the true model's frames
    cmu = calibrate(stand, "cmu41", mass=model.mass, height=model.height, sex="male",
                    subject=body.subject)
    res = _fit(trial, model=cmu)
    assert not res.problem.unused_markers and not res.problem.missing_markers
    assert res.summary()["after"]["joint_gap_max_m"] < 1e-9
    err = np.degrees(rotation_between(res.after.q, matrix_to_quat(R)))
    # trunk, head and legs as exact as the true model's own fit (the arms, with one elbow marker,
    # are as poorly determined in this extreme random motion by either model: up to 58°)
    names = res.problem.names
    for seg in ("trunk", "head", "thigh_l", "shank_l", "foot_l", "thigh_r", "shank_r", "foot_r"):
        e = err[:, names.index(seg)]
        assert np.median(e) < 1.5 and e.max() < 6.0, (seg, np.median(e), e.max())


# --- the configuration language ------------------------------------------------------------

BASE = '''
[joints]
j = { rule = "midpoint", of = ["A", "B"] }
[topology]
j = ["a", "b"]
[segments.a]
origin = "A"
end = "B"
axes = { z = ["A", "B"], y = ["A", "C"] }
markers = ["A", "B", "C"]
cm = 0.5
radii = [0.3, 0.3, 0.1]
%s
[segments.b]
origin = "B"
end = "C"
axes = { z = ["B", "C"], y = ["B", "A"] }
markers = ["D"]
cm = 0.5
radii = [0.3, 0.3, 0.1]
%s
'''


@pytest.mark.parametrize("a,b,message", [
    ("mass_percent = 60", "mass_fraction = 0.4", None),
    ("mass_percent = 60\nmass_fraction = 0.6", "mass_percent = 40", "give one of"),
    ("mass_fraction = 60", "mass_percent = 40", "mass_fraction must be below 1"),
    ("mass_percent = -3", "mass_percent = 40", "must be a positive number"),
    ("deleva = \"thighs\"", "mass_percent = 40", "unknown de Leva row"),
])
def test_mass_is_a_percentage_or_a_fraction_never_both(tmp_path, a, b, message):
    p = tmp_path / "c.toml"
    p.write_text(BASE % (a, b))
    if message is None:
        cfg = load_config(p)
        assert cfg.segments["a"].mass_percent == 60 and cfg.segments["b"].mass_percent == 40
    else:
        with pytest.raises(InputError, match=message) as exc:
            load_config(p)
        assert "segment a" in str(exc.value)


def test_rule_keys_are_checked_by_name(tmp_path):
    p = tmp_path / "c.toml"
    text = BASE.replace('j = { rule = "midpoint", of = ["A", "B"] }',
                        'j = { rule = "davis", side = "left" }')
    p.write_text(text % ("mass_percent = 50", "mass_percent = 50"))
    with pytest.raises(InputError, match=r"joint j: rule davis needs 'asis', 'psis'"):
        load_config(p)


def test_combined_de_leva_rows_reproduce_the_whole_trunk():
    for sex in ("male", "female"):
        whole = deleva.row("trunk", sex)
        parts = deleva.row(["upper_trunk", "mid_trunk", "lower_trunk"], sex)
        assert parts.mass == pytest.approx(whole.mass, abs=0.02)
        assert parts.length_mm == pytest.approx(whole.length_mm)
        assert parts.cm == pytest.approx(whole.cm, abs=0.6)  # % of the length
        for attr in ("r_sag", "r_trans", "r_long"):
            assert getattr(parts, attr) == pytest.approx(getattr(whole, attr), abs=0.2)
    with pytest.raises(ValueError, match="not consecutive"):
        deleva.combined(["thigh", "upper_trunk"], "male")
    hat = deleva.hat("male")
    rows = deleva.DELEVA["male"]
    assert hat.mass == pytest.approx(rows["head"].mass + rows["trunk"].mass + 2 * (
        rows["upperarm"].mass + rows["forearm"].mass + rows["hand"].mass))
    assert hat.cm < rows["trunk"].cm  # the head and arms raise the CM towards SUPR


def test_inspect_names_the_configurations_a_trial_satisfies():
    from dataclasses import replace

    from mocap_fit.inspect import configurations, format_text, summarize

    require_corpus()
    tr = load_trial(C3D_DIR / "c3d-org/sample00/Sample_Jump2.c3d")
    cfgs = configurations(tr)
    assert cfgs[0] == {"name": "helen_hayes", "missing": []}
    assert all(c["missing"] for c in cfgs[1:])
    assert "configurations satisfied: helen_hayes" in format_text(summarize(tr))
    # Vicon's Subject:Marker labels match by their bare names
    walk = load_trial(C3D_DIR / "btk/PiG_Motion-FlatFoot-Full.c3d")
    prefixed = replace(walk, labels=[f"Ana:{lab}" for lab in walk.labels])
    assert {c["name"] for c in configurations(prefixed) if not c["missing"]} == {
        "pig_fullbody", "pig_fullbody15", "pig_lowerbody"}


def test_a_config_that_does_not_match_names_the_closest_one():
    require_corpus()
    tr = load_trial(C3D_DIR / "c3d-org/sample00/Sample_Jump2.c3d")
    with pytest.raises(InputError) as exc:
        _fit(tr, mass=60.0)
    msg = str(exc.value)
    assert "markers missing for configuration pig_fullbody: C7, T10" in msg
    assert "closest shipped configuration: helen_hayes (all its markers present)" in msg
