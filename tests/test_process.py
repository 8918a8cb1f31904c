"""The process's own settings (mocap_fit.process): the garbage collector paused over a fit, and
the quick exit of the `mocap-fit` program, which must keep every exit code, every line of
output and every file that the ordinary exit would."""

from __future__ import annotations

import gc
import json
import os
import subprocess
import sys
import textwrap

from conftest import ROOT

from mocap_fit.process import gc_paused

SAMPLES = ROOT / "sample_trials"


def test_gc_paused_turns_the_collector_off_inside_and_back_on_after():
    assert gc.isenabled()
    try:
        with gc_paused():
            assert not gc.isenabled()
            junk = [[]]
            junk[0].append(junk)  # a cycle, made while the collector is off
            del junk
        assert gc.isenabled()
        assert gc.get_freeze_count() > 0  # what survived is in the permanent generation
        gc.disable()
        with gc_paused(collect=True):
            pass
        assert not gc.isenabled()  # as it was before
    finally:
        gc.enable()
        gc.unfreeze()


def _program(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "mocap_fit", *args], capture_output=True,
                          text=True, **kwargs)


def test_quick_exit_keeps_exit_codes_and_output(tmp_path):
    version = _program("--version")
    assert version.returncode == 0 and "version" in version.stdout
    missing = _program(str(tmp_path / "none.c3d"))
    assert missing.returncode == 2
    assert missing.stderr.strip().splitlines() == [
        f"mocap-fit: {tmp_path / 'none.c3d'}: no such file"]
    assert _program("fit", "--no-such-option").returncode == 2
    # a long output through a pipe arrives whole (the streams are flushed before the exit)
    info = _program("inspect", str(SAMPLES / "jump.c3d"), "--json")
    assert info.returncode == 0, info.stderr
    assert json.loads(info.stdout)


def test_quick_exit_waits_for_a_thread_that_is_still_running(tmp_path):
    """Where another thread is alive, exit_now is the ordinary exit, which waits for it."""
    mark = tmp_path / "written"
    code = textwrap.dedent(f"""
        import threading, time
        from mocap_fit.process import exit_now
        def late():
            time.sleep(0.3)
            open({str(mark)!r}, "w").write("done")
        threading.Thread(target=late).start()
        exit_now(3)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 3, proc.stderr
    assert mark.read_text() == "done"


def test_quick_exit_runs_atexit_functions_and_takes_a_message(tmp_path):
    mark = tmp_path / "atexit"
    code = textwrap.dedent(f"""
        import atexit
        from mocap_fit.process import exit_now
        atexit.register(lambda: open({str(mark)!r}, "w").write("ran"))
        print("before", flush=False)
        exit_now("a message")
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 1
    assert proc.stdout == "before\n" and proc.stderr == "a message\n"
    assert mark.read_text() == "ran"


def test_quick_exit_leaves_every_output_whole(tmp_path):
    """The program's recording and tables, written before its quick exit, are those of the same
    fit run in-process (the recording's chunks, entity by entity; the tables byte for byte)."""
    from click.testing import CliRunner
    from rerun.chunk import RrdReader

    from mocap_fit.cli import main

    args = [str(SAMPLES / "jump.c3d"), "--model", str(SAMPLES / "jump_model.json"),
            "--no-plots", "--quiet"]
    proc = _program(*args, "--out", str(tmp_path / "process"))
    assert proc.returncode == 0, proc.stderr
    res = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "inproc")])
    assert res.exit_code == 0, res.output

    def chunks(folder):
        out: dict[str, int] = {}
        for ch in RrdReader(folder / "jump.rrd").stream():
            out[str(ch.entity_path)] = out.get(str(ch.entity_path), 0) + 1
        return out

    assert chunks(tmp_path / "process") == chunks(tmp_path / "inproc")
    assert len(chunks(tmp_path / "process")) > 50
    for name in ("kinematics.csv", "joints.csv", "momentum.csv", "joint_loads.csv"):
        assert (tmp_path / "process" / name).read_bytes() == \
            (tmp_path / "inproc" / name).read_bytes(), name


def _blas_threads():
    return os.environ.get("OPENBLAS_NUM_THREADS")


def test_batch_workers_run_one_blas_thread_unless_told(monkeypatch):
    """A batch's workers run one BLAS thread where the environment sets none (numpy's threads
    only spin on a fit's small matrices: mocap_fit.process), and this process's environment is
    left as it was; a count the user set is kept."""
    from mocap_fit.batch import _start_pool

    for given, expected in ((None, "1"), ("3", "3")):
        if given is None:
            monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
        else:
            monkeypatch.setenv("OPENBLAS_NUM_THREADS", given)
        pool = _start_pool(2)
        try:
            assert os.environ.get("OPENBLAS_NUM_THREADS") == given
            assert {pool.submit(_blas_threads).result() for _ in range(4)} == {expected}
        finally:
            pool.shutdown()


def test_the_program_runs_one_blas_thread_unless_told():
    code = textwrap.dedent("""
        import atexit, os, sys
        atexit.register(lambda: print(os.environ.get("OPENBLAS_NUM_THREADS"), flush=True))
        sys.argv = ["mocap-fit", "--version"]
        from mocap_fit.cli import run
        run()
    """)
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert proc.returncode == 0 and proc.stdout.splitlines()[-1] == "1", proc.stdout + proc.stderr
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**env, "OPENBLAS_NUM_THREADS": "2"})
    assert proc.stdout.splitlines()[-1] == "2"
