"""Wide CSV, Vicon Nexus CSV and TRC: readers, writers and round trips."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import C3D_DIR

from mocap_fit.errors import InputError
from mocap_fit.io import load_trial, write_trc, write_wide_csv


@pytest.fixture(scope="module")
def walking():
    return load_trial(C3D_DIR / "pycgm/Movement_trial.c3d")


@pytest.mark.parametrize("units", ["m", "mm"])
def test_wide_csv_round_trip(tmp_path, walking, units):
    assert np.isnan(walking.markers).any()  # the real trial has gaps
    out = tmp_path / "markers.csv"
    write_wide_csv(out, walking.labels, walking.markers, walking.rate, walking.first_frame, units)
    back = load_trial(out)
    assert back.labels == walking.labels
    assert back.rate == pytest.approx(walking.rate)
    assert back.first_frame == walking.first_frame
    assert (np.isnan(back.markers) == np.isnan(walking.markers)).all()
    assert np.nanmax(np.abs(back.markers - walking.markers)) < 1e-6


@pytest.mark.parametrize("up", ["z", "y"])
def test_trc_round_trip(tmp_path, walking, up):
    out = tmp_path / "markers.trc"
    write_trc(out, walking.labels, walking.markers, walking.rate, walking.first_frame, up=up)
    text = out.read_text()
    assert text.startswith("PathFileType\t4") and "\tmm\t" in text
    back = load_trial(out, vertical=up)
    assert back.labels == walking.labels
    assert back.rate == pytest.approx(walking.rate)
    assert (np.isnan(back.markers) == np.isnan(walking.markers)).all()
    assert np.nanmax(np.abs(back.markers - walking.markers)) < 1e-6
    # auto-detection finds the same vertical axis
    assert load_trial(out).vertical_axis == up


def test_trc_is_in_millimetres(tmp_path, walking):
    out = tmp_path / "m.trc"
    write_trc(out, walking.labels[:1], walking.markers[:1, :1], walking.rate)
    row = out.read_text().splitlines()[6].split("\t")
    assert float(row[2]) == pytest.approx(walking.markers[0, 0, 0] * 1000.0)


def test_vicon_nexus_trajectories_csv(tmp_path, walking):
    labels = walking.labels[:5]
    xyz = walking.markers[:40, :5] * 1000.0
    lines = ["Trajectories", f"{walking.rate:g}",
             ",," + ",".join(f"Subj:{lab},," for lab in labels),
             "Frame,Sub Frame," + ",".join("X,Y,Z" for _ in labels),
             ",," + ",".join("mm,mm,mm" for _ in labels)]
    for i in range(xyz.shape[0]):
        cells = ["" if not np.isfinite(v) else f"{v:.6f}" for v in xyz[i].ravel()]
        lines.append(f"{i + 1},0," + ",".join(cells))
    path = tmp_path / "nexus.csv"
    path.write_text("\n".join(lines) + "\n")
    trial = load_trial(path)
    assert trial.labels == labels
    assert trial.rate == walking.rate
    assert np.allclose(trial.markers, walking.markers[:40, :5], atol=1e-8, equal_nan=True)


def test_wide_csv_units_and_bad_units(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("# units: mm\nframe,time,A_x,A_y,A_z\n1,0.0,1000,0,0\n2,0.01,,,\n")
    t = load_trial(p)
    assert t.rate == pytest.approx(100.0)
    assert t.markers[0, 0, 0] == pytest.approx(1.0) and np.isnan(t.markers[1]).all()
    p.write_text("# units: furlong\nframe,time,A_x,A_y,A_z\n1,0.0,1,0,0\n")
    with pytest.raises(InputError, match="unknown length unit"):
        load_trial(p)


@pytest.mark.parametrize("content, problem", [
    ("frame,time,A_x,A_y\n1,0,1,2\n", "threes"),
    ("frame,time,A_x,A_y,A_z\n", "zero frames"),
    ("frame,time,A_x,A_y,A_z\n1,0,a,b,c\n", "not a number"),
    ("hello world\n", "not a C3D, CSV or TRC"),
    ("PathFileType\t4\n", "header"),
])
def test_bad_tables(tmp_path, content, problem):
    p = tmp_path / "bad.csv"
    p.write_text(content)
    with pytest.raises(InputError, match=problem):
        load_trial(p)
