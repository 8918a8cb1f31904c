"""Stage 2 (velocities) and whole fits against ground truth: three-link, 14-segment flight, jump."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_fit.fit.kinematics import angular_momentum
from mocap_fit.pipeline import fit_trial
from mocap_fit.simulate import body14, physics, planar3
from mocap_fit.trial import Trial


def _omega_rmse(state, truth):
    return float(np.sqrt(np.nanmean((state.w - truth.w) ** 2)))


def _h_error(res, state, truth):
    h = angular_momentum(res.problem, state.R, state.r, state.w, state.v)
    return float(np.nanmax(np.linalg.norm(h - truth.H, axis=-1)))


@pytest.fixture(scope="module")
def three_link():
    truth = planar3.simulate()
    trial = planar3.noisy_trial(truth)
    model = planar3.model()
    fits = {m: fit_trial(trial, model=model, method=m, flight=[(0.0, 1.0)])
            for m in ("paper", "exact")}
    return truth, fits


@pytest.fixture(scope="module")
def flight14():
    body = body14.make_body()
    truth = physics.flight(body, duration=0.6, rate=200.0, seed=3)
    from mocap_fit.geometry.quaternion import quat_to_matrix
    from mocap_fit.simulate import _measure

    labels, x = body14.markers_from_poses(body.model, quat_to_matrix(truth.q), truth.r)
    xm = _measure(labels, x, np.random.default_rng(3))
    trial = Trial(labels=labels, rate=200.0, markers=xm, subject=body.subject)
    fits = {m: fit_trial(trial, model=body.model, method=m, flight=[(0.0, 0.6)])
            for m in ("exact",)}
    return truth, fits


def test_paper_method_meets_paper_figures(three_link):
    _, fits = three_link
    s = fits["paper"].summary()["after"]
    assert s["joint_gap_velocity_max_m_s"] < 0.02
    assert s["L_max_kg_m_s"] < 1e-11
    assert s["H_max_kg_m2_s"] < 5e-2
    assert s["joint_gap_max_m"] < 1e-12 and s["P_max_m"] < 1e-12


def _exact_checks(res):
    s = res.summary()["after"]
    assert s["joint_gap_max_m"] < 1e-9
    assert s["joint_gap_velocity_max_m_s"] < 1e-9
    assert s["P_max_m"] < 1e-9
    l_scale = np.nanmax(np.linalg.norm(res.ref_L, axis=-1))
    h_scale = np.nanmax(np.linalg.norm(res.ref_H, axis=-1))
    assert s["L_max_kg_m_s"] < 1e-9 * l_scale
    assert s["H_max_kg_m2_s"] < 1e-9 * max(h_scale, 1.0)


def test_exact_method_three_link(three_link):
    _exact_checks(three_link[1]["exact"])


def test_exact_method_14_segment_flight(flight14):
    _exact_checks(flight14[1]["exact"])


def test_exact_beats_differentiated_independent_fit(three_link, flight14):
    for truth, fits in (three_link, flight14):
        res = fits["exact"]
        assert _omega_rmse(res.after, truth) < _omega_rmse(res.before, truth)
        assert _h_error(res, res.after, truth) < _h_error(res, res.before, truth)


def test_paper_method_against_truth(three_link):
    truth, fits = three_link
    res = fits["paper"]
    # the whole-body angular momentum error falls by more than an order of magnitude
    assert _h_error(res, res.after, truth) < 0.1 * _h_error(res, res.before, truth)
    # (its angular-velocity RMSE on this trial is *worse* than the independent fit's: the
    # penalty alternation stops far from the joint optimum; see the README's reproduction notes)


def test_kinetic_metric_also_exact(three_link):
    truth = planar3.simulate()
    trial = planar3.noisy_trial(truth)
    res = fit_trial(trial, model=planar3.model(), method="exact", metric="kinetic",
                    flight=[(0.0, 1.0)])
    _exact_checks(res)


@pytest.fixture(scope="module")
def jump():
    body = body14.make_body()
    truth, plates = physics.jump(body, physics.JumpPlan(rate=100.0, analog_ratio=10,
                                                        stance=0.3, rest=0.1), seed=1)
    return body, truth, plates


def test_jump_ground_truth_physics(jump):
    body, truth, plates = jump
    m = body.model.masses
    flight = truth.phase == 1
    assert flight.sum() / 100.0 >= 0.4
    h0 = truth.H[flight][0]
    assert np.abs(truth.H[flight] - h0).max() < 1e-9 * np.linalg.norm(h0)
    t = truth.time[flight]
    c = truth.com[flight]
    parabola = c[0] + truth.com_vel[flight][0] * (t - t[0])[:, None] + 0.5 * physics.G * (
        t - t[0])[:, None] ** 2
    assert np.abs(c - parabola).max() < 1e-9
    total = truth.grf.sum(axis=1)
    contact = ~flight
    assert np.abs(total[contact] - m.sum() * (truth.com_acc[contact] - physics.G)).max() < 1e-6
    assert np.abs(total[flight]).max() == 0.0
    assert np.allclose(np.einsum("n,tna->ta", m, truth.r) / m.sum(), truth.com, atol=1e-12)


def test_jump_fit_follows_the_impulse(tmp_path, jump):
    from mocap_fit.simulate import _measure, _plates_to_analog

    body, truth, plates = jump
    from mocap_fit.geometry.quaternion import quat_to_matrix
    from mocap_fit.io import load_trial
    from mocap_fit.io.c3d_writer import write_c3d

    labels, x = body14.markers_from_poses(body.model, quat_to_matrix(truth.q), truth.r)
    trial = Trial(labels=labels, rate=100.0, markers=_measure(labels, x,
                                                             np.random.default_rng(2)),
                  subject={"Bodymass": body.model.mass, **body.subject})
    analog, al, au, specs = _plates_to_analog(plates, trial.n_frames, 10)
    trial.analog, trial.analog_labels, trial.analog_units = analog, al, au
    trial.analog_rate = 1000.0
    path = tmp_path / "jump.c3d"
    write_c3d(path, trial, plates=specs)
    res = fit_trial(load_trial(path), model=body.model, method="exact")
    assert res.reference_source == "plates"
    kinds = {p.kind for p in res.phases}
    assert kinds == {"contact", "flight"}
    # the force-implied CM and momentum references follow the true motion
    assert np.nanmax(np.linalg.norm(res.ref_com - truth.com, axis=-1)) < 0.005
    assert np.nanmax(np.linalg.norm(res.ref_H - truth.H, axis=-1)) < 1.0
    s = res.summary()["after"]
    assert s["P_max_m"] < 1e-9 and s["L_max_kg_m_s"] < 1e-9 * 75 * 3
    # H* is met in flight (exact there); on the plates it is not imposed (its lever arm about
    # the model's CM is uncertain: issue 26), so its residual there is what the data says
    h = res.residuals(res.after)["H"]
    fl = np.zeros(len(h), dtype=bool)
    for p in res.phases:
        fl[p.start:p.stop] = p.kind == "flight"
    fl &= res.mom_valid
    assert fl.sum() > 20
    assert np.nanmax(h[fl]) < 1e-9 * 100  # conserved, at rounding level
    assert np.abs(res.ref_H[fl] - truth.H[fl]).max() < 0.5  # and near the true H
    assert np.nanmax(h) < 1.5  # on the plates: the plates' H* against the fitted H
    # and the fit recovers the truth better than the independent fit
    assert _omega_rmse(res.after, truth) < _omega_rmse(res.before, truth)
    com_after = np.einsum("n,tna->ta", body.model.masses, res.after.r) / body.model.mass
    assert np.abs(com_after - truth.com).max() < 0.005


def test_paper_command_table(tmp_path):
    from click.testing import CliRunner

    from mocap_fit.cli import main

    out = tmp_path / "paper"
    res = CliRunner().invoke(main, ["paper", "--out", str(out)])
    assert res.exit_code == 0, res.output
    import re

    cells = [[c.strip() for c in re.split(r"(?<!\\)\|", ln)[1:-1]]
             for ln in res.output.splitlines() if ln.startswith("| max")]
    lines = {row[0]: row[1:] for row in cells}
    limits = {"max joint gap \\|Δr\\| (m)": 1e-13, "max gap velocity \\|Δv\\| (m/s)": 0.02,
              "max \\|P\\| (m)": 1e-15, "max \\|ΔL\\| (kg m/s)": 1e-11,
              "max \\|ΔH\\| (kg m²/s)": 5e-2}
    for name, limit in limits.items():
        reported, before, paper_m, exact_m = lines[name]
        assert float(paper_m) < max(limit, 1e-15)  # the paper's figures are met
        # and beaten by the exact method (or both at rounding level)
        assert float(exact_m) <= float(paper_m) or float(exact_m) < 1e-15
    assert (out / "paper.md").exists() and (out / "single_frame.csv").exists()
    for png in ("single_frame_convergence.png", "single_frame_configuration.png",
                "trial_joint_gaps_paper.png", "trial_momentum_exact.png"):
        assert (out / "plots" / png).exists()


def test_numpy_savitzky_golay_equals_scipy():
    """The start-up-cheap numpy filter is scipy's savgol_filter (mode "interp")."""
    from scipy.signal import savgol_filter

    from mocap_fit.fit.savgol import savgol

    rng = np.random.default_rng(0)
    for n, w, order, deriv in [(5, 5, 3, 1), (12, 7, 2, 0), (40, 11, 3, 2), (301, 21, 3, 1),
                               (8, 7, 3, 1)]:
        x = rng.standard_normal((n, 3, 4))
        ours = savgol(x, w, order, deriv, 0.01)
        ref = savgol_filter(x, w, order, deriv=deriv, delta=0.01, axis=0, mode="interp")
        assert np.allclose(ours, ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())


def test_savitzky_golay_cutoff_against_scipy():
    """savgol_cutoff_hz is where scipy's own frequency response of the Savitzky-Golay first
    derivative (savgol_coeffs, freqz) falls to 1/√2 of an exact derivative's gain 2π f."""
    from scipy.signal import freqz, savgol_coeffs

    from mocap_fit.fit.savgol import savgol_cutoff_hz

    for window, rate in [(21, 200.0), (11, 100.0), (11, 200.0), (41, 200.0), (5, 50.0)]:
        fc = savgol_cutoff_hz(window, rate)
        taps = savgol_coeffs(window, 3, deriv=1, delta=1.0 / rate, use="dot")
        f = np.array([fc - 0.1, fc + 0.1])
        _, h = freqz(taps, worN=f, fs=rate)
        gain = np.abs(h) / (2 * np.pi * f)
        assert gain[0] > 1 / np.sqrt(2) > gain[1], (window, rate, fc, gain)


def test_chunks_of_a_long_trial_change_no_value(monkeypatch):
    """The independent fit and H (in chunks of frames) and the differentiation (in chunks of
    segments) give the same values whatever the chunk size (mocap_fit.fit.memory)."""
    from mocap_fit.fit import memory
    from mocap_fit.fit.independent import independent_fit
    from mocap_fit.fit.problem import build_problem
    from mocap_fit.fit.stage2 import differentiate
    from mocap_fit.geometry.quaternion import quat_to_matrix
    from mocap_fit.simulate.body14 import (
        make_body,
        markers_from_poses,
        random_motion,
        trial_from_markers,
    )

    body = make_body()
    R, r = random_motion(body, 700, rate=100.0, seed=5)
    labels, x = markers_from_poses(body.model, R, r)
    x[100:140, 3] = np.nan  # a gap: segments with different missing stretches
    x[300:302] = np.nan
    trial = trial_from_markers({lab: x[:, i] for i, lab in enumerate(labels)}, 100.0,
                               body.subject)
    prob = build_problem(body.model, trial)
    results = []
    for budget in (1 << 40, 1):  # one chunk; chunks of 256 frames and of one segment
        monkeypatch.setattr(memory, "CHUNK_BYTES", budget)
        ind = independent_fit(prob)
        results.append((ind, differentiate(ind.q_init, ind.r_init, 100.0)))
    (a, (wa, va)), (b, (wb, vb)) = results
    h = []
    for budget in (1 << 40, 1):
        monkeypatch.setattr(memory, "CHUNK_BYTES", budget)
        h.append(angular_momentum(prob, quat_to_matrix(a.q_init), a.r_init, wa, va))
    assert np.array_equal(h[0], h[1], equal_nan=True)
    for name in ("q", "r", "determined", "roll_from_reference", "q_init", "r_init"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    assert np.array_equal(np.isnan(wa), np.isnan(wb))
    assert np.allclose(wa, wb, rtol=0, atol=1e-12, equal_nan=True)
    assert np.allclose(va, vb, rtol=0, atol=1e-12, equal_nan=True)


def test_world_inertia_is_the_matrix_product_bit_for_bit():
    """R J Rᵀ with principal-axis J (columns scaled, one product less) gives the numbers of the
    two matrix products, NaN where R is undetermined; a J with products of inertia takes them."""
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    from mocap_fit.fit.kinematics import world_inertia

    n_f, n_s = 40, 14
    R = Rotation.random(n_f * n_s, random_state=3).as_matrix().reshape(n_f, n_s, 3, 3)
    R[5, 2] = np.nan
    J = np.zeros((n_s, 3, 3))
    J[:, [0, 1, 2], [0, 1, 2]] = np.random.default_rng(3).uniform(0.01, 1.0, (n_s, 3))

    def product(inertia):
        return np.matmul(np.matmul(R, inertia), np.swapaxes(R, -1, -2))

    assert np.array_equal(world_inertia(SimpleNamespace(inertia=J), R), product(J),
                          equal_nan=True)
    J[4, 0, 2] = J[4, 2, 0] = 0.02
    assert np.array_equal(world_inertia(SimpleNamespace(inertia=J), R), product(J),
                          equal_nan=True)
