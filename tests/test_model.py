"""Body model: de Leva table, masses and inertias, calibration, model.json."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from conftest import C3D_DIR, DOCS, require_corpus
from snapshots import CASES, calibration_figures, case_key, read_snapshot

from mocap_fit.errors import InputError
from mocap_fit.io import load_trial
from mocap_fit.model import BodyModel, calibrate, deleva, load_config
from mocap_fit.simulate.body14 import (
    make_body,
    markers_from_poses,
    random_motion,
    trial_from_markers,
)

ROWNAME = {"Head": "head", "Trunk": "trunk", "Upper trunk (UPT)": "upper_trunk",
           "Mid trunk (MPT)": "mid_trunk", "Lower trunk (LPT)": "lower_trunk",
           "Upper arm": "upperarm", "Forearm": "forearm", "Hand": "hand", "Thigh": "thigh",
           "Shank": "shank", "Foot": "foot"}
ALTNAME = {("Head", "VERT–CERV"): "head_cerv", ("Trunk", "CERV–MIDH"): "trunk_cerv",
           ("Trunk", "MIDS–MIDH"): "trunk_mids", ("UPT", "CERV–XYPH"): "upper_trunk_cerv",
           ("Shank", "KJC–AJC"): "shank_ajc", ("Shank", "KJC–SPHY"): "shank_sphy"}


def _pairs(cell):
    f, m = (float(v) for v in cell.split("/"))
    return f, m


def test_deleva_table_matches_the_doc():
    text = (DOCS / "deleva.md").read_text()
    main, alt = text.split("Alternative endpoints")
    n_checked = 0
    for line in main.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 8 or cells[0] not in ROWNAME:
            continue
        name = ROWNAME[cells[0]]
        for k, field in enumerate(["length_mm", "mass", "cm", "r_sag", "r_trans", "r_long"]):
            f, m = _pairs(cells[2 + k])
            assert getattr(deleva.row(name, "female"), field) == f, (name, field)
            assert getattr(deleva.row(name, "male"), field) == m, (name, field)
            n_checked += 1
        assert "–".join(deleva.row(name, "male").endpoints) == cells[1]
    for line in alt.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 7 or (cells[0], cells[1]) not in ALTNAME:
            continue
        name = ALTNAME[(cells[0], cells[1])]
        for k, field in enumerate(["length_mm", "cm", "r_sag", "r_trans", "r_long"]):
            f, m = _pairs(cells[2 + k])
            assert getattr(deleva.row(name, "female"), field) == f, (name, field)
            assert getattr(deleva.row(name, "male"), field) == m, (name, field)
            n_checked += 1
    assert n_checked == 11 * 6 + 6 * 5


def test_fourteen_segment_body_and_mass_fractions():
    assert len(deleva.SEGMENTS) == 14 and len(deleva.JOINTS) == 13
    for sex in ("male", "female"):
        fr = deleva.mass_fractions(sex)
        assert sum(fr.values()) == pytest.approx(1.0, abs=1e-15)
    raw = sum(deleva.row(deleva.MASS_ROW[s], "male").mass for s in deleva.SEGMENTS)
    assert raw == pytest.approx(100.0, abs=1e-9)


@pytest.fixture(scope="module")
def body():
    return make_body()


def _check_physical(model: BodyModel):
    assert sum(s.mass for s in model.segments) == pytest.approx(model.mass, rel=1e-12)
    for s in model.segments:
        j = s.inertia
        assert np.allclose(j, j.T)
        ev = np.linalg.eigvalsh(j)
        assert ev.min() > 0
        a, b, c = ev
        assert a + b >= c and a + c >= b and b + c >= a  # triangle inequality


def test_masses_and_inertias_physical(body):
    _check_physical(body.model)
    names = [s.name for s in body.model.segments]
    assert sorted(names) == sorted(deleva.SEGMENTS)
    assert {j.name for j in body.model.joints} == set(deleva.JOINTS)


def _compare(truth: BodyModel, est: BodyModel):
    marker_err = max(np.abs(s.markers[k] - est.segment(s.name).markers[k]).max()
                     for s in truth.segments for k in s.markers)
    joints = {j.name: j for j in est.joints}
    joint_err = max(max(np.abs(j.in_parent - joints[j.name].in_parent).max(),
                        np.abs(j.in_child - joints[j.name].in_child).max()) for j in truth.joints)
    return marker_err, joint_err


@pytest.mark.parametrize("noise", [0.0, 0.002])
def test_calibration_recovers_synthetic_geometry(body, noise):
    R, r = random_motion(body, 400, seed=3)
    labels, x = markers_from_poses(body.model, R, r)
    x = x + np.random.default_rng(7).normal(scale=noise, size=x.shape) if noise else x
    trial = trial_from_markers({lab: x[:, i] for i, lab in enumerate(labels)}, 100.0,
                               body.subject)
    est = calibrate(trial, mass=75.0, height=1.78, subject=body.subject)
    marker_err, joint_err = _compare(body.model, est)
    if noise == 0.0:
        assert marker_err < 1e-4 and joint_err < 1e-4  # 0.1 mm
    else:
        assert marker_err < noise and joint_err < noise  # within the noise level
    _check_physical(est)


def test_model_json_round_trip(tmp_path, body):
    path = tmp_path / "model.json"
    body.model.to_json(path)
    d = json.loads(path.read_text())
    assert d["format"] == "mocap-fit-model" and d["version"] == 1
    assert {"name", "parent", "mass_kg", "inertia_kg_m2", "length_m", "markers"} <= set(
        d["segments"][0])
    back = BodyModel.from_json(path)
    assert _compare(body.model, back) == (0.0, 0.0)
    assert back.mass == body.model.mass and back.root == "trunk"


@pytest.mark.parametrize("edit, problem", [
    (lambda d: d.update(format="other"), "not a mocap-fit model"),
    (lambda d: d["segments"][0].update(mass_kg=-1), r"mass_kg: -1 is outside the possible range"),
    (lambda d: d["segments"][0].update(inertia_kg_m2=[[1, 2, 0], [0, 1, 0], [0, 0, 1]]),
     "not symmetric"),
    (lambda d: d["joints"][0].update(child="nowhere"), "unknown segment"),
    (lambda d: d["joints"].pop(0), "one tree"),
    (lambda d: d["segments"][0]["markers"].update(LFHD=[0, 0, 0]), "two segments"),
])
def test_bad_model_json(tmp_path, body, edit, problem):
    d = body.model.to_dict()
    edit(d)
    path = tmp_path / "model.json"
    path.write_text(json.dumps(d))
    with pytest.raises(InputError, match=problem):
        BodyModel.from_json(path)


PAIRS = [("pycgm/Static_trial.c3d", "pycgm/Movement_trial.c3d"),
         ("btk/PiG_Calibration-FlatFoot-Full.c3d", "btk/PiG_Motion-FlatFoot-Full.c3d")]
LENGTH_ROW = {"head": "head_cerv", "shank": "shank_ajc"}


def _length_ratios(model):
    h = model.height * 1000.0
    out = {}
    for s in model.segments:
        kind = s.name.split("_")[0]
        ref = deleva.row(LENGTH_ROW.get(kind, kind), model.sex).length_mm
        out[s.name] = s.length * 1000.0 / (ref * h / deleva.REFERENCE_HEIGHT_MM[model.sex])
    return out


@pytest.mark.parametrize("static, dynamic", PAIRS)
def test_calibrate_real_plug_in_gait(static, dynamic):
    model = calibrate(load_trial(C3D_DIR / static))  # mass and height from PROCESSING
    _check_physical(model)
    ratios = _length_ratios(model)
    # hands: the single FIN marker stands for MET3, a lenient bound (README, calibration notes)
    lenient = {"hand_l", "hand_r"}
    for seg, ratio in ratios.items():
        tol = 0.25 if seg in lenient else 0.20
        assert abs(ratio - 1.0) <= tol, (seg, ratio)
    for seg in ratios:
        if seg.endswith("_l"):
            left = model.segment(seg).length
            right = model.segment(seg[:-2] + "_r").length
            tol = 0.15 if seg in lenient else 0.10
            assert abs(left - right) / max(left, right) <= tol, (seg, left, right)
    # the dynamic trial of the pair calibrates too (when no static trial exists); its lengths
    # carry the soft-tissue motion of the wands, so the bound is looser there
    dyn = calibrate(load_trial(C3D_DIR / dynamic))
    _check_physical(dyn)
    for seg, ratio in _length_ratios(dyn).items():
        assert abs(ratio - 1.0) <= 0.25, (seg, ratio)


def test_missing_required_marker_is_named(body):
    markers = {k: v[None] for k, v in
               __import__("mocap_fit.simulate.body14", fromlist=["x"]).standing_markers().items()
               if k != "LTHI"}
    trial = trial_from_markers(markers, 100.0, body.subject)
    with pytest.raises(InputError, match=r"markers missing for configuration pig_fullbody: LTHI "
                                         r"\(segment thigh_l needs LTHI\)"):
        calibrate(trial, mass=70.0, height=1.78, subject=body.subject)


def test_chord_rule_without_medial_markers():
    from mocap_fit.model.config import Landmarks
    from mocap_fit.simulate.body14 import standing_markers, subject_measurements

    cfg = load_config(None)
    sub = subject_measurements()
    centres = {}
    for medial in (True, False):
        trial = trial_from_markers({k: v[None] for k, v in standing_markers(medial=medial).items()},
                                   100.0, sub)
        lm = Landmarks(trial, cfg, sub)
        centres[medial] = {j: lm.get(j)[0] for j in ("knee_l", "knee_r", "ankle_l", "ankle_r")}
        rule = lm.used_rule["knee_l"]
        assert rule == ("midpoint" if medial else "chord")
    # the chord rule puts knees and ankles within 2 cm of the epicondyle/malleolus midpoints
    for j in centres[True]:
        assert np.linalg.norm(centres[True][j] - centres[False][j]) < 0.02, j
    assert any("knee_l: chord" in n.text for n in make_body(medial=False).model.notes)


def test_config_loads_and_names_rules():
    cfg = load_config("pig_fullbody")
    assert set(cfg.segments) == set(deleva.SEGMENTS)
    assert cfg.root == "trunk"
    assert re.search("Plug-in Gait", cfg.name)


def test_planar3_config_recovers_the_simulator_model():
    from mocap_fit.simulate import planar3
    from mocap_fit.trial import Trial

    truth, model = planar3.simulate(), planar3.model()
    trial = Trial(labels=[lab for s in model.segments for lab in s.markers], rate=100.0,
                  markers=truth.markers)
    est = calibrate(trial, "planar3", mass=30.0, height=1.5)
    assert _compare(model, est)[0] < 1e-9 and _compare(model, est)[1] < 1e-9
    for a in model.segments:
        b = est.segment(a.name)
        assert b.mass == pytest.approx(10.0)
        assert np.allclose(a.inertia, b.inertia, rtol=1e-5, atol=1e-9)


def test_hand_written_model_is_accepted_by_the_fit(tmp_path):
    """A model.json written by another program (here: typed by hand) works like ours."""
    from mocap_fit.pipeline import fit_trial
    from mocap_fit.simulate import planar3

    rod = [[0.002, 0, 0], [0, 0.2093333, 0], [0, 0, 0.2093333]]
    markers = {"A": [-0.2, 0, 0], "B": [0.2, 0, 0], "C": [0, 0, 0.08], "D": [0, 0.08, 0]}
    doc = {"format": "mocap-fit-model", "version": 1, "sex": "male", "mass_kg": 30.0,
           "height_m": 1.5, "segments": [
               {"name": f"link{k}", "parent": None if k == 1 else f"link{k - 1}",
                "mass_kg": 10.0, "inertia_kg_m2": rod, "length_m": 0.5,
                "markers": {f"L{k}{m}": xyz for m, xyz in markers.items()}}
               for k in (1, 2, 3)],
           "joints": [{"name": f"joint{k}", "parent": f"link{k}", "child": f"link{k + 1}",
                       "in_parent": [0.25, 0, 0], "in_child": [-0.25, 0, 0]} for k in (1, 2)]}
    path = tmp_path / "handmade.json"
    path.write_text(json.dumps(doc))
    truth = planar3.simulate()
    trial = planar3.noisy_trial(truth, mean=0.0, sd=0.002)
    res = fit_trial(trial, model=path, flight=[(0.0, 1.0)])
    s = res.summary()
    assert s["after"]["joint_gap_max_m"] < 1e-12 and s["after"]["H_max_kg_m2_s"] < 1e-9
    assert np.abs(res.after.r - truth.r).max() < 0.01


@pytest.mark.parametrize("config,trial,kwargs", CASES,
                         ids=[case_key(c, t) for c, t, _ in CASES])
def test_calibration_stays_pinned(config, trial, kwargs):
    """Every shipped configuration calibrates its shared trial as it did when the snapshot was
    taken (`python bench/readme_tables.py snapshot`): lengths and joint centres within 0.5 mm,
    masses within 0.1 %. The plausibility bounds above (±20-25 % of de Leva's lengths) would not
    see a joint-centre rule moved by a centimetre; this does."""
    require_corpus()
    want = read_snapshot()[case_key(config, trial)]
    got = calibration_figures(config, trial, kwargs)
    assert got["mass_kg"] == pytest.approx(want["mass_kg"], rel=1e-3)
    assert set(got["segments"]) == set(want["segments"])
    for name, seg in want["segments"].items():
        assert got["segments"][name]["length_mm"] == pytest.approx(seg["length_mm"], abs=0.5), name
        assert got["segments"][name]["mass_kg"] == pytest.approx(seg["mass_kg"], rel=1e-3), name
    assert set(got["joints"]) == set(want["joints"])
    for name, jt in want["joints"].items():
        for side in ("in_parent_mm", "in_child_mm"):
            d = np.abs(np.subtract(got["joints"][name][side], jt[side])).max()
            assert d <= 0.5, (name, side, d)
