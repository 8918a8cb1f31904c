"""The OpenSim hand-off: <stem>.osim and <stem>.mot put every body where kinematics.csv has it."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest
from conftest import ROOT

from mocap_fit.report.opensim import coordinate_names, ground_rotation

SAMPLES = ROOT / "sample_trials"


@pytest.fixture(scope="module", params=["z", "y"])
def saved(request, tmp_path_factory):
    from mocap_fit.pipeline import fit_trial

    res = fit_trial(SAMPLES / "jump.c3d", model=SAMPLES / "jump_model.json")
    out = res.save(tmp_path_factory.mktemp(f"osim{request.param}") / "out", rrd=False,
                   plots=False, trc_up=request.param)
    return res, out, request.param


def _mot(path):
    lines = path.read_text().splitlines()
    k = lines.index("endheader")
    header = lines[k + 1].split("\t")
    data = np.array([[float(v) for v in ln.split("\t")] for ln in lines[k + 2:]])
    return header, data


def test_osim_structure_and_mot_columns(saved):
    """Without OpenSim: the model names every segment, joint, coordinate and marker."""
    res, out, _ = saved
    root = ET.parse(out / "jump.osim").getroot()
    bodies = {b.get("name"): b for b in root.iter("Body")}
    assert set(bodies) == set(res.problem.names)
    for s in res.model.segments:
        assert float(bodies[s.name].find("mass").text) == s.mass
    joints = [j.get("name") for j in root.iter("CustomJoint")]
    assert joints == ["root"] + [j.name for j in res.model.joints]
    coords = [c.get("name") for c in root.iter("Coordinate")]
    assert coords == coordinate_names(res.model)
    assert {m.get("name") for m in root.iter("Marker")} == set(res.model.marker_labels())
    header, data = _mot(out / "jump.mot")
    assert header == ["time"] + coords
    assert data.shape == (res.trial.n_frames, len(coords) + 1)
    assert np.isfinite(data).all()


def test_trc_up_y_rotates_the_trc(saved):
    from mocap_fit.io import load_trial

    res, out, up = saved
    tr = load_trial(out / "jump_fit.trc", vertical=up)
    labels, pos = res.fitted_markers()
    assert np.allclose(tr.markers[:, : len(labels)], pos, atol=1e-9, equal_nan=True)


def test_opensim_puts_every_body_where_kinematics_has_it(saved, tmp_path, monkeypatch):
    osim = pytest.importorskip("opensim")
    res, out, up = saved
    monkeypatch.chdir(tmp_path)  # opensim writes opensim.log into the working directory
    model = osim.Model(str(out / "jump.osim"))
    state = model.initSystem()
    header, data = _mot(out / "jump.mot")
    cs = model.getCoordinateSet()
    coords = [cs.get(c) for c in header[1:]]
    rot = [c.getMotionType() == 1 for c in coords]
    Q = ground_rotation(up)
    worst_R = worst_p = 0.0
    for i in range(0, len(data), 5):
        for c, v, is_rot in zip(coords, data[i, 1:], rot, strict=True):
            c.setValue(state, np.radians(v) if is_rot else v, False)
        model.realizePosition(state)
        for k, name in enumerate(res.problem.names):
            X = model.getBodySet().get(name).getTransformInGround(state)
            R = np.array([[X.R().get(a, b) for b in range(3)] for a in range(3)])
            p = np.array([X.p().get(a) for a in range(3)])
            worst_R = max(worst_R, np.abs(R - Q @ res.after.R[i, k]).max())
            worst_p = max(worst_p, np.abs(p - Q @ res.after.r[i, k]).max())
    assert worst_R < 1e-6 and worst_p < 1e-6, (worst_R, worst_p)
    g = model.getGravity()
    assert np.allclose([g.get(a) for a in range(3)], Q @ [0, 0, -res.gravity])
