"""Fitting many trials: ``mocap-fit batch``.

Each trial is one job (load, fit, write its output folder); jobs run in parallel processes on this
machine (``jobs``, default all cores) or on a Dask distributed cluster (``scheduler``: an address
``tcp://HOST:PORT``, or ``"dask"`` for a LocalCluster on this machine). A bad trial never stops
the others: its error is recorded in ``batch_summary.csv``. A trial whose output folder has a
``summary.json`` newer than the trial (and than the model or static trial) is skipped unless
``force``. Trials of one subject share a calibration: with ``static`` the model is calibrated once
and sent to every job.
"""

from __future__ import annotations

import glob
import os
import time
import traceback
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from mocap_fit.errors import InputError, MocapFitError
from mocap_fit.options import CALIBRATION, FitOptions, OutputOptions

DYNAMICS_FIELDS = ["omega_integration_max_deg", "dL_dt_max_body_weights"]
CONTINUITY_FIELDS = ["max_step_deg", "steps_over_20_deg", "still_steps_over_5_deg"]
#: the marker samples dropped and swapped back before the fit (summary.json marker_cleaning)
CLEANING_FIELDS = ["markers_dropped", "markers_swapped"]
SUMMARY_FIELDS = ["joint_gap_max_m", "joint_gap_rms_m", "joint_gap_velocity_max_m_s", "P_max_m",
                  "L_max_kg_m_s", "H_max_kg_m2_s", "marker_rms_m"]
TRIAL_SUFFIXES = (".c3d", ".trc", ".csv")


@dataclass
class Job:
    """One trial of a batch: where it is, where its outputs go, how it is fitted and written,
    and the calibrated model (or model.json) or the static that every trial shares."""

    trial: Path
    out: Path
    fit: FitOptions = field(default_factory=FitOptions)
    output: OutputOptions = field(default_factory=OutputOptions)
    model: Any = None
    static: Any = None


def expand(inputs: list[str]) -> list[Path]:
    """Paths, globs and folders (their trial files) to a sorted, de-duplicated list."""
    found: list[Path] = []
    for item in inputs:
        matches = glob.glob(item, recursive=True) if any(c in item for c in "*?[") else [item]
        if not matches:
            raise InputError(item, "matches no file")
        for m in matches:
            p = Path(m)
            if p.is_dir():
                found += sorted(q for q in p.iterdir() if q.suffix.lower() in TRIAL_SUFFIXES
                                and not q.name.startswith("."))
            else:
                found.append(p)
    seen, out = set(), []
    for p in found:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            out.append(p)
    return out


def out_dirs(trials: list[Path], out: Path | None) -> list[Path]:
    """Output folder per trial: ``<out>/<stem>.mocapfit`` (stems made unique), else beside it."""
    if out is None:
        return [t.with_name(f"{t.stem}.mocapfit") for t in trials]
    names: dict[str, int] = {}
    result = []
    for t in trials:
        stem = t.stem
        k = names.get(stem, 0)
        names[stem] = k + 1
        result.append(out / (f"{stem}.mocapfit" if k == 0 else f"{stem}-{k + 1}.mocapfit"))
    return result


def up_to_date(job: Job, deps: list[Path]) -> bool:
    s = job.out / "summary.json"
    if not s.exists():
        return False
    t = s.stat().st_mtime
    return all(not d.exists() or d.stat().st_mtime <= t for d in [job.trial, *deps])


def run_job(job: Job) -> dict:
    """Fit one trial and write its outputs; never raises (errors become the row's status).
    numpy's RuntimeWarnings are silenced: a batch log gets the rows, not their noise."""
    import warnings as _warnings

    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore", RuntimeWarning)
        return _run_job(job)


def _run_job(job: Job) -> dict:
    from mocap_fit.process import gc_paused

    t0 = time.perf_counter()
    row = {"trial": str(job.trial), "out": str(job.out), "status": "ok", "error": ""}
    try:
        # the fit with the garbage collector paused, its cycles collected after it
        # (mocap_fit.process)
        with gc_paused(collect=True):
            from mocap_fit.pipeline import fit_trial

            res = fit_trial(job.trial, model=job.model, static=job.static, options=job.fit)
        res.save(job.out, job.output, force=True)
        s = res.summary()
        row["frames"] = s["frames"]
        row["warnings"] = len(s["warnings"])
        for block in ("before", "after"):
            for k in SUMMARY_FIELDS:
                row[f"{block}_{k}"] = s[block][k]
        for k in DYNAMICS_FIELDS:  # ω against the orientations, the largest |dL/dt|
            row[k] = s["dynamic_consistency"][k]
        for k in CONTINUITY_FIELDS:  # the largest step, the flips where the markers are still
            row[k] = s["continuity"][k]
        mc = s["marker_cleaning"]  # the marker samples dropped before the fit
        for k, key in zip(CLEANING_FIELDS, ("dropped_samples", "swapped_samples"), strict=True):
            row[k] = mc.get(key, 0)
    except MocapFitError as exc:
        row.update(status="error", error=str(exc))
    except Exception as exc:  # a bug or a file we could not foresee: record it, go on
        row.update(status="error", error=f"{type(exc).__name__}: {exc}",
                   traceback=traceback.format_exc(limit=3))
    row["runtime_s"] = round(time.perf_counter() - t0, 3)
    return row


def batch_options(options: FitOptions | dict | None, output: OutputOptions | None
                  ) -> tuple[FitOptions, OutputOptions]:
    """The batch's fit and output options: ``options`` a FitOptions, or a mapping of fit and
    output option names (``{"method": "paper", "rrd": False}``)."""
    output = output if output is not None else OutputOptions()
    if isinstance(options, FitOptions):
        return options, output
    values = dict(options or {})
    out_names = {f.name for f in fields(OutputOptions)}
    out_values = {k: values.pop(k) for k in list(values) if k in out_names}
    if out_values:
        output = replace(output, **out_values)
    return FitOptions.from_mapping(values), output


def run_batch(inputs: list[str], out: str | Path | None = None, jobs: int | None = None,
              static: str | Path | None = None, model: str | Path | None = None,
              force: bool = False, scheduler: str | None = None,
              options: FitOptions | dict | None = None, output: OutputOptions | None = None,
              progress: bool = True) -> list[dict]:
    """Run the batch; returns one row per trial (skipped ones included). ``options``: every
    trial's fit options (:func:`batch_options`), ``output`` what each writes."""
    trials = expand(inputs)
    if not trials:
        raise InputError(" ".join(inputs), "no trial files found")
    out_path = Path(out) if out else None
    if out_path is not None:
        out_path.mkdir(parents=True, exist_ok=True)
    opts, output = batch_options(options, output)
    deps = [Path(p) for p in (static, model) if p]
    outs = out_dirs(trials, out_path)
    rows: list[dict] = []
    todo = []  # (trial, out) to fit
    for t, o in zip(trials, outs, strict=True):
        if not force and up_to_date(Job(t, o), deps):
            rows.append({"trial": str(t), "out": str(o), "status": "skipped",
                         "error": "up to date (use --force to refit)"})
        else:
            todo.append((t, o))
    n_jobs = min(jobs or os.cpu_count() or 1, len(todo))
    # the workers start (and import) while this process calibrates the static
    pool = _start_pool(n_jobs) if todo and not scheduler and n_jobs > 1 else None
    try:
        jobs_todo = _jobs(todo, opts, output, static, model)
        if jobs_todo:
            if scheduler:
                rows += _run_dask(jobs_todo, scheduler, progress)
            else:
                rows += _run_local(jobs_todo, progress, pool)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    rows.sort(key=lambda r: r["trial"])  # sorted by trial, always
    _write_summary((out_path or Path.cwd()) / "batch_summary.csv", rows)
    return rows


def _jobs(todo: list[tuple[Path, Path]], opts: FitOptions, output: OutputOptions,
          static: str | Path | None, model: str | Path | None) -> list[Job]:
    """The batch's jobs: the shared model calibrated here once (from ``static``), or the
    model.json, or the static that each job calibrates from with its own trial."""
    if not todo:
        return []
    shared_model, shared_static = None, None
    functional = opts.functional
    if static and functional is None:  # the configuration's default (cmu41: "self")
        from mocap_fit.model.config import Config, load_config

        cfg = opts.config if isinstance(opts.config, Config) else load_config(opts.config)
        functional = cfg.functional
    if static and str(functional) == "self":
        # as for a fit, "self" is each fitted trial: every job calibrates from the static with
        # its own trial as the range of motion
        shared_static = str(static)
    elif static:
        from mocap_fit.io import load_trial
        from mocap_fit.model import calibrate

        cal = opts.calibration()
        shared_model = calibrate(load_trial(static), cal.pop("config"), **cal)
    elif model:
        shared_model = str(model)
    if shared_model is not None:  # the model is calibrated: its own configuration holds
        opts = opts.updated(**dict.fromkeys(CALIBRATION))
    return [Job(t, o, opts, output, shared_model, shared_static) for t, o in todo]


#: batch_summary.csv's columns, one row per trial
SUMMARY_COLUMNS = ["trial", "status", "error", "frames", "runtime_s", "warnings", "out",
                   "note"] + [f"{b}_{k}" for b in ("before", "after") for k in SUMMARY_FIELDS] \
    + DYNAMICS_FIELDS + CONTINUITY_FIELDS + CLEANING_FIELDS


def _csv_field(v) -> str:
    """A value of batch_summary.csv: empty where missing (None, NaN), floats in full (repr)."""
    if v is None or (isinstance(v, float) and v != v):
        return ""
    return repr(float(v)) if isinstance(v, float) else str(v)


def _write_summary(path: Path, rows: list[dict]) -> None:
    """batch_summary.csv, written atomically: :data:`SUMMARY_COLUMNS`, a row per trial (with the
    csv module: pandas' import would cost the batch half a second before its first trial)."""
    import csv
    import io

    from mocap_fit.io.tables import atomic_write_text

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(SUMMARY_COLUMNS)
    for r in rows:
        w.writerow([_csv_field(r.get(c)) for c in SUMMARY_COLUMNS])
    atomic_write_text(path, buf.getvalue())


class _NoBar:
    """No progress bar (stderr is not a terminal, or ``--quiet``), without importing tqdm."""

    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _bar(total: int, enabled: bool):
    """The batch's progress bar on stderr, only when stderr is a terminal (a redirected log gets
    no carriage-return frames)."""
    import sys

    if not (enabled and sys.stderr.isatty()):
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit="trial", desc="mocap-fit batch", leave=False, file=sys.stderr)


def _start_worker() -> None:
    """A worker's start: the fit's modules (and numba) imported before its first trial, and an
    exit without the interpreter's teardown (:func:`mocap_fit.process.start_worker`)."""
    from mocap_fit.process import start_worker

    start_worker()
    from mocap_fit import jit, pipeline  # noqa: F401

    jit.backend()  # imports numba where it is the backend


def _ready() -> int:
    return os.getpid()


def _start_pool(n_jobs: int):
    """A pool of ``n_jobs`` spawned workers, started now: each gets a no-op task, so that all
    of them start (and import, :func:`_start_worker`) while this process goes on; each runs one
    BLAS thread unless the environment says otherwise."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from mocap_fit.process import one_blas_thread_children

    pool = ProcessPoolExecutor(max_workers=n_jobs, mp_context=mp.get_context("spawn"),
                               initializer=_start_worker)
    with one_blas_thread_children():  # each submit starts a worker (mocap_fit.process)
        for _ in range(n_jobs):
            pool.submit(_ready)
    return pool


def _run_local(todo: list[Job], progress: bool, pool=None) -> list[dict]:
    """Run the jobs in ``pool`` (:func:`_start_pool`; None: in this process). A worker that dies
    (killed, out of memory, a crash in a compiled library) breaks the pool: every trial it left
    unfinished is then run again, each in a process of its own, and a trial whose own process
    dies is that trial's failure; the batch goes on and every trial gets its row."""
    rows: dict[int, dict] = {}
    bar = _bar(len(todo), progress)
    if pool is None:
        for i, job in enumerate(todo):
            rows[i] = run_job(job)
            bar.update()
    else:
        import multiprocessing as mp
        from concurrent.futures import as_completed
        from concurrent.futures.process import BrokenProcessPool

        from mocap_fit import jit

        # the compiled kernels are compiled (once, into numba's cache) or checked here, before
        # any trial reaches a worker: each worker then only loads them, instead of every
        # worker compiling them at the same time
        jit.warm_up()
        try:
            futures = {pool.submit(run_job, job): i for i, job in enumerate(todo)}
            for fut in as_completed(futures):
                rows[futures[fut]] = fut.result()
                bar.update()
        except BrokenProcessPool:
            pass  # the unfinished trials are run again below, one process each
        pool.shutdown(wait=True, cancel_futures=True)
        ctx = mp.get_context("spawn")
        for i in [i for i in range(len(todo)) if i not in rows]:
            rows[i] = _run_solo(todo[i], ctx)
            bar.update()
    bar.close()
    return [rows[i] for i in range(len(todo))]


def _solo_target(job: Job, conn) -> None:
    conn.send(run_job(job))
    conn.close()


def _run_solo(job: Job, ctx) -> dict:
    """One job in a process of its own; its death is this trial's failure."""
    from mocap_fit.process import one_blas_thread_children

    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_solo_target, args=(job, child), daemon=True)
    with one_blas_thread_children():
        proc.start()
    child.close()
    row = None
    try:
        row = parent.recv()
    except EOFError:
        pass
    proc.join()
    if row is not None:
        row["note"] = "run again after a worker of the pool died"
        return row
    code = proc.exitcode
    how = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
    return {"trial": str(job.trial), "out": str(job.out), "status": "error",
            "error": f"{job.trial}: the worker process died ({how}) while fitting this trial",
            "runtime_s": None}


def _run_dask(todo: list[Job], scheduler: str, progress: bool) -> list[dict]:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise InputError("--scheduler", "Dask is not installed: pip install 'mocap-fit[dask]'"
                         ) from None
    cluster = None
    if scheduler == "dask":
        from mocap_fit import jit

        jit.warm_up()  # the local workers then load the kernels from numba's cache
        cluster = LocalCluster(processes=True, threads_per_worker=1)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout="20s")
        except OSError as exc:
            raise InputError("--scheduler", f"cannot reach {scheduler}: {exc}") from None
    rows = []
    bar = _bar(len(todo), progress)
    try:
        futures = client.map(run_job, todo, pure=False)
        for fut in as_completed(futures):
            rows.append(fut.result())
            bar.update()
    finally:
        bar.close()
        client.close()
        if cluster is not None:
            cluster.close()
    return rows


def format_table(rows: list[dict]) -> str:
    def g(r, k, unit=""):
        v = r.get(k)
        return "" if v is None or v != v else f"{v:.2e}{unit}"

    lines = [f"{'trial':<40} {'status':<8} {'frames':>6} {'gap before':>11} {'gap after':>10} "
             f"{'|ΔH| after':>11}  error"]
    for r in rows:
        name = Path(r["trial"]).name
        lines.append(f"{name:<40} {r['status']:<8} {r.get('frames') or '':>6} "
                     f"{g(r, 'before_joint_gap_max_m'):>11} {g(r, 'after_joint_gap_max_m'):>10} "
                     f"{g(r, 'after_H_max_kg_m2_s'):>11}  {r.get('error', '')[:80]}")
    ok = sum(r["status"] == "ok" for r in rows)
    bad = sum(r["status"] == "error" for r in rows)
    skipped = sum(r["status"] == "skipped" for r in rows)
    lines.append(f"{ok} fitted, {bad} failed, {skipped} skipped")
    return "\n".join(lines)
