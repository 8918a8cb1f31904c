"""`mocap-fit TRIAL`: the output files, their contract, independent recomputation, bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from mocap_fit.cli import main
from mocap_fit.model import BodyModel
from mocap_fit.report.tables import JOINT_COLUMNS, KINEMATICS_COLUMNS, MOMENTUM_COLUMNS


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    from mocap_fit.simulate import simulate

    d = tmp_path_factory.mktemp("fit")
    simulate("flight", d / "flight.c3d", seed=4)
    out = d / "flight.mocapfit"
    res = CliRunner().invoke(main, [str(d / "flight.c3d"), "--model",
                                    str(d / "flight_model.json"), "--flight", "0:0.8",
                                    "--out", str(out)])
    assert res.exit_code == 0, res.output
    return d, out


def test_every_output_file(fitted):
    _, out = fitted
    names = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    expected = {"summary.json", "kinematics.csv", "markers_fit.csv", "flight_fit.trc",
                "joints.csv", "momentum.csv", "model.json", "plots/joint_gaps.png",
                "plots/momentum_errors.png", "plots/marker_residuals.png", "flight.rrd"}
    assert expected <= names
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".flight.mocapfit")]
    # the files hold what they say: the plots are drawn images, the TRC is the fitted markers
    from matplotlib.image import imread

    from mocap_fit.io import load_trial

    for png in sorted(p for p in names if p.endswith(".png")):
        img = imread(out / png)
        assert img.shape[0] > 200 and img.shape[1] > 200, png
        assert len(np.unique(img.reshape(-1, img.shape[-1]), axis=0)) > 50, png  # not blank
    trc, fitted_csv = load_trial(out / "flight_fit.trc"), load_trial(out / "markers_fit.csv")
    # the TRC adds the joint centres after the fitted markers
    n_mk = len(fitted_csv.labels)
    assert trc.labels[:n_mk] == fitted_csv.labels and trc.n_frames == fitted_csv.n_frames
    assert np.allclose(trc.markers[:, :n_mk], fitted_csv.markers, atol=1e-5, equal_nan=True)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["after"]["joint_gap_max_m"] < 1e-9 < summary["before"]["joint_gap_max_m"]


def test_csv_contract_and_rows(fitted):
    _, out = fitted
    summary = json.loads((out / "summary.json").read_text())
    n = summary["frames"]
    model = BodyModel.from_json(out / "model.json")
    kin = pd.read_csv(out / "kinematics.csv")
    assert list(kin.columns[:len(KINEMATICS_COLUMNS)]) == KINEMATICS_COLUMNS
    assert len(kin) == n * len(model.segments)
    joints = pd.read_csv(out / "joints.csv")
    assert list(joints.columns[:len(JOINT_COLUMNS)]) == JOINT_COLUMNS
    assert len(joints) == n * len(model.joints)
    mom = pd.read_csv(out / "momentum.csv")
    assert list(mom.columns[:len(MOMENTUM_COLUMNS)]) == MOMENTUM_COLUMNS
    assert len(mom) == n
    markers = pd.read_csv(out / "markers_fit.csv")
    assert list(markers.columns[:2]) == ["frame", "time"] and len(markers) == n
    for key in ("trial", "frames", "rate_hz", "method", "subject", "phases", "before", "after",
                "iterations", "runtime_s", "frames_per_s", "warnings"):
        assert key in summary
    for block in ("before", "after"):
        assert set(summary[block]) >= {"joint_gap_max_m", "joint_gap_rms_m",
                                       "joint_gap_velocity_max_m_s", "P_max_m", "L_max_kg_m_s",
                                       "H_max_kg_m2_s", "marker_rms_m"}
    assert summary["phases"][0]["kind"] == "flight"


def test_values_agree_with_python_api(fitted):
    from mocap_fit.pipeline import fit_trial

    d, out = fitted
    res = fit_trial(d / "flight.c3d", model=d / "flight_model.json", flight=[(0.0, 0.8)])
    kin = pd.read_csv(out / "kinematics.csv")
    names = res.problem.names
    trunk = kin[kin.segment == "trunk"]
    k = names.index("trunk")
    # the fit is deterministic and the CSV keeps every bit (repr of each float)
    assert np.array_equal(trunk[["x", "y", "z"]].to_numpy(), res.after.r[:, k])
    assert np.array_equal(trunk[["wx", "wy", "wz"]].to_numpy(), res.after.w[:, k])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["after"] == res.summary()["after"]


def test_independent_recomputation(fitted):
    """From kinematics.csv and model.json alone: joint gaps and H as the files report them."""
    _, out = fitted
    model = BodyModel.from_json(out / "model.json")
    kin = pd.read_csv(out / "kinematics.csv")
    names = [s.name for s in model.segments]
    n = kin.frame.nunique()
    by = {s: kin[kin.segment == s].sort_values("frame") for s in names}
    from scipy.spatial.transform import Rotation

    R = {s: Rotation.from_quat(by[s][["qx", "qy", "qz", "qw"]].to_numpy()).as_matrix()
         for s in names}
    r = {s: by[s][["x", "y", "z"]].to_numpy() for s in names}
    w = {s: by[s][["wx", "wy", "wz"]].to_numpy() for s in names}
    v = {s: by[s][["vx", "vy", "vz"]].to_numpy() for s in names}
    joints = pd.read_csv(out / "joints.csv")
    for j in model.joints:
        a = r[j.parent] + np.einsum("fab,b->fa", R[j.parent], j.in_parent)
        b = r[j.child] + np.einsum("fab,b->fa", R[j.child], j.in_child)
        gap = np.linalg.norm(a - b, axis=1)
        reported = joints[joints.joint == j.name].sort_values("frame").gap_after_m.to_numpy()
        assert np.allclose(gap, reported, atol=1e-9)
    m = {s.name: s.mass for s in model.segments}
    mass = sum(m.values())
    rc = sum(m[s] * r[s] for s in names) / mass
    vc = sum(m[s] * v[s] for s in names) / mass
    H = np.zeros((n, 3))
    for s in model.segments:
        rho, rhod = r[s.name] - rc, v[s.name] - vc
        jw = np.einsum("fab,bc,fdc->fad", R[s.name], s.inertia, R[s.name])
        H += s.mass * np.cross(rho, rhod) + np.einsum("fab,fb->fa", jw, w[s.name])
    mom = pd.read_csv(out / "momentum.csv")
    assert np.allclose(H, mom[["Hx", "Hy", "Hz"]].to_numpy(), atol=1e-6)
    href = mom[["Href_x", "Href_y", "Href_z"]].to_numpy()
    h_after = np.linalg.norm(href - H, axis=1)
    assert np.allclose(h_after, mom.H_after.to_numpy(), atol=1e-6)
    summary = json.loads((out / "summary.json").read_text())
    assert np.nanmax(h_after) == pytest.approx(summary["after"]["H_max_kg_m2_s"], abs=1e-6)


def test_rrd_has_the_entities(fitted):
    import rerun.chunk as rc

    _, out = fitted
    n = json.loads((out / "summary.json").read_text())["frames"]
    rows: dict[str, int] = {}
    static: set[str] = set()
    for chunk in rc.RrdReader(out / "flight.rrd").stream():
        if chunk.is_static:
            static.add(chunk.entity_path)
            continue
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    for entity in ("/world/markers/raw", "/world/markers/fitted", "/world/segments",
                   "/world/segments/axes", "/world/skeleton", "/world/joints", "/world/com",
                   "/world/com_ref", "/plots/momentum/H/after", "/plots/gaps/after/knee_l",
                   "/plots/cm/z/fit", "/plots/cm/z/reference"):
        assert rows.get(entity) == n, (entity, rows.get(entity))
    # the floor is drawn; every series is named (a static SeriesLines on its entity)
    assert "/world/floor" in static
    assert {"/plots/gaps/after/knee_l", "/plots/cm/z/reference"} <= static


def test_rrd_recording_ids_are_unique(tmp_path):
    """Two fits of trials with the same name are two recordings, named after the trial."""
    import rerun.chunk as rc

    from mocap_fit.pipeline import fit_trial
    from mocap_fit.simulate import simulate

    simulate("planar3", tmp_path / "a" / "t.c3d", seed=1)
    simulate("planar3", tmp_path / "b" / "t.c3d", seed=2)
    ids, names = [], []
    for d in ("a", "b"):
        res = fit_trial(tmp_path / d / "t.c3d", model=tmp_path / d / "t_model.json",
                        flight=[(0.0, 1.0)])
        res.save(tmp_path / d / "out", plots=False)
        reader = rc.RrdReader(tmp_path / d / "out" / "t.rrd")
        ids += [r.recording_id for r in reader.recordings()]
        for c in reader.stream():
            if c.entity_path == "/__properties":
                names += c.to_record_batch().to_pydict().get("RecordingInfo:name", [])
    assert len(ids) == 2 and ids[0] != ids[1] and all(i.startswith("t-") for i in ids)
    assert names == [["t"], ["t"]]


def _run(args, cwd):
    return subprocess.run([sys.executable, "-m", "mocap_fit.cli", *args], capture_output=True,
                          text=True, cwd=cwd)


@pytest.mark.parametrize("case", ["missing", "not_c3d", "missing_marker", "negative_mass"])
def test_bad_input(tmp_path, fitted, case):
    d, _ = fitted
    import shutil

    trial = tmp_path / "t.c3d"
    args = []
    if case == "missing":
        pass
    elif case == "not_c3d":
        trial.write_text("not motion capture\n")
    else:
        shutil.copy(d / "flight.c3d", trial)
        if case == "missing_marker":
            model = json.loads((d / "flight_model.json").read_text())
            model["segments"][0]["markers"] = {"NOPE": [0, 0, 0]}
            for s in model["segments"][1:]:
                s["markers"] = {f"NOPE{s['name']}": [0, 0, 0]}
            (tmp_path / "m.json").write_text(json.dumps(model))
            args = ["--model", str(tmp_path / "m.json")]
        else:
            args = ["--mass", "-70"]
    proc = _run([str(trial), *args], tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert not (tmp_path / "t.mocapfit").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".t.mocapfit")]


def test_missing_required_marker_names_it(tmp_path, fitted):
    d, _ = fitted
    from mocap_fit.io import load_trial
    from mocap_fit.io.c3d_writer import write_c3d

    t = load_trial(d / "flight.c3d")
    keep = [i for i, lab in enumerate(t.labels) if lab != "LTHI"]
    t.labels = [t.labels[i] for i in keep]
    t.markers = t.markers[:, keep]
    write_c3d(tmp_path / "t.c3d", t)
    proc = _run([str(tmp_path / "t.c3d"), "--mass", "75", "--height", "1.78"], tmp_path)
    assert proc.returncode == 2
    assert "LTHI" in proc.stderr and "thigh_l" in proc.stderr
    assert not (tmp_path / "t.mocapfit").exists()


def test_existing_output_not_overwritten(tmp_path, fitted):
    d, out = fitted
    before = (out / "summary.json").read_text()
    proc = _run([str(d / "flight.c3d"), "--model", str(d / "flight_model.json"), "--out",
                 str(out)], tmp_path)
    assert proc.returncode == 2 and "already exists" in proc.stderr
    assert (out / "summary.json").read_text() == before


def test_real_plug_in_gait_trial(tmp_path):
    from conftest import C3D_DIR

    out = tmp_path / "walk"
    res = CliRunner().invoke(main, [str(C3D_DIR / "pycgm/Movement_trial.c3d"), "--static",
                                    str(C3D_DIR / "pycgm/Static_trial.c3d"), "--out", str(out),
                                    "--no-rrd", "--quiet"])
    assert res.exit_code == 0, res.output
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == 323 and s["after"]["joint_gap_max_m"] < 1e-9
    assert s["before"]["joint_gap_max_m"] > 1e-3
    # 21.1 mm (`make tables`, the real-trial table): regression bound 25 % above it
    assert s["after"]["marker_rms_m"] < 0.0211 * 1.25
    assert s["after"]["P_max_m"] < 1e-9  # the plates' reference met inside its intervals


def test_strict_exits_1_on_warnings(tmp_path, fitted):
    d, _ = fitted
    res = CliRunner().invoke(main, [str(d / "flight.c3d"), "--model", str(d / "flight_model.json"),
                                    "--out", str(tmp_path / "s"), "--no-rrd", "--no-plots",
                                    "--strict", "--quiet"])
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert summary["warnings"]  # the Plug-in Gait hands are undetermined in the before state
    assert res.exit_code == 1
