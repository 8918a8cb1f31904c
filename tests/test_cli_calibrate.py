"""`mocap-fit calibrate`: model.json from the shared Plug-in Gait trials, and bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from click.testing import CliRunner
from conftest import C3D_DIR

from mocap_fit.cli import main
from mocap_fit.model import BodyModel


@pytest.mark.parametrize("name", ["pycgm/Static_trial.c3d",
                                  "btk/PiG_Calibration-FlatFoot-Full.c3d"])
def test_calibrate_writes_model_json(tmp_path, name):
    out = tmp_path / "model.json"
    res = CliRunner().invoke(main, ["calibrate", str(C3D_DIR / name), "-o", str(out),
                                    "--sex", "female"])
    assert res.exit_code == 0, res.output
    model = BodyModel.from_json(out)
    assert len(model.segments) == 14 and len(model.joints) == 13
    assert model.sex == "female"
    d = json.loads(out.read_text())
    assert d["format"] == "mocap-fit-model"
    assert "14 segments, 13 joints" in res.stdout


def test_calibrate_options_override_file(tmp_path):
    out = tmp_path / "m.json"
    res = CliRunner().invoke(main, ["calibrate", str(C3D_DIR / "pycgm/Static_trial.c3d"), "-o",
                                    str(out), "--mass", "70", "--height", "1.7",
                                    "--subject", "LeftKneeWidth=0.12"])
    assert res.exit_code == 0, res.output
    model = BodyModel.from_json(out)
    assert model.mass == 70.0 and model.height == 1.7
    assert sum(s.mass for s in model.segments) == pytest.approx(70.0)


@pytest.mark.parametrize("args, problem", [
    (["--mass", "-3"], "--mass: body mass: -3 is outside the possible range"),
    (["--subject", "oops"], "NAME=VALUE"),
    (["--config", "nonexistent"], "no such configuration"),
])
def test_calibrate_bad_input(tmp_path, args, problem):
    out = tmp_path / "m.json"
    proc = subprocess.run([sys.executable, "-m", "mocap_fit.cli", "calibrate",
                           str(C3D_DIR / "pycgm/Static_trial.c3d"), "-o", str(out), *args],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert problem in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_calibrate_needs_mass_when_file_has_none(tmp_path):
    out = tmp_path / "m.json"
    res = CliRunner().invoke(main, ["calibrate",
                                    str(C3D_DIR / "kineticstoolkit/kinematics_tennis_serve.c3d"),
                                    "-o", str(out)])
    assert res.exit_code == 2 and "give --mass" in res.output and not out.exists()


def test_calibrate_never_overwrites(tmp_path):
    out = tmp_path / "m.json"
    out.write_text("keep me")
    res = CliRunner().invoke(main, ["calibrate", str(C3D_DIR / "pycgm/Static_trial.c3d"), "-o",
                                    str(out)])
    assert res.exit_code == 2 and out.read_text() == "keep me"
