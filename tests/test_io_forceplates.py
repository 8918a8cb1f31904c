"""Force plates: GRF, COP and free moment in the lab frame, against physics and ezc3d."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import C3D_DIR

from mocap_fit.io import load_trial

G = 9.80665


def test_standing_subject_weight_on_two_plates():
    trial = load_trial(C3D_DIR / "btk/PiG_Calibration-FlatFoot-Full.c3d")
    assert trial.subject["Bodymass"] == pytest.approx(47.5)
    total = sum(p.force_pt[:, 2] for p in trial.force_plates)
    assert len(trial.force_plates) == 2
    assert np.mean(total) == pytest.approx(47.5 * G, rel=0.05)  # 466 N
    assert total.shape == (trial.n_frames,)


@pytest.mark.parametrize("name", ["pycgm/Movement_trial.c3d", "btk/PiG_Motion-FlatFoot-Full.c3d"])
def test_cop_inside_plate_when_loaded(name):
    trial = load_trial(C3D_DIR / name)
    assert trial.force_plates
    n_loaded = 0
    for p in trial.force_plates:
        loaded = p.force[:, 2] > 50.0
        if not loaded.any():
            continue
        n_loaded += 1
        lo = p.corners.min(axis=0) - 0.02
        hi = p.corners.max(axis=0) + 0.02
        cop = p.cop[loaded]
        inside = ((cop[:, :2] >= lo[:2]) & (cop[:, :2] <= hi[:2])).all(axis=1)
        assert inside.mean() >= 0.95, (p.index, inside.mean())
        # the COP lies on the plate surface
        assert np.allclose(cop[:, 2], p.corners[:, 2].mean(), atol=0.01)
        # unloaded: COP is NaN
        assert np.isnan(p.cop[p.force[:, 2] < p.threshold_n]).all()
    assert n_loaded >= 2


@pytest.mark.parametrize("name", ["pycgm/Movement_trial.c3d", "btk/PiG_Motion-FlatFoot-Full.c3d",
                                  "c3d-org/sample00/Sample_Jump2.c3d"])
def test_plates_agree_with_ezc3d(name):
    ezc3d = pytest.importorskip("ezc3d")
    trial = load_trial(C3D_DIR / name)
    c = ezc3d.c3d(str(C3D_DIR / name), extract_forceplat_data=True)
    for p, ref in zip(trial.force_plates, c["data"]["platform"], strict=True):
        loaded = p.force[:, 2] > 50.0
        force = ref["force"].T
        cop = ref["center_of_pressure"].T * 1e-3
        tz = ref["Tz"].T * 1e-3
        assert np.allclose(p.force, force, atol=1e-4)
        assert np.abs(p.cop[loaded] - cop[loaded]).max() < 1e-6
        assert np.abs(p.free_moment[loaded] - tz[loaded]).max() < 1e-6


def test_point_rate_resampling_is_block_mean():
    trial = load_trial(C3D_DIR / "pycgm/Movement_trial.c3d")
    p = trial.force_plates[0]
    ratio = round(p.analog_rate / trial.rate)
    n = trial.n_frames
    assert p.force_pt.shape == (n, 3)
    assert np.allclose(p.force_pt, p.force[: n * ratio].reshape(n, ratio, 3).mean(axis=1))


def test_type4_calibration_matrix_matches_type2_recording():
    # sample10 holds the same trial stored with type-2 and type-4 plates
    t2 = load_trial(C3D_DIR / "c3d-org/sample10/type-2a.c3d")
    t4 = load_trial(C3D_DIR / "c3d-org/sample10/type-4a.c3d")
    for a, b in zip(t2.force_plates, t4.force_plates, strict=True):
        assert a.type == 2 and b.type == 4
        peak = np.abs(a.force).max()
        assert np.abs(a.force - b.force).max() < 0.01 * peak


def test_simulated_plates_agree_with_ezc3d(tmp_path):
    """Our simulator writes moments in N·mm as Vicon does, so ezc3d reads the COPs we read."""
    ezc3d = pytest.importorskip("ezc3d")
    from mocap_fit.simulate import simulate

    simulate("jump", tmp_path / "jump.c3d", seed=3)
    trial = load_trial(tmp_path / "jump.c3d")
    assert set(trial.analog_units[3:6]) == {"Nmm"}
    c = ezc3d.c3d(str(tmp_path / "jump.c3d"), extract_forceplat_data=True)
    truth = np.load(tmp_path / "jump_truth.npz")
    assert len(trial.force_plates) == 2
    for k, (p, ref) in enumerate(zip(trial.force_plates, c["data"]["platform"], strict=True)):
        loaded = p.force[:, 2] > 50.0
        assert loaded.sum() > 1000
        cop = ref["center_of_pressure"].T * 1e-3
        assert np.allclose(p.force, ref["force"].T, atol=1e-3)
        assert np.abs(p.cop[loaded] - cop[loaded]).max() < 1e-6
        # and both are the simulator's true COP (float32 storage: well under 0.1 mm)
        ratio = round(p.analog_rate / trial.rate)
        at_frames, true_cop = p.cop[::ratio], truth["cop"][:, k]
        n = min(len(at_frames), len(true_cop))
        ok = loaded[::ratio][:n] & np.isfinite(true_cop[:n]).all(axis=1)
        assert ok.sum() > 300
        assert np.abs(at_frames[:n][ok, :2] - true_cop[:n][ok, :2]).max() < 1e-4
