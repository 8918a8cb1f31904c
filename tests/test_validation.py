"""Validation at the boundary: every bad number that comes in (file fields, table cells,
model.json, configuration, CLI options) gives exit 2 and one line naming the file or option, the
field and the value; implausible ones a warning; corrupt samples read as missing. Plus
property-based fuzzing of the table readers, model.json and the configuration."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mocap_fit.errors import InputError

SAMPLES = ROOT / "sample_trials"
FUZZ = settings(max_examples=120, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


def _cli(args, cwd):
    return subprocess.run([sys.executable, "-m", "mocap_fit", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd)


def _one_line_error(proc, *needles):
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])


HEADER = "frame,time,A_x,A_y,A_z,B_x,B_y,B_z,C_x,C_y,C_z\n"
ROWS = "".join(f"{i + 1},{i / 100},{0.1 * i},0,1,0,{0.1 * i},1,0,0,{1 + 0.01 * i}\n"
               for i in range(20))


@pytest.mark.parametrize("rate,needle", [("fast", "'fast' is not a number"),
                                         ("0", "possible range"), ("nan", "not finite"),
                                         ("inf", "not finite"), ("-100", "possible range")])
def test_csv_rate(tmp_path, rate, needle):
    p = tmp_path / "t.csv"
    p.write_text(f"# rate_hz: {rate}\n" + HEADER + ROWS)
    _one_line_error(_cli(["inspect", p], tmp_path), "t.csv", "rate_hz", needle)


def test_trc_rate_zero(tmp_path):
    p = tmp_path / "t.trc"
    p.write_text("PathFileType\t4\t(X/Y/Z)\tt.trc\nDataRate\tCameraRate\tNumFrames\tNumMarkers\t"
                 "Units\n0\t0\t2\t1\tmm\nFrame#\tTime\tA\t\t\n\t\tX1\tY1\tZ1\n\n1\t0\t1\t2\t3\n"
                 "2\t0.01\t1\t2\t3\n")
    _one_line_error(_cli(["inspect", p], tmp_path), "t.trc", "DataRate", "possible range")


@pytest.mark.parametrize("frame", ["inf", "1e308", "-inf"])
def test_vicon_csv_frame_numbers(tmp_path, frame):
    p = tmp_path / "v.csv"
    p.write_text("Trajectories\n100\n,,Sub:A,,\nFrame,Sub Frame,X,Y,Z\n,,mm,mm,mm\n"
                 f"{frame},0,1,2,3\n2,0,1,2,3\n")
    _one_line_error(_cli(["inspect", p], tmp_path), "v.csv", "first frame number")


def test_corrupt_coordinates_read_as_missing(tmp_path):
    from mocap_fit.io import load_trial

    p = tmp_path / "t.csv"
    bad = ROWS.replace("3,0.02,0.2,0,1", "3,0.02,1e308,0,1")
    p.write_text("# rate_hz: 100\n" + HEADER + bad)
    tr = load_trial(p)
    assert np.isnan(tr.markers[2, 0]).all() and np.isfinite(tr.markers[3, 0]).all()
    assert any("beyond 10000 m" in w for w in tr.warnings)


def _sim(tmp_path, kind="jump"):
    from mocap_fit.simulate import simulate

    simulate(kind, tmp_path / f"{kind}.c3d", seed=2)
    return tmp_path / f"{kind}.c3d", tmp_path / f"{kind}_model.json"


def test_non_finite_analog_is_missing_and_the_fit_goes_on(tmp_path):
    """-inf in the analog data (and so in a plate's force): read as missing, a warning, and the
    fit runs with no force-plate reference across those frames."""
    from mocap_fit.io import checked, load_trial
    from mocap_fit.pipeline import fit_trial

    c3d, model = _sim(tmp_path)
    tr = load_trial(c3d)
    tr.analog[500:510, 2] = -np.inf
    tr.force_plates[0].force[500:510, 2] = -np.inf
    tr.force_plates[0].force_pt[100:102, 2] = -np.inf
    tr.warnings = []
    tr = checked(tr)
    assert any("analog samples are not finite" in w for w in tr.warnings)
    assert np.isnan(tr.analog[500:510, 2]).all()
    assert np.isnan(tr.force_plates[0].force_pt[100:102, 2]).all()
    res = fit_trial(tr, model=model)
    s = res.summary()
    assert s["after"]["joint_gap_max_m"] < 1e-9
    assert not res.ref_valid[100:102].any()
    assert np.isfinite(res.after.w[5:-5]).all()


def _model_dict():
    return json.loads((SAMPLES / "flight_model.json").read_text())


def _set(d, path, value):
    cur = d
    for k in path[:-1]:
        cur = cur[k]
    cur[path[-1]] = value
    return d


@pytest.mark.parametrize("path,value,needle", [
    (("mass_kg",), "heavy", "mass_kg: 'heavy' is not a number"),
    (("mass_kg",), [70], "is not a number"),
    (("mass_kg",), 1e300, "possible range"),
    (("segments", 0, "mass_kg"), float("inf"), "not finite"),
    (("segments", 0, "name"), ["trunk"], "non-empty name"),
    (("segments",), 14, "segments must be a non-empty list"),
    (("segments", 0, "markers"), ["C7"], "markers must be an object"),
    (("segments", 0, "inertia_kg_m2"), [[1e30, 0, 0], [0, 1e30, 0], [0, 0, 1e30]],
     "beyond any human segment"),
    (("segments", 0, "inertia_kg_m2"), [[1.0, 0, 0], [0, 0.1, 0], [0, 0, 0.1]],
     "triangle inequality"),
    (("joints", 0, "in_parent"), [1e200, 0, 0], "beyond"),
    (("joints", 0, "name"), 3, "non-empty name"),
])
def test_model_json_fields(tmp_path, path, value, needle):
    d = _set(_model_dict(), path, value)
    p = tmp_path / "m.json"
    p.write_text(json.dumps(d))
    c3d, _ = _sim(tmp_path, "flight")
    _one_line_error(_cli([c3d, "--model", p, "--out", tmp_path / "o"], tmp_path), "m.json",
                    needle)
    assert not (tmp_path / "o").exists()


def test_model_without_markers(tmp_path):
    d = _model_dict()
    for s in d["segments"]:
        s["markers"] = {}
    p = tmp_path / "m.json"
    p.write_text(json.dumps(d))
    from mocap_fit.model import BodyModel

    with pytest.raises(InputError, match="no markers"):
        BodyModel.from_json(p)


@pytest.mark.parametrize("args,needle", [
    (["--mass", "1e300"], "--mass"), (["--mass", "-3"], "--mass"),
    (["--height", "nan"], "--height"),
    (["--subject", "LeftKneeWidth=-5"], "--subject: LeftKneeWidth"),
    (["--subject", "LeftKneeWidth=nan"], "--subject: LeftKneeWidth"),
    (["--flight", "0:inf"], "--flight"), (["--flight", "5:6"], "--flight"),
    (["--gravity", "98.1"], "--gravity"),
])
def test_cli_options(tmp_path, args, needle):
    c3d, _ = _sim(tmp_path, "flight")
    static = SAMPLES / "static.c3d"
    proc = _cli([c3d, "--static", static, "--sex", "male", "--out", tmp_path / "o", *args],
                tmp_path)
    _one_line_error(proc, needle)
    assert not (tmp_path / "o").exists()


def test_processing_parameter_beyond_possible(tmp_path):
    from mocap_fit.io import load_trial
    from mocap_fit.io.c3d_writer import write_c3d

    tr = load_trial(SAMPLES / "static.c3d")
    tr.subject["RightHandThickness"] = -1e35  # -1e38 mm as written by a broken exporter
    write_c3d(tmp_path / "s.c3d", tr)
    proc = _cli(["calibrate", tmp_path / "s.c3d", "--sex", "male", "-o", tmp_path / "m.json"],
                tmp_path)
    _one_line_error(proc, "s.c3d", "RightHandThickness", "possible range")


def test_implausible_measurement_warns(tmp_path):
    from mocap_fit.io import load_trial
    from mocap_fit.io.c3d_writer import write_c3d

    tr = load_trial(SAMPLES / "static.c3d")
    tr.subject["Bodymass"] = 7.5  # entered in tens of kg
    write_c3d(tmp_path / "s.c3d", tr)
    assert any(w.startswith("implausible value: Bodymass")
               for w in load_trial(tmp_path / "s.c3d").warnings)


def test_every_marker_missing(tmp_path):
    p = tmp_path / "t.csv"
    cells = ",".join([""] * 9)
    p.write_text("# rate_hz: 100\n" + HEADER + "".join(f"{i + 1},{i / 100},{cells}\n"
                                                       for i in range(10)))
    model = tmp_path / "m.json"
    d = _model_dict()
    d["segments"] = [d["segments"][0] | {"markers": {"A": [0, 0, 0.1], "B": [0, 0.1, 0],
                                                     "C": [0.1, 0, 0]}}]
    d["joints"] = []
    model.write_text(json.dumps(d))
    _one_line_error(_cli([p, "--model", model, "--out", tmp_path / "o"], tmp_path),
                    "every sample of the model's markers is missing")


def test_toml_error_is_one_line(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[segments.a]\nmarkers = [\n  'A',\n  'B'\n  oops\n]\n")
    proc = _cli(["calibrate", SAMPLES / "static.c3d", "--config", p, "-o", tmp_path / "m.json"],
                tmp_path)
    _one_line_error(proc, "c.toml", "not a valid TOML configuration")


# --- property-based ------------------------------------------------------------------------

CELL = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                 st.text(alphabet="0123456789.-+eE naif,\t\"", max_size=8),
                 st.sampled_from(["", "nan", "inf", "-inf", "1e308", "-1e308", "0", "x"]))


@FUZZ
@given(rate=CELL, cells=st.lists(CELL, min_size=1, max_size=30))
def test_fuzz_wide_csv(tmp_path, rate, cells):
    from mocap_fit.io import read_wide_csv

    rows = [cells[i:i + 5] + [""] * (5 - len(cells[i:i + 5])) for i in range(0, len(cells), 5)]
    text = f"# rate_hz: {rate}\nframe,time,A_x,A_y,A_z\n" + "".join(
        ",".join(r) + "\n" for r in rows)
    try:
        tr = read_wide_csv(tmp_path / "f.csv", text=text)
    except InputError as exc:
        assert "\n" not in str(exc)
        return
    assert np.isfinite(tr.rate) and tr.rate > 0
    assert not np.isinf(tr.markers).any()


@FUZZ
@given(rate=CELL, n=st.integers(0, 4), cells=st.lists(CELL, max_size=20))
def test_fuzz_trc(tmp_path, rate, n, cells):
    from mocap_fit.io import checked, read_trc

    text = ("PathFileType\t4\t(X/Y/Z)\tf.trc\nDataRate\tCameraRate\tNumFrames\tNumMarkers\t"
            f"Units\n{rate}\t{rate}\t2\t{n}\tmm\nFrame#\tTime\t"
            + "\t".join(f"M{k}\t\t" for k in range(n)) + "\n\n\n" + "\t".join(cells) + "\n")
    try:
        tr = checked(read_trc(tmp_path / "f.trc", text=text))
    except InputError as exc:
        assert "\n" not in str(exc)
        return
    assert np.isfinite(tr.rate) and tr.rate > 0


JSON_VALUE = st.recursive(
    st.one_of(st.none(), st.booleans(), st.floats(allow_nan=True), st.integers(), st.text(
        max_size=5)), lambda c: st.one_of(st.lists(c, max_size=4),
                                          st.dictionaries(st.text(max_size=5), c, max_size=4)),
    max_leaves=8)


@FUZZ
@given(k=st.integers(0, 40), value=JSON_VALUE)
def test_fuzz_model_json(k, value):
    """Any field of a valid model.json replaced by any JSON value: the model loads, or our
    error names model.json."""
    from mocap_fit.model import BodyModel

    d = _model_dict()
    paths = [("mass_kg",), ("height_m",), ("sex",), ("segments",), ("joints",)]
    for i in range(len(d["segments"])):
        for key in ("name", "mass_kg", "inertia_kg_m2", "markers", "parent", "length_m"):
            paths.append(("segments", i, key))
    for i in range(len(d["joints"])):
        for key in ("name", "parent", "child", "in_parent", "in_child"):
            paths.append(("joints", i, key))
    _set(d, paths[k % len(paths)], value)
    try:
        BodyModel.from_dict(d, "model.json")
    except InputError as exc:
        assert "\n" not in str(exc) and "model.json" in str(exc)


@FUZZ
@given(key=st.sampled_from(["mass_percent", "mass_fraction", "mass_kg", "cm", "deleva",
                            "isb_axes", "markers", "axes"]), value=JSON_VALUE,
       default=st.one_of(st.floats(allow_nan=True), st.text(max_size=4), st.integers()))
def test_fuzz_config(tmp_path, key, value, default):
    """A configuration whose segment key or default is any TOML-expressible value: it loads or
    our error names the file."""
    import tomllib

    from mocap_fit.model.config import load_config

    def toml(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return "nan" if v != v else ("inf" if v > 0 else "-inf") if abs(v) == float(
                "inf") else repr(v)
        if isinstance(v, int | str):
            return json.dumps(v) if isinstance(v, str) else str(v)
        if isinstance(v, list):
            return "[" + ", ".join(toml(x) for x in v if x is not None) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{json.dumps(k)} = {toml(x)}" for k, x in v.items()
                                    if x is not None) + " }"
        return '""'

    text = (f"[defaults]\nMarkerDiameter = {toml(default)}\n[joints]\n"
            "j = { rule = \"midpoint\", of = [\"A\", \"B\"] }\n[topology]\nj = [\"a\", \"b\"]\n"
            "[segments.a]\norigin = \"A\"\nend = \"B\"\naxes = { z = [\"A\", \"B\"], y = [\"A\", "
            "\"C\"] }\nmarkers = [\"A\", \"B\", \"C\"]\nmass_percent = 50\n"
            f"{key} = {toml(value)}\n"
            "[segments.b]\norigin = \"B\"\nend = \"C\"\naxes = { z = [\"B\", \"C\"], y = [\"B\", "
            "\"A\"] }\nmarkers = [\"D\"]\nmass_percent = 50\n")
    p = tmp_path / "c.toml"
    p.write_text(text)
    try:
        tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        return  # not TOML at all: covered by test_toml_error_is_one_line
    try:
        load_config(p)
    except InputError as exc:
        assert "\n" not in str(exc) and "c.toml" in str(exc)


@FUZZ
@given(rate=CELL, frame=CELL, unit=st.sampled_from(["mm", "m", "cm", "in", ""]),
       cells=st.lists(CELL, max_size=12))
def test_fuzz_vicon_csv(tmp_path, rate, frame, unit, cells):
    from mocap_fit.io import checked, read_vicon_csv

    text = (f"Trajectories\n{rate}\n,,Sub:A,,,Sub:B,,\nFrame,Sub Frame,X,Y,Z,X,Y,Z\n"
            f",,{unit},{unit},{unit},{unit},{unit},{unit}\n{frame},0," + ",".join(cells) + "\n")
    try:
        tr = checked(read_vicon_csv(tmp_path / "v.csv", text=text))
    except InputError as exc:
        assert "\n" not in str(exc)
        return
    assert np.isfinite(tr.rate) and tr.rate > 0 and abs(tr.first_frame) <= 1e9


OPTION = st.one_of(st.text(max_size=12), st.sampled_from(
    ["LeftKneeWidth=0.1", "LeftKneeWidth=-5", "LeftKneeWidth=nan", "Bodymass=1e300",
     "Height=inf", "=3", "X=", "0:0.5", "0:inf", "nan:1", "1:0", "-1:0.2", "auto"]))


@FUZZ
@given(values=st.lists(OPTION, max_size=4))
def test_fuzz_cli_option_values(values):
    """--subject and --flight values, as the CLI parses and checks them: accepted values are
    finite and possible, everything else is our one-line error."""
    from mocap_fit import validate
    from mocap_fit.cli import parse_flight, parse_subject

    try:
        sub = validate.subject(parse_subject(tuple(values)), "--subject")
        assert all(np.isfinite(v) for v in sub.values())
    except InputError as exc:
        assert "\n" not in str(exc) and "--subject" in str(exc)
    try:
        for a, b in parse_flight(tuple(values)):
            assert isinstance(a, float) and isinstance(b, float)
    except InputError as exc:
        assert "\n" not in str(exc) and "--flight" in str(exc)


def test_unset_processing_measurement_is_ignored(tmp_path):
    """Vicon writes 0 for a measurement nobody entered: ignored with a warning, not an error."""
    from mocap_fit.io import load_trial
    from mocap_fit.io.c3d_writer import write_c3d

    tr = load_trial(SAMPLES / "static.c3d")
    tr.subject["LeftKneeWidth"] = 0.0
    write_c3d(tmp_path / "s.c3d", tr)
    back = load_trial(tmp_path / "s.c3d")
    assert "LeftKneeWidth" not in back.subject
    assert any(w.startswith("LeftKneeWidth is 0") for w in back.warnings)
