"""The documented guarantees: exit codes, atomic and tidy outputs (temporary folders removed on
signals and by the next run, a claimed output folder, --force replacing only our own outputs),
a batch that survives a killed worker, and determinism (same input, bitwise the same tables)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from conftest import ROOT

SAMPLES = ROOT / "sample_trials"
TABLES = ("kinematics.csv", "joints.csv", "momentum.csv", "angles.csv", "segment_angles.csv",
          "markers_fit.csv", "determination.csv", "model.json")


def _fit_cmd(out, *extra):
    return [sys.executable, "-m", "mocap_fit", str(SAMPLES / "jump.c3d"), "--model",
            str(SAMPLES / "jump_model.json"), "--out", str(out), "--no-rrd", "--no-plots",
            "--quiet", *extra]


def _temps(folder):
    return [p for p in folder.iterdir() if p.name.endswith(".tmp")]


def test_same_input_bitwise_same_tables(tmp_path):
    for name in ("a", "b"):
        assert subprocess.run(_fit_cmd(tmp_path / name)).returncode == 0
    for t in TABLES:
        assert (tmp_path / "a" / t).read_bytes() == (tmp_path / "b" / t).read_bytes(), t


def test_stale_temporary_folders_are_removed_by_the_next_run(tmp_path):
    stale = tmp_path / ".out.99999999.abcd.tmp"  # a SIGKILLed run's (no such process)
    stale.mkdir()
    (stale / "kinematics.csv").write_text("partial")
    live = tmp_path / f".out.{os.getpid()}.efgh.tmp"  # a running process's: kept
    live.mkdir()
    assert subprocess.run(_fit_cmd(tmp_path / "out")).returncode == 0
    assert not stale.exists() and live.exists()


@pytest.fixture(scope="module")
def long_trial(tmp_path_factory):
    """A 20,000-frame synthetic trial: its fit runs for seconds, so that a signal sent 1.5 s
    after the start lands inside the run (the sample jump now fits in about a second, and a
    signal during the interpreter's shutdown kills it with the default action)."""
    import numpy as np

    from mocap_fit.io.c3d_writer import write_c3d
    from mocap_fit.simulate.body14 import (
        make_body,
        markers_from_poses,
        random_motion,
        trial_from_markers,
    )

    d = tmp_path_factory.mktemp("long")
    body = make_body()
    R, r = random_motion(body, 20_000, rate=100.0, seed=5)
    labels, x = markers_from_poses(body.model, R, r)
    x = x + np.random.default_rng(5).normal(scale=0.0015, size=x.shape)
    trial = trial_from_markers({lab: x[:, i] for i, lab in enumerate(labels)}, 100.0,
                               body.subject)
    trial.units_stored = "mm"
    write_c3d(d / "long.c3d", trial)
    body.model.to_json(d / "long_model.json")
    return d


@pytest.mark.parametrize("delay", [0.8, 1.5, 2.5])
def test_sigterm_leaves_nothing_behind(tmp_path, long_trial, delay):
    """At any moment (numba's start-up and the compiled kernels included: they run with the
    signal deferred, mocap_fit.jit) SIGTERM gives exit 143 or a finished run, never a traceback
    or a crash, and no partial output."""
    cmd = [sys.executable, "-m", "mocap_fit", str(long_trial / "long.c3d"), "--model",
           str(long_trial / "long_model.json"), "--out", str(tmp_path / "out"), "--no-rrd",
           "--no-plots", "--quiet"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    time.sleep(delay)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode in (0, 128 + signal.SIGTERM)
    assert "Traceback" not in err and "Error" not in err
    out = tmp_path / "out"
    if out.exists():  # the signal came after the output was renamed into place: it is whole
        assert {"summary.json", "kinematics.csv", "model.json"} <= {p.name for p in out.iterdir()}
    else:
        assert proc.returncode == 128 + signal.SIGTERM
    assert not _temps(tmp_path)


def test_two_racing_fits_one_wins(tmp_path):
    out = tmp_path / "out"
    procs = [subprocess.Popen(_fit_cmd(out), stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = [(p.wait(timeout=120), p.stderr.read()) for p in procs]
    codes = sorted(c for c, _ in results)
    assert codes == [0, 2], results
    loser = next(err for c, err in results if c == 2)
    assert "already exists" in loser and len(loser.strip().splitlines()) == 1
    assert (out / "summary.json").exists() and not _temps(tmp_path)


def test_force_replaces_only_our_outputs(tmp_path):
    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "thesis.txt").write_text("do not delete")
    proc = subprocess.run(_fit_cmd(mine, "--force"), capture_output=True, text=True)
    assert proc.returncode == 2 and "not a mocap-fit output" in proc.stderr
    assert (mine / "thesis.txt").read_text() == "do not delete"
    out = tmp_path / "out"
    assert subprocess.run(_fit_cmd(out)).returncode == 0
    assert subprocess.run(_fit_cmd(out, "--force")).returncode == 0
    assert (out / "summary.json").exists() and not _temps(tmp_path)


def test_exit_codes(tmp_path):
    assert subprocess.run(_fit_cmd(tmp_path / "a")).returncode == 0
    bad = subprocess.run([sys.executable, "-m", "mocap_fit", str(tmp_path / "none.c3d")],
                         capture_output=True, text=True)
    assert bad.returncode == 2
    strict = subprocess.run([sys.executable, "-m", "mocap_fit", str(SAMPLES / "jump.c3d"),
                             "--static", str(SAMPLES / "static.c3d"), "--out",
                             str(tmp_path / "s"), "--no-rrd", "--no-plots", "--quiet",
                             "--strict"])  # no --sex: a warning
    assert strict.returncode == 1


def test_batch_survives_a_killed_worker(tmp_path):
    psutil = pytest.importorskip("psutil")
    import shutil

    for k in range(6):  # enough work that the kill lands while trials are still running
        shutil.copy(SAMPLES / "jump.c3d", tmp_path / f"t{k}.c3d")
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "mocap_fit", "batch", str(tmp_path / "*.c3d"),
                             "--model", str(SAMPLES / "jump_model.json"), "-j", "2",
                             "--no-rrd", "--no-plots", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    def command_line(c):  # a child may end between the listing and this (None then)
        try:
            return " ".join(c.cmdline()) if c.cpu_percent(0.05) >= 0 else None
        except psutil.Error:
            return None

    killed = None
    deadline = time.time() + 60
    while killed is None and time.time() < deadline and proc.poll() is None:
        try:
            kids = psutil.Process(proc.pid).children(recursive=True)
        except psutil.Error:
            break
        lines = {c: command_line(c) for c in kids}
        workers = [c for c, line in lines.items() if line and "multiprocessing" in line
                   and "resource_tracker" not in line]
        if len(workers) >= 2:
            time.sleep(1.0)  # let them start fitting
            workers[0].kill()
            killed = workers[0].pid
        time.sleep(0.1)
    stdout, stderr = proc.communicate(timeout=300)
    assert killed is not None, "no worker seen"
    assert proc.returncode in (0, 1), stderr
    assert "Traceback" not in stderr and "BrokenProcessPool" not in stderr
    import pandas as pd

    summary = pd.read_csv(out / "batch_summary.csv")
    assert len(summary) == 6
    assert list(summary.trial) == sorted(summary.trial)
    assert set(summary.status) <= {"ok", "error"}
    # the trial the killed worker left, and those the broken pool interrupted, were run again
    assert summary.note.notna().any()
    assert "RuntimeWarning" not in stderr
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


def test_every_package_goes_into_the_wheel():
    """pyproject lists the packages explicitly (configs/ is mapped into mocap_fit.configs): a new
    subpackage missing from the list installs from a checkout but not from the wheel."""
    import tomllib

    from conftest import ROOT

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts)
             for p in (ROOT / "mocap_fit").rglob("__init__.py")}
    assert found <= listed, sorted(found - listed)
