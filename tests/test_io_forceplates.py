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


@pytest.mark.parametrize("name", ["type-2a.c3d", "type-4a.c3d", "TYPE-2.C3D", "TYPE-4.C3D"])
def test_zero_baseline_of_sample10(name):
    """sample10 stores FORCE_PLATFORM:ZERO = (1, 10): the C3D specification's baseline, the mean
    of each plate channel over those (unloaded) frames, is subtracted; ezc3d does not subtract
    it. So ours is ezc3d's minus ezc3d's mean over frames 1-10, to rounding where the plate is
    flat (type-2a/4a) and to 0.05 % of the peak where its corners tilt it by 1.6 mm (TYPE-2/4:
    the two normals differ by 3 mrad). And the frames where nobody stands on a plate read zero
    (measured: 0.15 N at most, against 6.4 N without the baseline; TYPE-2/4 0.04 against
    0.33 N)."""
    ezc3d = pytest.importorskip("ezc3d")
    path = C3D_DIR / "c3d-org/sample10" / name
    trial = load_trial(path)
    c = ezc3d.c3d(str(path), extract_forceplat_data=True)
    assert list(c["parameters"]["FORCE_PLATFORM"]["ZERO"]["value"]) == [1, 10]
    flat = name.islower()
    for p, ref in zip(trial.force_plates, c["data"]["platform"], strict=True):
        ratio = round(p.analog_rate / trial.rate)
        theirs = ref["force"].T
        base = theirs[: 10 * ratio].mean(axis=0)
        peak = np.abs(p.force).max()
        tol = 1e-4 if flat else 5e-4 * peak
        assert np.abs(p.force - (theirs - base)).max() < tol
        assert np.abs(base).max() > (5.0 if flat else 0.3)  # the baseline is there to remove
        quiet = np.abs(theirs[:, 2] - base[2]) < 0.01 * peak  # nobody on the plate
        assert quiet.mean() > 0.7
        assert np.abs(p.force[quiet].mean(axis=0)).max() < (0.2 if flat else 0.06)
        assert np.abs(theirs[quiet].mean(axis=0)).max() > (5.0 if flat else 0.2)


def test_zero_range_on_a_loaded_plate_is_not_used(monkeypatch):
    """A ZERO range where the plate carries a load is not a baseline (the specification: the
    plates must be unloaded there): it is ignored, with a warning that names the parameter and
    the plate. sample10's type-2a read with ZERO moved onto frames in which the subject stands on
    plate 1; (0, 10) reads as (1, 10) and (0, 0) subtracts nothing."""
    from mocap_fit.io import c3d_reader

    path = C3D_DIR / "c3d-org/sample10/type-2a.c3d"
    real = c3d_reader.read_raw_c3d

    def with_zero(first, last):
        def read(p):
            raw = real(p)
            raw.params["FORCE_PLATFORM"]["ZERO"] = np.array([first, last])
            return raw
        monkeypatch.setattr(c3d_reader, "read_raw_c3d", read)
        return load_trial(path)

    plain = with_zero(0, 0)
    assert plain.first_frame == 1
    fz = plain.force_plates[0].force_pt[:, 2]
    on = int(np.flatnonzero(fz > 300.0)[0]) + 1  # 1-based frame numbers
    loaded = with_zero(on, on + 4)
    assert any(w.startswith(f"FORCE_PLATFORM:ZERO frames {on}-{on + 4}: plate 1 is loaded "
                            "there") for w in loaded.warnings), loaded.warnings
    assert np.array_equal(loaded.force_plates[0].force, plain.force_plates[0].force)
    first10 = with_zero(1, 10)
    assert not [w for w in first10.warnings if "ZERO" in w]
    base = plain.force_plates[0].force[:10 * 16].mean(axis=0)  # 960 Hz analog, 60 Hz frames
    assert np.allclose(first10.force_plates[0].force, plain.force_plates[0].force - base,
                       atol=1e-6) and np.abs(base).max() > 5.0
    assert np.array_equal(with_zero(0, 10).force_plates[0].force, first10.force_plates[0].force)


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
