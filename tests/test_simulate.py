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
    for name in ("static", "jump", "cmj", "flight", "planar3"):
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


def _check_plates_under_feet(out, truth, model, loaded, heel_margin: float):
    """Each plate's centre of pressure between its foot's heel (less ``heel_margin``, m) and
    toe markers and within 5 cm of their line, in the frames ``loaded`` (F, plates); the file's
    plates carry the truth's force. Returns the trial read back."""
    from mocap_fit.geometry.quaternion import quat_to_matrix
    from mocap_fit.simulate.body14 import markers_from_poses

    labels, x = markers_from_poses(model, quat_to_matrix(truth.q[:1]), truth.r[:1])
    for k, side in enumerate("LR"):
        heel, toe = x[0, labels.index(f"{side}HEE")], x[0, labels.index(f"{side}TOE")]
        cop = truth.cop[loaded[:, k], k]
        assert (cop[:, 0] > heel[0] - heel_margin).all() and (cop[:, 0] < toe[0]).all()
        assert np.abs(cop[:, 1] - 0.5 * (heel[1] + toe[1])).max() < 0.05
    trial = load_trial(out)
    ratio = int(round(trial.force_plates[0].analog_rate / trial.rate))
    for k, p in enumerate(trial.force_plates):
        f = p.force[::ratio][: trial.n_frames]
        assert np.abs(f - truth.grf[:, k]).max() < 1e-5 * np.abs(truth.grf).max()
    return trial


def test_simulated_squat_is_a_stance(tmp_path):
    """`mocap-fit simulate squat`: both feet stay where they stand (to rounding) through a 20 cm
    squat, each plate's centre of pressure stays under its foot (between the heel and toe
    markers, within 5 cm of the foot's line), the plates in the file carry the truth's loads,
    and the truth's rates agree with central differences of its samples (to their O(h²)
    error): v, a, ω and α, and the plates' force and moment about the CM with M dv_c/dt + M g
    and dH/dt."""
    from mocap_fit.geometry.quaternion import quat_to_matrix
    from mocap_fit.model.body import BodyModel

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
    trial = _check_plates_under_feet(out, truth, model, np.ones(truth.grf.shape[:2], bool), 0.0)
    ratio = int(round(trial.force_plates[0].analog_rate / trial.rate))
    for k, p in enumerate(trial.force_plates):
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


def test_simulated_cmj_stands_on_its_plates(tmp_path):
    """`mocap-fit simulate cmj`: both feet stay where they stand (to rounding) until take-off and
    from the landing on; the flight keeps H = 0 (1e-7) and a ballistic CM, and closes on the
    planted pose the landing starts from (the motion is symmetric about the apex to 1e-8 m);
    every loaded frame's centre of pressure lies between the foot's heel and toe markers; the
    plates' force falls to zero continuously at take-off and rises from zero at the landing;
    the plates in the file carry the truth's loads; and the truth's rates agree with central
    differences of its samples, and the plates' wrench with M dv_c/dt + M g and dH/dt."""
    from mocap_fit.geometry.quaternion import quat_to_matrix
    from mocap_fit.model.body import BodyModel
    from mocap_fit.simulate.cmj import CmjPlan

    out = tmp_path / "cmj.c3d"
    res = CliRunner().invoke(main, ["simulate", "cmj", "--out", str(out), "--seed", "1"])
    assert res.exit_code == 0, res.output
    truth = Truth14.load(tmp_path / "cmj_truth.npz")
    model = BodyModel.from_json(tmp_path / "cmj_model.json")
    plan = CmjPlan()
    t = truth.time
    flight = truth.phase == 1
    assert t[flight][0] == pytest.approx(plan.takeoff)
    assert t[flight][-1] == pytest.approx(plan.landing - 1 / plan.rate)
    R = quat_to_matrix(truth.q)
    for k, foot in enumerate(("foot_l", "foot_r")):
        i = model.names.index(foot)
        assert np.abs(truth.r[~flight, i] - truth.r[0, i]).max() < 1e-12
        assert np.abs(R[~flight, i] - R[0, i]).max() < 1e-12
        assert truth.r[flight, i, 2].max() - truth.r[0, i, 2] > 0.05  # off the floor (7 cm)
        assert list(truth.plate_segment)[k] == i
    assert np.abs(truth.H[flight]).max() < 1e-7
    assert np.abs(truth.com_acc[flight] - G).max() < 1e-6
    back = len(t) - 1 - np.arange(len(t))  # the landing is the take-off run backwards
    assert np.abs(truth.r - truth.r[back]).max() < 1e-8
    assert np.abs(truth.v + truth.v[back]).max() < 1e-7
    weight = model.masses.sum() * 9.80665
    fz = truth.grf[..., 2].sum(axis=1)
    assert fz.min() > -1e-3 and fz.max() > 2.0 * weight
    # continuous: it falls to zero along a line over the last 25 ms before take-off (0.25 body
    # weights a 5 ms frame) and rises so after the landing; no frame changes by more (a step
    # would be the push-off's 1.9)
    i0, i1 = np.flatnonzero(flight)[[0, -1]]
    assert fz[i0 - 1] < 0.26 * weight and fz[i1 + 1] < 0.26 * weight
    assert np.abs(np.diff(fz)).max() < 0.26 * weight
    # over the tool's load threshold, within 1 cm of the heel marker's line at most
    _check_plates_under_feet(out, truth, model, truth.grf[..., 2] > 20.0, 0.01)
    # fourth-order central differences (the legs stop their take-off extension at up to 220
    # rad/s² at the knees: a second-order one's own error is 0.8 % at the apex), which reach
    # across take-off and landing within two frames of them
    inner = np.zeros(len(t), dtype=bool)
    inner[2:-2] = True
    inner[i0 - 2:i0 + 3] = inner[i1 - 1:i1 + 4] = False
    h = t[1] - t[0]

    def close(rate, sampled):
        d = np.zeros_like(sampled)
        d[2:-2] = (sampled[:-4] - 8 * sampled[1:-3] + 8 * sampled[3:-1] - sampled[4:]) / (12 * h)
        assert np.abs(d - rate)[inner].max() < 1e-3 * np.abs(rate).max()

    close(truth.v, truth.r)
    close(truth.acc, truth.v)
    close(truth.alpha, truth.w)
    ext = np.cross(np.nan_to_num(truth.cop) - truth.com[:, None], truth.grf).sum(axis=1)
    ext[:, 2] += truth.free.sum(axis=1)
    close(ext, truth.H)
    close(truth.grf.sum(axis=1) / model.masses.sum() + G, truth.com_vel)


def test_cmj_shape_is_its_least_squares_fit():
    """The countermovement jump's 16 shape coefficients (`cmj.SHAPE`) are a least-squares
    minimum of `cmj.shape_residuals`, and `cmj.fit_shape` reaches its cost (about 10 s).

    Not its coefficients: the minimum lies in a flat valley, where the rounding of another CPU
    leads Levenberg-Marquardt elsewhere along it. On an AMD EPYC with AVX-512 (2026-12-24),
    `fit_shape` stops 3.8 from `SHAPE` in one coefficient, at a cost of 88.52688 against
    `SHAPE`'s 88.52473; started from `SHAPE` it lowers the cost by 1e-10 of itself. On the
    machine that found `SHAPE` the two were equal to their 6 printed decimals."""
    from scipy.optimize import least_squares

    from mocap_fit.simulate.body14 import make_body
    from mocap_fit.simulate.cmj import SHAPE, fit_shape, shape_residuals

    body = make_body(medial=True)
    res = shape_residuals(body)

    def cost(beta):
        return 0.5 * float(np.sum(res(np.ravel(beta)) ** 2))

    c = cost(SHAPE)
    assert cost(fit_shape(body)) == pytest.approx(c, rel=1e-4)
    again = least_squares(res, SHAPE.ravel(), method="lm", max_nfev=3000, diff_step=1e-4)
    assert again.cost > c * (1 - 1e-8)  # no lower cost near SHAPE: a minimum


def test_bundled_cmj_is_its_simulation(tmp_path):
    """`sample_trials/cmj.c3d` (what `make demo` fits) and its truth are what
    `mocap-fit simulate cmj --seed 14` writes."""
    out = tmp_path / "cmj.c3d"
    res = CliRunner().invoke(main, ["simulate", "cmj", "--out", str(out), "--seed", "14"])
    assert res.exit_code == 0, res.output
    ours, bundled = load_trial(out), load_trial(SAMPLES / "cmj.c3d")
    assert ours.labels == bundled.labels
    assert np.array_equal(np.isnan(ours.markers), np.isnan(bundled.markers))
    assert np.nanmax(np.abs(ours.markers - bundled.markers)) < 1e-6
    a, b = Truth14.load(tmp_path / "cmj_truth.npz"), Truth14.load(SAMPLES / "cmj_truth.npz")
    # to 1e-7 of each one's peak: another CPU's rounding (its BLAS and SIMD paths) through the
    # take-off's solve and the flight's adaptive integration moves them by 3e-9 (r, q) to 3e-8
    # (the joint moments) of their peaks (AMD EPYC with AVX-512, 2026-12-24); on the machine
    # that wrote the bundled files they are equal to 1e-9
    for name in ("r", "q", "grf", "joint_moment"):
        x, y = getattr(a, name), getattr(b, name)
        assert np.nanmax(np.abs(x - y)) < 1e-7 * np.nanmax(np.abs(y)), name
        assert np.array_equal(np.isnan(x), np.isnan(y)), name
