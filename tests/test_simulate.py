"""Simulators: the bundled sample trials, their ground truth, and `mocap-fit simulate`."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import ROOT

from mocap_fit.cli import main
from mocap_fit.io import load_trial
from mocap_fit.simulate.physics import G, Truth14

SAMPLES = ROOT / "sample_trials"


def test_sample_files_small_and_loadable():
    for name in ("static", "jump", "flight", "planar3"):
        path = SAMPLES / f"{name}.c3d"
        assert path.stat().st_size < 3 * 1024 * 1024
        trial = load_trial(path)
        assert trial.n_frames > 50 and trial.n_markers >= 12
    jump = load_trial(SAMPLES / "jump.c3d")
    assert [p.type for p in jump.force_plates] == [2, 2]
    assert jump.subject["Bodymass"] == pytest.approx(75.0)


def test_sample_jump_truth_physics():
    truth = Truth14.load(SAMPLES / "jump_truth.npz")
    flight = truth.phase == 1
    assert flight.sum() * (truth.time[1] - truth.time[0]) >= 0.4
    h0 = truth.H[flight][0]
    assert np.abs(truth.H[flight] - h0).max() <= 1e-9 * np.linalg.norm(h0)
    t = truth.time[flight] - truth.time[flight][0]
    c = truth.com[flight]
    par = c[0] + np.outer(t, truth.com_vel[flight][0]) + 0.5 * np.outer(t ** 2, G)
    assert np.abs(c - par).max() < 1e-9
    mass = 75.0
    total = truth.grf.sum(axis=1)
    assert np.abs(total[~flight] - mass * (truth.com_acc[~flight] - G)).max() < 1e-6


def test_sample_jump_plates_in_the_file_reproduce_the_motion():
    truth = Truth14.load(SAMPLES / "jump_truth.npz")
    trial = load_trial(SAMPLES / "jump.c3d")
    f = sum(p.force[::5][: trial.n_frames] for p in trial.force_plates)
    expected = truth.grf.sum(axis=1)
    # float32 storage in the C3D: agreement to its precision
    assert np.abs(f - expected).max() < 1e-5 * np.abs(expected).max()
    contact = truth.phase == 0
    for k, p in enumerate(trial.force_plates):
        cop = p.cop[::5][: trial.n_frames]
        both = contact & np.isfinite(cop).all(axis=1)
        assert np.abs(cop[both] - truth.cop[both, k]).max() < 1e-4


def test_fitting_the_sample_jump_recovers_the_truth():
    from mocap_fit.pipeline import fit_trial

    truth = Truth14.load(SAMPLES / "jump_truth.npz")
    res = fit_trial(SAMPLES / "jump.c3d", static=SAMPLES / "static.c3d", sex="male")

    def omega_rmse(state):
        return float(np.sqrt(np.nanmean((state.w - truth.w) ** 2)))

    def com_err(state):
        m = res.problem.masses
        c = np.einsum("n,tna->ta", m, state.r) / m.sum()
        return float(np.nanmean(np.linalg.norm(c - truth.com, axis=1)))

    assert omega_rmse(res.after) < omega_rmse(res.before)
    assert com_err(res.after) < com_err(res.before)
    assert res.summary()["after"]["joint_gap_max_m"] < 1e-9


def test_simulate_cli(tmp_path):
    out = tmp_path / "p.c3d"
    res = CliRunner().invoke(main, ["simulate", "planar3", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.exists() and (tmp_path / "p_truth.npz").exists()
    assert (tmp_path / "p_model.json").exists()
    res = CliRunner().invoke(main, ["simulate", "planar3", "--out", str(out)])
    assert res.exit_code == 2 and "already exists" in res.output
