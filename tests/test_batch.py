"""`mocap-fit batch`: bad trials do not stop the rest, skipping, and the Dask path."""

from __future__ import annotations

import shutil

import pandas as pd
import pytest
from click.testing import CliRunner

from mocap_fit.batch import run_batch
from mocap_fit.cli import main

SAMPLES = __import__("pathlib").Path(__file__).resolve().parents[1] / "sample_trials"


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    from mocap_fit.simulate import simulate

    d = tmp_path_factory.mktemp("study")
    simulate("flight", d / "base.c3d", seed=1)
    trials = d / "trials"
    trials.mkdir()
    for k in range(4):
        shutil.copy(d / "base.c3d", trials / f"good{k}.c3d")
    (trials / "bad_text.c3d").write_text("this is not a c3d file\n")
    (trials / "bad_cut.c3d").write_bytes((d / "base.c3d").read_bytes()[:20000])
    return d, trials


def _snapshot(folder):
    return {p.relative_to(folder).as_posix(): p.stat().st_mtime_ns for p in folder.rglob("*")}


def test_batch_with_corrupt_trials(study, tmp_path):
    d, trials = study
    out = tmp_path / "out"
    inputs_before = _snapshot(trials)
    args = ["batch", str(trials / "*.c3d"), "--model", str(d / "base_model.json"), "--out",
            str(out), "-j", "2", "--no-rrd", "--no-plots", "--quiet"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 1
    table = pd.read_csv(out / "batch_summary.csv")
    assert len(table) == 6
    assert (table.status == "ok").sum() == 4 and (table.status == "error").sum() == 2
    errors = table[table.status == "error"]
    assert errors.trial.str.contains("bad_").all() and errors.error.str.len().min() > 10
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == [
        f"good{k}.mocapfit" for k in range(4)]
    assert _snapshot(trials) == inputs_before  # nothing else touched
    stamp = {k: (out / f"good{k}.mocapfit" / "summary.json").stat().st_mtime_ns
             for k in range(4)}
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 1, res.output  # the two bad trials fail again
    table = pd.read_csv(out / "batch_summary.csv")
    assert (table.status == "skipped").sum() == 4
    assert all((out / f"good{k}.mocapfit" / "summary.json").stat().st_mtime_ns == stamp[k]
               for k in range(4))
    res = CliRunner().invoke(main, args + ["--force"])
    assert res.exit_code == 1, res.output
    table = pd.read_csv(out / "batch_summary.csv")
    assert (table.status == "ok").sum() == 4
    assert (table[table.status == "ok"].after_joint_gap_max_m < 1e-9).all()
    assert all((out / f"good{k}.mocapfit" / "summary.json").stat().st_mtime_ns > stamp[k]
               for k in range(4))


def test_dask_local_cluster_matches_local_run(study, tmp_path):
    distributed = pytest.importorskip("distributed")
    d, trials = study
    files = [str(trials / "good0.c3d"), str(trials / "good1.c3d"), str(trials / "bad_text.c3d")]
    opts = {"rrd": False, "plots": False}
    local = run_batch(files, out=tmp_path / "local", jobs=1, model=d / "base_model.json",
                      options=opts, progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        remote = run_batch(files, out=tmp_path / "dask", model=d / "base_model.json",
                           options=opts, scheduler=cluster.scheduler_address, progress=False)
    # rows sorted by trial: bad_text, good0, good1
    assert [r["status"] for r in local] == [r["status"] for r in remote] == ["error", "ok",
                                                                             "ok"]
    for a, b in zip(local, remote, strict=True):
        for key, value in a.items():
            if key.startswith(("before_", "after_")) and value is not None:
                assert b[key] == pytest.approx(value, rel=1e-9, abs=1e-15), key


def test_parallel_batch_loads_the_kernels_once_before_its_workers(study, tmp_path, monkeypatch):
    """Issue 15: the parent compiles or loads the kernels before the pool starts, so that no
    worker pays the compilation; a serial batch needs no separate warm-up."""
    from mocap_fit import jit

    calls = []
    real = jit.warm_up
    monkeypatch.setattr(jit, "warm_up", lambda: calls.append(1) or real())
    d, trials = study
    files = [str(trials / f"good{k}.c3d") for k in range(2)]
    rows = run_batch(files, out=tmp_path / "par", jobs=2, model=d / "base_model.json",
                     options={"rrd": False, "plots": False}, progress=False)
    assert [r["status"] for r in rows] == ["ok", "ok"]
    assert calls == [1]
    run_batch(files[:1], out=tmp_path / "ser", jobs=1, model=d / "base_model.json",
              options={"rrd": False, "plots": False}, progress=False)
    assert calls == [1]


def test_batch_takes_every_fit_option():
    """`mocap-fit batch --help` lists every option of `mocap-fit fit --help` (issue 28)."""
    fit = {o for p in main.commands["fit"].params for o in p.opts}
    batch = {o for p in main.commands["batch"].params for o in p.opts}
    assert fit - {"trial"} <= batch, sorted(fit - batch)
    help_text = CliRunner().invoke(main, ["batch", "--help"]).output
    for opt in sorted(fit - {"trial"}):
        assert opt in help_text, opt


def test_batch_flight_metric_and_strict(tmp_path):
    """--flight and --metric reach every trial's fit; --strict exits 1 on warnings."""
    import json

    cli = main
    for name in ("a.c3d", "b.c3d"):
        shutil.copy(SAMPLES / "flight.c3d", tmp_path / name)
    args = ["batch", str(tmp_path / "*.c3d"), "--model", str(SAMPLES / "flight_model.json"),
            "-j", "1", "--no-rrd", "--no-plots", "--out", str(tmp_path / "out"),
            "--flight", "0:0.8", "--metric", "kinetic", "--quiet"]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    for name in ("a", "b"):
        s = json.loads((tmp_path / "out" / f"{name}.mocapfit" / "summary.json").read_text())
        assert [p["kind"] for p in s["phases"]] == ["flight"]
        assert s["after"]["joint_gap_max_m"] < 1e-9
    strict = CliRunner().invoke(cli, args + ["--force", "--strict"])
    assert strict.exit_code == 1  # the sample's Plug-in Gait hands warn (undetermined frames)


def test_warm_up_leaves_a_stamp_that_spares_the_next_batch(tmp_path, monkeypatch):
    """Issue 30: once a warm-up has left every kernel in numba's cache, the next batch's main
    process does not load them again (its workers load them); a changed stamp warms up again."""
    from mocap_fit import jit

    if jit.backend() != "numba":
        pytest.skip("numba is not importable")
    jit.warm_up()
    assert jit.cache_is_warm()
    path, text = jit._stamp()
    assert path.read_text() == text
    loads = []
    monkeypatch.setattr(jit, "kernels", lambda: loads.append(1))
    assert jit.warm_up() == 0.0 and loads == []
    path.write_text("stale\n")
    try:
        assert not jit.cache_is_warm()
        monkeypatch.undo()
        assert jit.warm_up() > 0.0
        assert jit.cache_is_warm()
    finally:
        jit._write_stamp()
