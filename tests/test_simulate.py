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


def test_simulated_squat_is_a_stance(tmp_path):
    """`mocap-fit simulate squat`: both feet stay where they stand (to rounding) through a 20 cm
    squat, each plate's centre of pressure stays under its foot (between the heel and toe
    markers, within 5 cm of the foot's line), the plates in the file carry the truth's loads,
    and the truth's rates agree with central differences of its samples (to their O(h²)
    error): v, a, ω and α, and the plates' force and moment about the CM with M dv_c/dt + M g
    and dH/dt."""
    from mocap_fit.geometry.quaternion import quat_to_matrix
    from mocap_fit.model.body import BodyModel
    from mocap_fit.simulate.body14 import markers_from_poses

    out = tmp_path / "squat.c3d"
    res = CliRunner().invoke(main, ["simulate", "squat", "--out", str(out), "--seed", "3"])
    assert res.exit_code == 0, res.output
    truth = Truth14.load(tmp_path / "squat_truth.npz")
    model = BodyModel.from_json(tmp_path / "squat_model.json")
    R = quat_to_matrix(truth.q)
    for k, foot in enumerate(("foot_l", "foot_r")):
        i = model.names.index(foot)
        assert np.abs(truth.r[:, i] - truth.r[0, i]).max() < 1e-12
        assert np.abs(R[:, i] - R[0, i]).max() < 1e-12
        assert list(truth.plate_segment)[k] == i
    assert truth.com[:, 2].max() - truth.com[:, 2].min() > 0.15
    labels, x = markers_from_poses(model, R, truth.r)
    for k, side in enumerate("LR"):
        heel, toe = x[0, labels.index(f"{side}HEE")], x[0, labels.index(f"{side}TOE")]
        cop = truth.cop[:, k]
        assert (cop[:, 0] > heel[0]).all() and (cop[:, 0] < toe[0]).all()
        assert np.abs(cop[:, 1] - 0.5 * (heel[1] + toe[1])).max() < 0.05
    trial = load_trial(out)
    ratio = int(round(trial.force_plates[0].analog_rate / trial.rate))
    for k, p in enumerate(trial.force_plates):
        f = p.force[::ratio][: trial.n_frames]
        assert np.abs(f - truth.grf[:, k]).max() < 1e-5 * np.abs(truth.grf).max()
        assert np.abs(p.cop[::ratio][: trial.n_frames] - truth.cop[:, k]).max() < 1e-4
    # the rates (stencils on the exact poses) against central differences of the samples, to
    # the differences' own O(h²) error; the plates' moment about the CM is dH/dt
    t = truth.time

    def close(rate, sampled):
        d = np.gradient(sampled, t, axis=0)[2:-2]
        assert np.abs(d - rate[2:-2]).max() < 1e-3 * np.abs(rate).max()

    close(truth.v, truth.r)
    close(truth.acc, truth.v)
    close(truth.alpha, truth.w)
    wx = np.gradient(R, t, axis=0) @ np.swapaxes(R, -1, -2)  # [ω]× = Ṙ Rᵀ
    w_fd = 0.5 * np.stack([wx[..., 2, 1] - wx[..., 1, 2], wx[..., 0, 2] - wx[..., 2, 0],
                           wx[..., 1, 0] - wx[..., 0, 1]], axis=-1)
    assert np.abs(w_fd - truth.w)[2:-2].max() < 1e-3 * np.abs(truth.w).max()
    ext = np.cross(truth.cop - truth.com[:, None], truth.grf).sum(axis=1)
    ext[:, 2] += truth.free.sum(axis=1)
    close(ext, truth.H)
    close(truth.grf.sum(axis=1) / model.masses.sum() + G, truth.com_vel)
