"""Outputs that load back (CSV and Parquet, bitwise), configs as package data, the CLI's --debug,
warnings through logging, progress only on a terminal, and the plots."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from mocap_fit.cli import main

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "sample_trials"


@pytest.fixture(scope="module")
def jump(tmp_path_factory):
    """The bundled jump fitted once and saved in both formats."""
    from mocap_fit.pipeline import fit_trial

    d = tmp_path_factory.mktemp("formats")
    res = fit_trial(SAMPLES / "jump.c3d", model=SAMPLES / "jump_model.json")
    res.save(d / "csv", rrd=False, plots=True)
    res.save(d / "parquet", rrd=False, plots=False, fmt="parquet")
    return res, d


def test_both_formats_load_back_bitwise(jump):
    from mocap_fit import load_result

    res, d = jump
    loaded = {fmt: load_result(d / fmt) for fmt in ("csv", "parquet")}
    assert {f: r.format for f, r in loaded.items()} == {"csv": "csv", "parquet": "parquet"}
    for r in loaded.values():
        assert r.segments == res.problem.names and r.joints == res.problem.joint_names
        assert np.array_equal(r.frames, res.frames) and np.array_equal(r.time, res.time)
        for name in ("q", "r", "w", "v"):
            assert np.array_equal(getattr(r.after, name), getattr(res.after, name),
                                  equal_nan=True), name
        assert np.array_equal(r.joint_centres, res.joint_centres(res.after), equal_nan=True)
        for which, state in (("before", res.before), ("after", res.after)):
            mine, theirs = r.residuals(which), res.residuals(state)
            for key in ("gap", "gap_velocity", "P", "L", "H"):
                assert np.array_equal(mine[key], theirs[key], equal_nan=True), (which, key)
        assert r.summary["frames"] == res.trial.n_frames
        assert [s.name for s in r.model.segments] == res.problem.names
    a, b = loaded["csv"].tables, loaded["parquet"].tables
    assert set(a) == set(b) == {"kinematics", "joints", "momentum", "determination",
                                "markers_fit", "angles", "segment_angles", "joint_loads",
                                "residuals", "events", "marker_events"}
    for name in a:
        assert list(a[name].columns) == list(b[name].columns), name
        for col in a[name].columns:
            x, y = a[name][col].to_numpy(), b[name][col].to_numpy()
            if x.dtype.kind == "f" or y.dtype.kind == "f":
                assert np.array_equal(x.astype(float), y.astype(float), equal_nan=True), col
            else:
                assert (x.astype(str) == y.astype(str)).all(), col


def test_csv_cells(jump):
    """Plain header, unquoted names, empty cells for NaN; markers_fit still reads as a trial."""
    from mocap_fit.io import load_trial

    res, d = jump
    head = (d / "csv" / "kinematics.csv").read_text().splitlines()[:2]
    assert head[0] == "frame,time,segment,qx,qy,qz,qw,x,y,z,wx,wy,wz,vx,vy,vz"
    assert head[1].startswith("1,0,trunk,")
    # the jump's reference spans the whole trial: a fit without one writes empty cells there
    from mocap_fit.pipeline import fit_trial

    free = fit_trial(SAMPLES / "flight.c3d", model=SAMPLES / "flight_model.json",
                     phases="none", smooth="none")
    free.save(d / "free", rrd=False, plots=False)
    text = (d / "free" / "momentum.csv").read_text()
    rows = [line.split(",") for line in text.splitlines()]
    ref = [i for i, c in enumerate(rows[0]) if "ref" in c]  # com_ref_*, Lref_*, Href_*
    assert len(ref) == 9 and all(r[i] == "" for r in rows[1:] for i in ref)
    assert all(r[rows[0].index("Lx")] != "" for r in rows[1:])
    assert "nan" not in text.lower()
    tr = load_trial(d / "csv" / "markers_fit.csv")
    labels, pos = res.fitted_markers()
    assert tr.labels == labels
    assert np.array_equal(tr.markers, pos, equal_nan=True)


def test_load_result_errors(tmp_path, jump):
    from mocap_fit import InputError, load_result

    with pytest.raises(InputError, match="no such output folder"):
        load_result(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="not a mocap-fit output"):
        load_result(tmp_path / "empty")


def test_format_option_and_debug_before_the_trial(tmp_path):
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["--debug", str(SAMPLES / "flight.c3d"), "--model",
                                    str(SAMPLES / "flight_model.json"), "--flight", "0:0.8",
                                    "--out", str(out), "--format", "parquet", "--no-rrd",
                                    "--no-plots", "--quiet"])
    assert res.exit_code == 0, res.output
    assert (out / "kinematics.parquet").is_file() and not (out / "kinematics.csv").exists()
    bad = subprocess.run([sys.executable, "-m", "mocap_fit", "--debug", str(tmp_path / "no.c3d")],
                         capture_output=True, text=True, cwd=tmp_path)
    assert bad.returncode == 2
    assert "Traceback" in bad.stderr and bad.stderr.strip().endswith("no such file")
    bad = subprocess.run([sys.executable, "-m", "mocap_fit", str(tmp_path / "no.c3d")],
                         capture_output=True, text=True, cwd=tmp_path)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


def test_configs_are_package_data():
    from importlib.resources import files

    from mocap_fit.model.config import load_config, shipped_configs

    root = files("mocap_fit.configs")
    assert (root / "pig_fullbody.toml").is_file()
    assert {"pig_fullbody", "planar3"} <= set(shipped_configs())
    assert load_config("planar3").ident == "planar3"


def test_warnings_go_through_logging(caplog):
    from mocap_fit.pipeline import fit_trial

    with caplog.at_level(logging.WARNING, logger="mocap_fit"):
        res = fit_trial(SAMPLES / "jump.c3d", static=SAMPLES / "static.c3d")
    logged = [r.getMessage() for r in caplog.records if r.name.startswith("mocap_fit")]
    assert res.warnings and sorted(logged) == sorted(res.warnings)
    assert any(m.startswith("sex not given") for m in logged)


def test_batch_log_has_no_progress_frames(tmp_path):
    """A redirected batch log gets no tqdm carriage returns; both trials fit (exit code 0)."""
    import csv
    import json
    import shutil

    for name in ("a.c3d", "b.c3d"):
        shutil.copy(SAMPLES / "planar3.c3d", tmp_path / name)
    proc = subprocess.run([sys.executable, "-m", "mocap_fit", "batch", str(tmp_path / "*.c3d"),
                           "--model", str(SAMPLES / "planar3_model.json"), "-j", "1",
                           "--no-rrd", "--no-plots", "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "2 fitted, 0 failed" in proc.stdout
    with open(tmp_path / "out" / "batch_summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(Path(r["trial"]).name, r["status"], r["frames"]) for r in rows] == [
        ("a.c3d", "ok", "101"), ("b.c3d", "ok", "101")]
    # planar3's fit closes its joints (measured 4.4e-16 m after, 4.0e-2 m before)
    assert all(float(r["after_joint_gap_max_m"]) < 1e-12 for r in rows)
    # and the dynamics' two figures, as in each trial's summary.json
    for r in rows:
        dc = json.loads((Path(r["out"]) / "summary.json").read_text())["dynamic_consistency"]
        assert float(r["omega_integration_max_deg"]) == pytest.approx(
            dc["omega_integration_max_deg"], rel=1e-12)
        assert float(r["dL_dt_max_body_weights"]) == pytest.approx(
            dc["dL_dt_max_body_weights"], rel=1e-12)
    assert "\r" not in proc.stderr


def test_plots_written(jump):
    """Every plot is there and drawn: an image with axes, lines and labels, not a blank page."""
    from matplotlib.image import imread

    _, d = jump
    names = {p.name for p in (d / "csv" / "plots").iterdir()}
    assert {"joint_gaps.png", "momentum_errors.png", "cm_reference.png",
            "momentum_components.png", "grf.png", "marker_residuals.png",
            "determination.png", "joint_moments.png", "residuals.png"} <= names
    for name in sorted(names):
        img = imread(d / "csv" / "plots" / name)
        assert min(img.shape[:2]) > 200, name
        colours = np.unique(img.reshape(-1, img.shape[-1]), axis=0)
        assert len(colours) > 50, (name, len(colours))


def test_limb_groups(jump):
    from mocap_fit.report.plots import limb_groups

    res, _ = jump
    groups = [[res.problem.joint_names[j] for j in g] for g in limb_groups(res.problem)]
    assert sorted(sum(groups, [])) == sorted(res.problem.joint_names)
    assert ["hip_l", "knee_l", "ankle_l"] in groups
    assert ["shoulder_r", "elbow_r", "wrist_r"] in groups
