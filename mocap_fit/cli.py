"""The ``mocap-fit`` command line: a thin shell over the Python API.

Exit codes: 0 success, 1 warnings under ``--strict`` (or a failed trial in a batch), 2 bad input.
Bad input prints one line on stderr (file and problem) and no traceback unless ``--debug``.

The program (``mocap-fit``, ``python -m mocap_fit``) is :func:`run`: the click group
:func:`main`, then an exit that skips the interpreter's teardown (:mod:`mocap_fit.process`).
"""

from __future__ import annotations

import json
import logging
import sys
import traceback
from collections.abc import Callable
from contextlib import contextmanager
from functools import wraps

import click

from mocap_fit.errors import InputError, MocapFitError

EXIT_INPUT = 2


def _guard(func: Callable) -> Callable:
    """Turn our errors into one line and exit code 2 (traceback only with --debug)."""

    @wraps(func)
    def wrapper(*args, **kwargs):
        debug = kwargs.get("debug", False) or click.get_current_context().find_root().params.get(
            "debug", False)
        try:
            return func(*args, **kwargs)
        except (MocapFitError, OSError) as exc:
            if debug:
                traceback.print_exc()
            msg = str(exc) if isinstance(exc, MocapFitError) else f"error: {exc}"
            click.echo(f"mocap-fit: {msg}", err=True)
            sys.exit(EXIT_INPUT)

    return wrapper


def run() -> None:
    """The ``mocap-fit`` program: one BLAS thread, the command line :func:`main`, then
    :func:`mocap_fit.process.exit_now`. (``main`` itself is the click group, which the tests
    call in-process.)"""
    from mocap_fit.process import exit_now, one_blas_thread

    one_blas_thread()  # before numpy's import (mocap_fit.process)
    try:
        main(prog_name="mocap-fit")
        code: int | str | None = 0
    except SystemExit as exc:
        code = exc.code
    exit_now(code)


class _WarningLines(logging.StreamHandler):
    """Log records as lines on stderr, clearing the progress line first."""

    def __init__(self, progress=None):
        super().__init__(sys.stderr)
        self.progress = progress

    def emit(self, record):
        bar = getattr(self.progress, "bar", None)
        if bar is not None:
            bar.clear()
        super().emit(record)
        if bar is not None:
            bar.refresh()


@contextmanager
def warnings_on_stderr(enabled: bool = True, progress=None):
    """Print the library's logged warnings (logger "mocap_fit") as "warning: ..." lines on
    stderr for the duration of a command."""
    if not enabled:
        yield
        return
    handler = _WarningLines(progress)
    handler.setFormatter(logging.Formatter("warning: %(message)s"))
    handler.setLevel(logging.WARNING)
    logger = logging.getLogger("mocap_fit")
    logger.addHandler(handler)
    try:
        yield
    finally:
        logger.removeHandler(handler)


class DefaultToFit(click.Group):
    """``mocap-fit TRIAL ...`` means ``mocap-fit fit TRIAL ...``."""

    def parse_args(self, ctx, args):
        k = 0
        while k < len(args) and args[k] == "--debug":  # the group's own flag, before a command
            k += 1
        if k < len(args) and args[k] not in self.commands and not args[k].startswith("-"):
            args = [*args[:k], "fit", *args[k:]]
        return super().parse_args(ctx, args)


@click.group(cls=DefaultToFit, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@click.version_option(package_name="mocap-fit")
def main(debug: bool) -> None:
    """Physically consistent multibody kinematics from motion-capture markers.

    `mocap-fit TRIAL` is the same as `mocap-fit fit TRIAL`.
    """
    import signal

    # SIGTERM unwinds like Ctrl-C, so that a run's temporary output is removed
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))


@main.command()
@click.argument("files", nargs=-1, required=True, type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@click.option("--vertical", type=click.Choice(["auto", "z", "y"]), default="auto",
              show_default=True, help="The file's vertical axis.")
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@_guard
def inspect(files, as_json, vertical, debug):
    """Describe trial FILES: rate, frames, markers and gaps, analog, plates, subject."""
    from mocap_fit.inspect import format_text, summarize
    from mocap_fit.io import load_trial

    infos = []
    failed = None
    for f in files:
        try:
            infos.append(summarize(load_trial(f, vertical=vertical)))
        except InputError as exc:
            if len(files) == 1:
                raise
            click.echo(f"mocap-fit: {exc}", err=True)
            failed = exc
    if as_json:
        payload = infos[0] if len(files) == 1 else infos
        click.echo(json.dumps(payload, indent=2, default=float))
    else:
        click.echo("\n\n".join(format_text(i) for i in infos))
    if failed is not None:
        sys.exit(EXIT_INPUT)


def parse_subject(values: tuple[str, ...]) -> dict[str, float]:
    """``NAME=VALUE`` pairs (SI units) from ``--subject``."""
    out = {}
    for item in values:
        name, sep, val = item.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            out[name.strip()] = float(val)
        except ValueError:
            raise InputError("--subject", f"expected NAME=VALUE in SI units, not {item!r}"
                             ) from None
    return out


def check_output(path, force: bool, inputs=()) -> None:
    """Refuse to overwrite an input, or an existing output without --force."""
    from pathlib import Path

    p = Path(path).resolve()
    for i in inputs:
        if Path(i).resolve() == p:
            raise InputError(path, "refusing to overwrite an input file")
    if p.exists() and not force:
        raise InputError(path, "already exists (use --force to replace it)")


subject_option = click.option(
    "--subject", "subject", multiple=True, metavar="NAME=VALUE",
    help="A subject measurement in SI units, e.g. LeftKneeWidth=0.105 (repeatable).")
mass_option = click.option("--mass", type=float, help="Body mass, kg (default: from the file).")
height_option = click.option("--height", type=float, help="Height, m (default: from the file).")
sex_option = click.option("--sex", type=click.Choice(["male", "female"]),
                          help="De Leva parameters (default: male, with a warning).")
trc_up_option = click.option(
    "--trc-up", type=click.Choice(["z", "y"]), default="z", show_default=True,
    help="Vertical axis of the TRC and the OpenSim model: z (the lab's) or y (OpenSim's).")
format_option = click.option(
    "--format", "table_format", type=click.Choice(["csv", "parquet"]), default="csv",
    show_default=True, help="Format of the tables (the same columns and values in both).")
grf_filter_option = click.option(
    "--grf-filter", type=click.Choice(["matched", "none"]), default="matched", show_default=True,
    help="Kinetics: matched gives the plates' forces the kinematics' filter (Bisseling & Hof "
         "2006); none leaves them unfiltered (one frame's impulse).")
kinetics_window_option = click.option(
    "--kinetics-window", type=float, default=0.1, show_default=True, metavar="SECONDS",
    help="Kinetics: the differentiator's window (Savitzky-Golay, cubic; 0.02-0.5 s), for the "
         "accelerations and the plates' matched filter alike: 0.1 s passes about 12 Hz, 0.2 s "
         "6 Hz, 0.05 s 23 Hz (summary.json kinetics cutoff_hz).")
correct_option = click.option(
    "--correct", type=click.Choice(["none", "mass", "all"]), default="mass", show_default=True,
    help="With force plates, where the reference's estimates find the model off beyond their "
         "uncertainty, correct it and fit again: mass (the body mass the plates imply, where "
         "they determine it well), all (also the model's CM offset), none (report only).")
outliers_option = click.option(
    "--outliers", type=click.Choice(["drop", "report", "none"]), default="drop",
    show_default=True,
    help="Before the fit, find the marker samples that break their segment's rigid distances "
         "or jump as no body moves, and swap exchanged labels back (thresholds: the "
         "configuration's [outliers] table): drop drops those whose culprit is named (the fit "
         "treats them as missing), report keeps them all, none seeks nothing. "
         "marker_events.csv lists them.")
smooth_option = click.option(
    "--smooth", default=None, metavar="none|auto|F",
    help="Exact method only: fit the whole trajectory at once with a roughness penalty "
         "(a cut-off F in Hz, or 'auto' per segment by generalised cross-validation; the "
         "default with --method exact), its angular momentum conserved in flight; 'none' "
         "fits each frame on its own (the default with --method paper).")
range_option = click.option(
    "--range", "time_range", metavar="T0:T1", default=None,
    help="Fit only the frames from T0 to T1 s (0 at the file's first frame); the outputs' "
         "times and --flight then count from T0, frame numbers stay the file's.")


functional_option = click.option(
    "--functional", metavar="ROM|self", default=None,
    help="Locate hips and shoulders (SCoRE / sphere fit) and clustered knees (SARA) "
         "functionally, from a range-of-motion trial or from the trial itself ('self').")
config_option = click.option("--config", "config", default=None,
                             help="Marker-set configuration: a name in configs/ or a TOML path "
                                  "(default: pig_fullbody).")


@main.command()
@click.argument("static", type=click.Path())
@config_option
@mass_option
@height_option
@sex_option
@subject_option
@functional_option
@click.option("-o", "--output", default="model.json", show_default=True, type=click.Path(),
              help="Where to write the model.")
@click.option("--force", is_flag=True, help="Replace an existing output file.")
@click.option("--quiet", is_flag=True, help="Print nothing but errors.")
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@_guard
def calibrate(static, config, mass, height, sex, subject, functional, output, force, quiet,
              debug):
    """Calibrate the subject's body model from STATIC (a static trial, or a dynamic one)."""
    from mocap_fit.io import load_trial
    from mocap_fit.model import calibrate as run_calibration

    check_output(output, force, [static])
    with warnings_on_stderr(not quiet):
        trial = load_trial(static)
        model = run_calibration(trial, config, mass=mass, height=height, sex=sex,
                                subject=parse_subject(subject), functional=functional)
    model.to_json(output)
    if not quiet:
        click.echo(f"{output}: {len(model.segments)} segments, {len(model.joints)} joints, "
                   f"{len(model.marker_labels())} markers; {model.mass:g} kg, "
                   f"{model.height:.3f} m, {model.sex}")
        for s in model.segments:
            click.echo(f"  {s.name:<11} length {s.length * 1000:6.1f} mm  mass {s.mass:6.2f} kg"
                       f"  markers {', '.join(s.markers)}")
        for n in model.notes:
            if n.kind == "functional":
                click.echo(f"  {n.text}")


def parse_flight(values: tuple[str, ...]) -> list[tuple[float, float]]:
    out = []
    for item in values:
        if item.strip().lower() == "auto":
            continue
        a, sep, b = item.partition(":")
        try:
            if not sep:
                raise ValueError
            out.append((float(a), float(b)))
        except ValueError:
            raise InputError("--flight", f"expected T0:T1 in seconds, not {item!r}") from None
    return out


def parse_range(value: str | None) -> tuple[float, float] | None:
    """``--range T0:T1`` (seconds) as (t0, t1); None where not given."""
    if value is None:
        return None
    a, sep, b = value.partition(":")
    try:
        if not sep:
            raise ValueError
        return float(a), float(b)
    except ValueError:
        raise InputError("--range", f"expected T0:T1 in seconds, not {value!r}") from None


class Progress:
    """The stage, iteration and frames of a fit as a one-line tqdm status on a terminal (stderr);
    silent with --quiet or when stderr is not a terminal."""

    def __init__(self, enabled: bool):
        self.bar = None
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=0, bar_format="mocap-fit: {desc}", file=sys.stderr,
                            leave=False)

    def __call__(self, stage: str, detail: str = "") -> None:
        if self.bar is not None:
            self.bar.set_description_str(f"{stage}: {detail}"[:100])

    def done(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def default_out_dir(trial: str):
    from pathlib import Path

    p = Path(trial)
    return p.with_name(f"{p.stem}.mocapfit")


def markers_sentence(mc: dict) -> str:
    """The CLI's line on summary.json ``marker_cleaning``: outliers found and dropped (the
    markers with the most), samples swapped back and gap samples the fit filled."""
    per = mc.get("per_marker", {})
    found = sorted(((m, c["outlier"]) for m, c in per.items() if c.get("outlier")),
                   key=lambda kv: -kv[1])
    parts = []
    if not mc.get("enabled"):
        parts.append("outliers not sought (--outliers none)")
    elif found:
        top = ", ".join(f"{m} {n}" for m, n in found[:6]) + (", ..." if len(found) > 6 else "")
        parts.append(f"{mc['outlier_samples']} outlier samples found, {mc['dropped_samples']} "
                     f"dropped ({top})" if mc.get("mode") == "drop" else
                     f"{mc['outlier_samples']} outlier samples found and kept ({top}; "
                     "--outliers drop drops them)")
    else:
        parts.append("no outlier found")
    n_sw = mc.get("swapped_samples", 0)
    if n_sw:
        parts.append(f"{n_sw} samples swapped back")
    gaps = sum(c.get("gap_filled", 0) for c in per.values())
    if gaps:
        parts.append(f"{gaps} gap samples filled by the fit")
    return ", ".join(parts) + (" (marker_events.csv)" if found or n_sw or gaps else "")


def format_summary(s: dict, out) -> str:
    def f(v, unit):
        return "n/a" if v is None else f"{v:.3g} {unit}"

    b, a = s["before"], s["after"]
    rows = [("max joint gap", "joint_gap_max_m", "m"),
            ("max gap velocity", "joint_gap_velocity_max_m_s", "m/s"),
            ("max CM error |P|", "P_max_m", "m"), ("max |ΔL|", "L_max_kg_m_s", "kg m/s"),
            ("max |ΔH|", "H_max_kg_m2_s", "kg m²/s"), ("marker RMS", "marker_rms_m", "m")]
    rng = s.get("range_s")
    part = "" if not rng else f" ({rng[0]:.3f}-{rng[1]:.3f} s of the file)"
    lines = [f"{out}: {s['frames']} frames{part} at {s['rate_hz']:g} Hz, method {s['method']}, "
             f"{s['runtime_s']:.2f} s ({s['frames_per_s']:.0f} frames/s)",
             f"  {'':<18} {'before':>14} {'after':>14}"]
    lines += [f"  {name:<18} {f(b[k], u):>14} {f(a[k], u):>14}" for name, k, u in rows]
    res = s.get("residuals")
    if res:
        rb, ra = res["before"]["overall"], res["after"]["overall"]
        lines += [f"  {name:<18} {f(rb[k], u):>14} {f(ra[k], u):>14}" for name, k, u in (
            ("peak residual F", "peak_force_n", "N"), ("RMS residual F", "rms_force_n", "N"),
            ("peak residual M", "peak_moment_n_m", "N m"),
            ("RMS residual M", "rms_moment_n_m", "N m"))]
        if not ra["frames"]:
            lines.append("  residuals: no frame in which every contact is measured")
    for note in (s.get("kinetics") or {}).get("notes", []):
        lines.append(f"  kinetics: {note}")
    dc = s.get("dynamic_consistency") or {}
    if dc.get("omega_integration_max_deg") is not None and dc.get("dL_dt_max_n") is not None:
        lines.append(f"  dynamics: ω integrates to the orientations within "
                     f"{dc['omega_integration_max_deg']:.2f}° over {dc['window_s']:g} s "
                     f"({dc['omega_integration_segment']}); max |dL/dt| "
                     f"{dc['dL_dt_max_body_weights']:.2f} body weights at "
                     f"{dc['dL_dt_at_s']:.2f} s")
    co = s.get("continuity") or {}
    if co.get("max_step_deg") is not None:
        line = (f"  continuity: largest step {co['max_step_deg']:.1f}° a frame "
                f"({co['max_step_segment']} at {co['max_step_at_s']:.2f} s), "
                f"{co['steps_over_20_deg']} over {co['step_deg']:g}°")
        if co["still_max_step_deg"] is not None:
            line += (f"; where the markers are still {co['still_max_step_deg']:.1f}° at most, "
                     f"{co['still_steps_over_5_deg']} over {co['still_step_deg']:g}°")
        lines.append(line)
    mc = s.get("marker_cleaning") or {}
    if mc:
        lines.append("  markers: " + markers_sentence(mc))
    fl = [p for p in s.get("phases", []) if p["kind"] == "flight"]
    lines.append("  flight: " + (", ".join(f"{p['start_s']:.3f}-{p['end_s']:.3f} s" for p in fl)
                                 if fl else "none"))
    ev = s.get("events") or {}
    if ev.get("detected"):
        line = f"  events: {ev['detected']} detected"
        if ev.get("file_events"):
            line += (f"; {ev['file_events_matched']} of the file's {ev['file_events']} matched, "
                     f"within {ev['max_difference_frames']} frames")
        lines.append(line)
    gait = (s.get("gait") or {}).get("both")
    if gait and "cadence_steps_min" in gait:
        g = s["gait"]
        lines.append(
            f"  gait: cadence {gait['cadence_steps_min']:.1f} steps/min, speed "
            f"{gait.get('walking_speed_m_s', float('nan')):.2f} m/s, stride "
            f"{gait.get('stride_length_m', float('nan')):.2f} m, stance L/R "
            f"{g['left'].get('stance_pct', float('nan')):.1f}/"
            f"{g['right'].get('stance_pct', float('nan')):.1f} %, double support "
            f"{gait.get('double_support_pct', float('nan')):.1f} % "
            f"({g['left']['n_cycles']} + {g['right']['n_cycles']} cycles)")
    refs = s.get("reference_intervals", [])
    lines.append("  CM/momentum reference: " + (", ".join(
        f"{r['start_s']:.3f}-{r['end_s']:.3f} s ({r['kind']})" for r in refs) if refs else "none")
        + f"; g = {s.get('gravity_m_s2', 9.80665):g} m/s²")
    return "\n".join(lines)


@main.command()
@click.argument("trial", type=click.Path())
@config_option
@click.option("--model", "model_path", type=click.Path(), help="A model.json to use as it is.")
@click.option("--static", type=click.Path(), help="A static trial to calibrate from.")
@mass_option
@height_option
@sex_option
@subject_option
@functional_option
@click.option("--method", type=click.Choice(["exact", "paper"]), default="exact",
              show_default=True, help="exact: constraints met exactly; paper: Lee et al.'s "
                                      "penalty iterations.")
@click.option("--flight", multiple=True, metavar="T0:T1",
              help="A flight interval in seconds (repeatable); default 'auto': flight where no "
                   "plate is loaded and no foot is on the floor, found from the markers.")
@click.option("--phases", type=click.Choice(["auto", "none"]), default="auto", show_default=True,
              help="auto: phases from force plates or --flight; none: no CM/momentum constraint.")
@click.option("--gravity", type=float, default=None, metavar="G",
              help="Local g, m/s² (default: the configuration's, else 9.80665).")
@click.option("--metric", type=click.Choice(["identity", "kinetic"]), default="identity",
              show_default=True, help="Stage-2 metric of the exact method.")
@smooth_option
@grf_filter_option
@kinetics_window_option
@correct_option
@outliers_option
@range_option
@click.option("--out", "out_dir", type=click.Path(), help="Output folder "
              "(default: <trial stem>.mocapfit beside the trial).")
@click.option("--force", is_flag=True, help="Replace an existing output folder.")
@click.option("--no-rrd", is_flag=True, help="Do not write the Rerun recording.")
@click.option("--no-plots", is_flag=True, help="Do not write the plots.")
@format_option
@trc_up_option
@click.option("--view", is_flag=True, help="Open the Rerun viewer on the recording.")
@click.option("--strict", is_flag=True, help="Exit with code 1 when there were warnings.")
@click.option("--quiet", is_flag=True, help="Print nothing but errors.")
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@_guard
def fit(trial, config, model_path, static, mass, height, sex, subject, functional, method,
        flight, phases, gravity, metric, smooth, grf_filter, kinetics_window, correct, outliers,
        time_range, out_dir, force, no_rrd, no_plots, table_format, trc_up, view, strict, quiet,
        debug):
    """Fit TRIAL (C3D, CSV or TRC) and write tables, plots and a Rerun recording."""
    from pathlib import Path

    from mocap_fit.options import FitOptions, OutputOptions
    from mocap_fit.process import gc_paused

    opts = FitOptions(config=config, mass=mass, height=height, sex=sex,
                      subject=parse_subject(subject), functional=functional, method=method,
                      flight=parse_flight(flight) or None, phases=phases, gravity=gravity,
                      metric=metric, smooth=smooth, grf_filter=grf_filter,
                      kinetics_window=kinetics_window, correct=correct, outliers=outliers,
                      time_range=parse_range(time_range))
    output = OutputOptions(rrd=not no_rrd, plots=not no_plots, fmt=table_format,
                           trc_up=trc_up, force=force)
    if model_path and static:
        raise InputError("--model", "give --model or --static, not both")
    out = Path(out_dir) if out_dir else default_out_dir(trial)
    if out.exists() and not force:
        raise InputError(out, "already exists (use --force to replace it)")
    progress = Progress(not quiet)
    try:
        # the fit's imports and its work with the garbage collector paused: its passes over
        # numpy's, scipy's and numba's objects are a tenth of a walk's run (mocap_fit.process)
        with warnings_on_stderr(not quiet, progress), gc_paused():
            from mocap_fit.pipeline import fit_trial

            res = fit_trial(trial, model=model_path, static=static, options=opts,
                            progress=progress)
        progress("writing", str(out))
        res.save(out, output)
    finally:
        progress.done()
    summary = res.summary()
    if not quiet:
        click.echo(format_summary(summary, out))
        if not no_rrd:
            click.echo(f"  recording: {out / (Path(trial).stem + '.rrd')} "
                       f"(open with: rerun {out / (Path(trial).stem + '.rrd')})")
    if view and not no_rrd:
        import subprocess

        subprocess.Popen([sys.executable, "-m", "rerun", str(out / (Path(trial).stem + ".rrd"))])
    if strict and summary["warnings"]:
        sys.exit(1)


@main.command()
@click.argument("inputs", nargs=-1, required=True)
@click.option("-j", "--jobs", type=int, default=None, help="Parallel processes (default: all "
              "cores).")
@click.option("--static", type=click.Path(), help="One static trial calibrating every trial.")
@click.option("--model", "model_path", type=click.Path(), help="One model.json for every trial.")
@config_option
@mass_option
@height_option
@sex_option
@subject_option
@functional_option
@click.option("--method", type=click.Choice(["exact", "paper"]), default="exact",
              show_default=True)
@click.option("--flight", multiple=True, metavar="T0:T1",
              help="A flight interval in seconds (repeatable), the same for every trial; default "
                   "'auto' (each trial's own, from its plates and markers).")
@click.option("--phases", type=click.Choice(["auto", "none"]), default="auto", show_default=True)
@click.option("--gravity", type=float, default=None, metavar="G",
              help="Local g, m/s² (default: the configuration's, else 9.80665).")
@click.option("--metric", type=click.Choice(["identity", "kinetic"]), default="identity",
              show_default=True, help="Stage-2 metric of the exact method.")
@smooth_option
@grf_filter_option
@kinetics_window_option
@correct_option
@outliers_option
@range_option
@click.option("--out", "out_dir", type=click.Path(), help="Folder for the outputs and "
              "batch_summary.csv (default: each trial's folder; the summary in the current one).")
@click.option("--force", is_flag=True, help="Refit trials that are up to date.")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="Run on a Dask cluster: tcp://HOST:PORT, or 'dask' for a local one.")
@click.option("--no-rrd", is_flag=True, help="Do not write Rerun recordings.")
@click.option("--no-plots", is_flag=True, help="Do not write plots.")
@format_option
@trc_up_option
@click.option("--view", is_flag=True, help="Open the Rerun viewer on every recording written.")
@click.option("--strict", is_flag=True, help="Exit with code 1 when a trial had warnings.")
@click.option("--quiet", is_flag=True, help="Print nothing but errors.")
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@_guard
def batch(inputs, jobs, static, model_path, config, mass, height, sex, subject, functional,
          method, flight, phases, gravity, metric, smooth, grf_filter, kinetics_window, correct,
          outliers, time_range, out_dir, force, scheduler, no_rrd, no_plots, table_format,
          trc_up, view, strict, quiet, debug):
    """Fit every trial in INPUTS (files, folders or globs); one bad trial never stops the rest.

    Exit code 1 when any trial failed."""
    from mocap_fit.batch import format_table, run_batch
    from mocap_fit.options import FitOptions, OutputOptions

    if model_path and static:
        raise InputError("--model", "give --model or --static, not both")
    opts = FitOptions(config=config, mass=mass, height=height, sex=sex,
                      subject=parse_subject(subject), functional=functional, method=method,
                      flight=parse_flight(flight) or None, phases=phases, gravity=gravity,
                      metric=metric, smooth=smooth, grf_filter=grf_filter,
                      kinetics_window=kinetics_window, correct=correct, outliers=outliers,
                      time_range=parse_range(time_range))
    output = OutputOptions(rrd=not no_rrd, plots=not no_plots, fmt=table_format, trc_up=trc_up)
    rows = run_batch(list(inputs), out=out_dir, jobs=jobs, static=static, model=model_path,
                     force=force, scheduler=scheduler, options=opts, output=output,
                     progress=not quiet)
    if not quiet:
        click.echo(format_table(rows))
    for r in rows:
        if r["status"] == "error":
            click.echo(f"mocap-fit: {r['error']}", err=True)
    if view and not no_rrd:
        import subprocess
        from pathlib import Path

        rrds = [str(p) for r in rows if r["status"] == "ok" for p in Path(r["out"]).glob("*.rrd")]
        if rrds:
            subprocess.Popen([sys.executable, "-m", "rerun", *rrds])
    if any(r["status"] == "error" for r in rows):
        sys.exit(1)
    if strict and any(r.get("warnings") for r in rows if r["status"] == "ok"):
        sys.exit(1)


@main.command()
@click.argument("out_dir", type=click.Path())
@click.option("--force", is_flag=True, help="Replace the angle files the fit wrote.")
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@_guard
def angles(out_dir, force, debug):
    """Recompute the joint and segment angles of a finished fit in OUT_DIR (no refit)."""
    from mocap_fit.report.load import recompute_angles

    for p in recompute_angles(out_dir, force=force):
        click.echo(f"written: {p}")


@main.command()
@click.argument("trial", type=click.Path())
@config_option
@click.option("--model", "model_path", type=click.Path(),
              help="A model.json whose foot and pelvis markers to use.")
@click.option("--flight", multiple=True, metavar="T0:T1",
              help="A flight interval in seconds (repeatable), as for a fit.")
@click.option("--plate-threshold", "plate_threshold", default="20:10", show_default=True,
              metavar="ON:OFF", help="A plate's vertical force (N, its unloaded offset "
              "removed) at which a foot strike starts a contact, and below which a foot off "
              "ends it.")
@click.option("--csv", "csv_path", type=click.Path(), help="Also write the events to this CSV "
              "(time,frame,side,event,source, as a fit's events.csv).")
@click.option("--force", is_flag=True, help="Replace an existing --csv file.")
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@_guard
def events(trial, config, model_path, flight, plate_threshold, csv_path, force, debug):
    """Detect the gait events (foot strike, foot off) and a jump's take-off and landing of
    TRIAL, without fitting it, and print them beside the file's own (C3D EVENT group)."""
    from pathlib import Path

    from mocap_fit.fit.events import compare_events, trial_events
    from mocap_fit.io import load_trial
    from mocap_fit.model import BodyModel
    from mocap_fit.model.config import load_config

    if csv_path:
        check_output(csv_path, force, [trial])
    tr = load_trial(trial)
    model = BodyModel.from_json(model_path) if model_path else None
    cfg = load_config(config) if config or model is None else None
    on, sep, off = plate_threshold.partition(":")
    try:
        plate_n = (float(on), float(off) if sep else float(on) / 2.0)
        if not (plate_n[0] > 0 and 0 < plate_n[1] <= plate_n[0]):
            raise ValueError
    except ValueError:
        raise InputError("--plate-threshold", f"expected ON:OFF in N with 0 < OFF <= ON, not "
                                              f"{plate_threshold!r}") from None
    warns = list(tr.warnings)
    found = trial_events(tr, model, cfg, parse_flight(flight) or None, warns, plate_n)
    for w in warns:
        click.echo(f"warning: {w}", err=True)
    rate = tr.rate
    click.echo(f"{'time_s':>8} {'frame':>6}  {'side':<7} {'event':<12} {'source':<8}")
    for e in found:
        click.echo(f"{e.time:8.3f} {tr.first_frame + e.frame(rate):6d}  {e.side:<7} "
                   f"{e.kind:<12} {e.source:<8}")
    rows = compare_events(tr.events, found, rate)
    if rows:
        click.echo(f"\nthe file's events against ours ({len(tr.events)} in the file):")
        click.echo(f"{'file_s':>8} {'ours_s':>8} {'diff_frames':>11}  {'side':<7} {'event':<12}")
        for r in rows:
            ours = "—" if r["time_ours_s"] is None else f"{r['time_ours_s']:.3f}"
            diff = "—" if r["difference_frames"] is None else f"{r['difference_frames']:+d}"
            click.echo(f"{r['time_file_s']:8.3f} {ours:>8} {diff:>11}  {r['side']:<7} "
                       f"{r['event']:<12}")
        diffs = [abs(r["difference_frames"]) for r in rows if r["difference_frames"] is not None]
        click.echo(f"{len(diffs)} of {len(rows)} matched" + (f", within {max(diffs)} frames"
                                                             if diffs else ""))
    elif not tr.events:
        click.echo("\n(the file stores no events)")
    if csv_path:
        from mocap_fit.io.tables import atomic_write_bytes, table_bytes
        from mocap_fit.report.tables import arrow_table, events_frame

        atomic_write_bytes(Path(csv_path), table_bytes(arrow_table(
            events_frame(found + list(tr.events), rate, tr.first_frame))))
        click.echo(f"written: {csv_path}")


@main.command()
@click.argument("out_dir", type=click.Path())
@click.option("--force", is_flag=True, help="Replace the kinetics files the fit wrote.")
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@_guard
def kinetics(out_dir, force, debug):
    """Recompute the kinetics of a finished fit in OUT_DIR from its kinematics and its trial
    (joint_loads, residuals and their plots; no refit)."""
    from mocap_fit.report.load import recompute_kinetics

    for p in recompute_kinetics(out_dir, force=force):
        click.echo(f"written: {p}")


@main.command()
@click.option("--out", "out", default="paper_reproduction", show_default=True,
              type=click.Path(), help="Folder for paper.md, single_frame.csv and plots.")
@click.option("--force", is_flag=True, help="Replace an existing folder.")
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@_guard
def paper(out, force, debug):
    """Reproduce the paper's three-link results; print its figures beside ours."""
    from pathlib import Path

    from mocap_fit.paper import write_report

    out = Path(out)
    if out.exists() and not force:
        raise InputError(out, "already exists (use --force to replace it)")
    click.echo(write_report(out))
    click.echo(f"\nwritten: {out / 'paper.md'}, {out / 'single_frame.csv'}, {out / 'plots'}")


@main.command()
@click.argument("kind", type=click.Choice(["planar3", "flight", "jump", "cmj", "squat",
                                           "static"]))
@click.option("--out", "out", required=True, type=click.Path(), help="The C3D file to write.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
@click.option("--force", is_flag=True, help="Replace existing files.")
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@_guard
def simulate(kind, out, seed, force, debug):
    """Write a synthetic trial with exact ground truth (KIND: planar3, flight, jump, cmj,
    squat, static)."""
    from mocap_fit.simulate import simulate as run

    info = run(kind, out, seed=seed, force=force)
    click.echo(f"{info['c3d']}: {info['frames']} frames at {info['rate']:g} Hz; true model "
               f"{info['model']}" + (f"; ground truth {info['truth']}" if info["truth"] else ""))


if __name__ == "__main__":  # pragma: no cover
    main()
