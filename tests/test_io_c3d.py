"""C3D reading against the public corpus in tests/data/c3d (MANIFEST.md)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import C3D_DIR, manifest_rows

from mocap_fit.errors import InputError
from mocap_fit.io import load_trial
from mocap_fit.io.c3d_raw import read_raw, read_with_c3d_package

ROWS = manifest_rows()
VALID = [r for r in ROWS if r["valid"]]
INVALID = [r for r in ROWS if not r["valid"]]


def test_manifest_is_complete():
    assert len(VALID) >= 35 and len(INVALID) == 3


@pytest.mark.parametrize("row", VALID, ids=[r["file"] for r in VALID])
def test_valid_file_loads_with_manifest_counts(row):
    trial = load_trial(C3D_DIR / row["file"])
    assert trial.n_frames == row["frames"]
    # POINT:USED counts markers and model outputs (angles, forces, ...) together.
    assert trial.n_markers + len(trial.model_outputs) == row["points"]
    assert trial.rate == pytest.approx(row["rate"], rel=1e-5)
    assert len(trial.analog_labels) == row["analog"]
    if row["plate_types"] is not None:
        assert [p.type for p in trial.force_plates] == row["plate_types"]
    assert len(set(trial.labels)) == len(trial.labels)
    assert trial.markers.shape == (row["frames"], trial.n_markers, 3)
    # a sample is missing in all three coordinates or none
    finite = np.isfinite(trial.markers)
    assert (finite.all(axis=-1) == finite.any(axis=-1)).all()


@pytest.mark.parametrize("row", INVALID, ids=[r["file"] for r in INVALID])
def test_invalid_file_gives_clear_error(row):
    with pytest.raises(InputError) as info:
        load_trial(C3D_DIR / row["file"])
    msg = str(info.value)
    assert row["file"].split("/")[-1] in msg and "\n" not in msg


def test_units_converted_to_metres():
    mm = load_trial(C3D_DIR / "pycgm/Static_trial.c3d")
    m = load_trial(C3D_DIR / "kineticstoolkit/kinematics_tennis_serve.c3d")
    for trial in (mm, m):
        height = np.nanmax(trial.markers[..., 2]) - np.nanmin(trial.markers[..., 2])
        assert 1.0 < height < 2.5  # a person, in metres
    assert mm.units_stored == "mm" and m.units_stored == "m"


def test_duplicate_labels_made_unique_with_warning():
    trial = load_trial(C3D_DIR / "kineticstoolkit/duplicate_labels.c3d")
    assert len(set(trial.labels)) == trial.n_markers == 48
    assert any("duplicate marker labels" in w for w in trial.warnings)


def test_missing_points_are_nan_not_stale_values():
    path = C3D_DIR / "pycgm/Movement_trial.c3d"
    raw = read_raw(path)
    trial = load_trial(path)
    raw_labels = list(raw.get("POINT:LABELS")) + list(raw.get("POINT:LABELS2") or [])
    resid_missing = raw.points[..., 3] < 0
    cols = [raw_labels.index(lab) for lab in trial.labels]
    assert resid_missing[:, cols].any()
    missing = ~np.isfinite(trial.markers[..., 0])
    assert (missing == resid_missing[:, cols]).all()
    # where the file marks a sample missing, its stored x, y, z are not used
    stale = raw.points[..., :3][:, cols][resid_missing[:, cols]]
    assert np.isfinite(stale).all()


def test_subject_parameters_from_processing():
    trial = load_trial(C3D_DIR / "pycgm/Static_trial.c3d")
    assert trial.subject["Bodymass"] == pytest.approx(85.0)
    assert trial.subject["Height"] == pytest.approx(1.679)
    assert 0.5 < trial.subject["LeftLegLength"] < 1.2  # mm converted to m
    btk = load_trial(C3D_DIR / "btk/PiG_Calibration-FlatFoot-Full.c3d")
    assert btk.subject["Bodymass"] == pytest.approx(47.5)
    assert any("repeated parameters" in w for w in btk.warnings)


GROUPS = {
    "sample01": ["Eb015pi.c3d", "Eb015pr.c3d", "Eb015si.c3d", "Eb015sr.c3d", "Eb015vi.c3d",
                 "Eb015vr.c3d"],
    "sample02": ["DEC_INT.C3D", "Dec_real.c3d", "pc_int.c3d", "pc_real.c3d", "sgi_int.c3d",
                 "sgi_real.c3d"],
}


@pytest.mark.parametrize("group", sorted(GROUPS))
def test_same_recording_in_every_storage_and_byte_order(group):
    files = [C3D_DIR / "c3d-org" / group / f for f in GROUPS[group]]
    trials = [load_trial(f) for f in files]
    steps = [abs(float(np.asarray(read_raw(f).get("POINT:SCALE")).ravel()[0])) for f in files]
    step_m = max(s for s, f in zip(steps, files, strict=True) if "int" in f.name.lower()
                 or f.name[-5] == "i") * 1e-3
    ref = trials[0]
    for t in trials[1:]:
        assert t.labels == ref.labels
        assert t.n_frames == ref.n_frames
        assert (np.isnan(t.markers) == np.isnan(ref.markers)).all()
        diff = np.nanmax(np.abs(t.markers - ref.markers))
        assert diff <= step_m + 1e-6, (t.source, diff, step_m)
        assert np.allclose(t.analog, ref.analog, atol=1e-3 * np.abs(ref.analog).max())


@pytest.mark.parametrize("name", ["c3d-org/sample01/Eb015pi.c3d", "c3d-org/sample01/Eb015sr.c3d",
                                  "pycgm/Movement_trial.c3d", "kineticstoolkit/many_analogs.c3d"])
def test_own_parser_agrees_with_c3d_package(name):
    ours = read_raw(C3D_DIR / name)
    pkg = read_with_c3d_package(C3D_DIR / name)
    valid = ours.points[..., 3] >= 0
    assert (valid == (pkg.points[..., 3] >= 0)).all()
    scale = abs(float(np.asarray(ours.get("POINT:SCALE")).ravel()[0]))
    d = np.abs(ours.points[..., :3] - pkg.points[..., :3])[valid]
    assert d.max() <= 1e-6 * np.abs(ours.points[..., :3][valid]).max() + 1e-3 * scale


def test_y_up_file_is_rotated_to_z_up():
    trial = load_trial(C3D_DIR / "kineticstoolkit/many_analogs.c3d")
    assert trial.vertical_axis == "y"
    as_z = load_trial(C3D_DIR / "kineticstoolkit/many_analogs.c3d", vertical="z")
    # the rotation (x, y, z) -> (x, -z, y)
    assert np.allclose(trial.markers[..., 2], as_z.markers[..., 1], equal_nan=True)
    assert np.allclose(trial.markers[..., 1], -as_z.markers[..., 2], equal_nan=True)


UNIT_SPELLINGS = [("mm", 1e-3), ("MM", 1e-3), (" mm ", 1e-3), ("millimeters", 1e-3),
                  ("Millimetres", 1e-3), ("milli", 1e-3), ("cm", 1e-2), ("centim", 1e-2),
                  ("m", 1.0), ("mete", 1.0), ("meters", 1.0), ("metres", 1.0), (["mm"], 1e-3),
                  (["m"], 1.0)]


@pytest.mark.parametrize("spelling,scale", UNIT_SPELLINGS)
def test_point_units_spellings_against_ezc3d(tmp_path, spelling, scale):
    """Every POINT:UNITS spelling ezc3d or BTK reads: ours (m) equal ezc3d's stored numbers
    times the unit."""
    import ezc3d

    from mocap_fit.io.c3d_writer import write_c3d
    from mocap_fit.trial import Trial

    rng = np.random.default_rng(0)
    x = rng.uniform(-1.0, 2.0, (20, 3, 3))
    path = tmp_path / "u.c3d"
    write_c3d(path, Trial(labels=["A", "B", "C"], rate=100.0, markers=x), point_units=spelling)
    ours = load_trial(path)
    ez = ezc3d.c3d(str(path))["data"]["points"][:3]  # (3, points, frames), as stored
    assert np.allclose(ours.markers, np.transpose(ez, (2, 1, 0)) * scale, rtol=0, atol=1e-9)
    assert np.allclose(ours.markers, x, atol=2e-3 * max(scale, 1e-3))


def test_zeros_are_missing_in_c3d_and_csv(tmp_path):
    from mocap_fit.io.c3d_writer import write_c3d
    from mocap_fit.io.tables import write_wide_csv
    from mocap_fit.trial import Trial

    x = np.ones((10, 2, 3))
    x[3:6, 1] = 0.0  # three samples written as (0, 0, 0), the way several systems mark a gap
    for path in (tmp_path / "z.c3d", tmp_path / "z.csv"):
        if path.suffix == ".c3d":
            write_c3d(path, Trial(labels=["A", "B"], rate=100.0, markers=x))
        else:
            write_wide_csv(path, ["A", "B"], x, 100.0)
        t = load_trial(path)
        assert np.isnan(t.markers[3:6, 1]).all() and np.isfinite(t.markers[:3]).all()
        assert any("3 marker samples" in w and "(0, 0, 0)" in w for w in t.warnings)
