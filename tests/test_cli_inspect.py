"""`mocap-fit inspect`: every valid shared file, JSON output, and bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from click.testing import CliRunner
from conftest import C3D_DIR, manifest_rows

from mocap_fit.cli import main

VALID = [r for r in manifest_rows() if r["valid"]]


def test_inspect_every_valid_file_json():
    files = [str(C3D_DIR / r["file"]) for r in VALID]
    res = CliRunner().invoke(main, ["inspect", "--json", *files])
    assert res.exit_code == 0, res.output
    infos = json.loads(res.stdout)
    assert len(infos) == len(VALID)
    for info, row in zip(infos, VALID, strict=True):
        assert info["frames"] == row["frames"]
        assert info["rate_hz"] == pytest.approx(row["rate"], rel=1e-5)
        assert len(info["markers"]) + len(info["model_outputs"]) == row["points"]


def test_inspect_text_report():
    res = CliRunner().invoke(main, ["inspect", str(C3D_DIR / "c3d-org/sample00/Sample_Jump2.c3d")])
    assert res.exit_code == 0
    out = res.stdout
    assert "120 Hz" in out and "264 frames" in out
    assert "force plate 1 (type 4): loaded" in out
    assert "duplicate marker labels" in out


def test_inspect_reports_gaps():
    res = CliRunner().invoke(main, ["inspect", "--json", str(C3D_DIR / "pycgm/Movement_trial.c3d")])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    gaps = [m for m in info["markers"] if m["missing_pct"] > 0]
    assert gaps and all(m["longest_gap_frames"] > 0 for m in gaps)
    assert info["subject"]["Bodymass"] == 85.0


@pytest.mark.parametrize("make", ["missing", "empty", "directory", "text", "truncated", "corrupt"])
def test_bad_input_one_line_exit_2(tmp_path, make):
    if make == "missing":
        target = tmp_path / "nope.c3d"
    elif make == "empty":
        target = tmp_path / "empty.c3d"
        target.write_bytes(b"")
    elif make == "directory":
        target = tmp_path
    elif make == "text":
        target = tmp_path / "notes.txt"
        target.write_text("just some notes\n")
    elif make == "truncated":
        target = tmp_path / "cut.c3d"
        target.write_bytes((C3D_DIR / "pycgm/Movement_trial.c3d").read_bytes()[:200000])
    else:
        target = C3D_DIR / "c3d-org/sample18/bad_parameter_section.c3d"
    proc = subprocess.run([sys.executable, "-m", "mocap_fit.cli", "inspect", str(target)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(target.name) in lines[0] and "Traceback" not in proc.stderr
    assert proc.stdout == ""


def test_debug_shows_traceback(tmp_path):
    target = tmp_path / "empty.c3d"
    target.write_bytes(b"")
    proc = subprocess.run([sys.executable, "-m", "mocap_fit.cli", "--debug", "inspect",
                           str(target)], capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" in proc.stderr


def test_python_dash_m_runs_the_cli():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "mocap_fit", "--help"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and "inspect" in out.stdout
