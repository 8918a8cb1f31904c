"""The whole fit of one trial: :func:`fit_trial` -> :class:`FitResult`.

io (trial) -> model (calibration or model.json) -> fit (independent fit, stage 1, stage 2) ->
report (:meth:`FitResult.save`). The CLI's ``mocap-fit TRIAL`` is a thin shell over this.

Residual norms reported (per frame, before and after):

- joint gap |Δr_ij| (m) and gap velocity |Δv_ij| (m/s), per joint;
- P: |r_c* − Σ m_i r_ci / M| (m), the CM error (the paper's P divided by M);
- L: |M v_c* − Σ m_i v_ci| (kg m/s);
- H: |H* − H| (kg m²/s);
- marker residual: |predicted − measured| (m).

P, L and H exist only where the CM reference applies (a flight phase, or force plates); the
"before" state is the independent fit with velocities from the same differentiator, NaN where a
segment is undetermined.
"""

from __future__ import annotations

import logging
import time as _time
import warnings as _warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from mocap_fit.errors import InputError
from mocap_fit.fit.blend import cm_target
from mocap_fit.fit.determination import WEAK_M2, determination
from mocap_fit.fit.exact1 import exact_stage1
from mocap_fit.fit.independent import independent_fit
from mocap_fit.fit.kinematics import (
    State,
    angular_momentum,
    com,
    gap_velocities,
    joint_gaps,
    joint_positions,
    linear_momentum,
    marker_residuals,
    predicted_markers,
)
from mocap_fit.fit.problem import Problem, build_problem
from mocap_fit.fit.reference import G0, Phase, com_reference
from mocap_fit.fit.stage1 import Schedule, algo_p
from mocap_fit.fit.stage2 import (
    DIFFERENTIATOR_S,
    VelocitySchedule,
    algo_v,
    continued_reference,
    differentiate,
    exact_stage2,
    momentum_reference,
)
from mocap_fit.geometry.quaternion import quat_to_matrix
from mocap_fit.model.body import BodyModel
from mocap_fit.model.calibrate import calibrate
from mocap_fit.options import FitOptions, OutputOptions
from mocap_fit.runs import intervals
from mocap_fit.trial import Trial

log = logging.getLogger(__name__)


@dataclass
class FitResult:
    """Everything a fit produces (SI units, lab frame). See :meth:`save` for the files."""

    trial: Trial
    model: BodyModel
    problem: Problem
    method: str
    before: State
    after: State
    ref_com: np.ndarray  # (F, 3) r_c*, NaN where no reference
    ref_vel: np.ndarray
    ref_valid: np.ndarray  # (F,)
    ref_L: np.ndarray  # (F, 3)
    ref_H: np.ndarray  # (F, 3)
    mom_valid: np.ndarray  # (F,)
    phases: list[Phase]
    reference_source: str
    iterations: dict
    runtime_s: float
    warnings: list[str] = field(default_factory=list)
    before_valid: np.ndarray | None = None  # (F, S) determined in the independent fit
    determination: np.ndarray | None = None  # (F, S) λ_min of the normal-equation block, m²
    roll_prior: np.ndarray | None = None  # (F, S) roll taken from the roll reference
    gravity: float = G0
    reference_intervals: list = field(default_factory=list)  # [(start, stop, kind)]
    #: {start frame: (k, its estimate, the estimate's standard error)} per plate interval, each
    #: (P, 3) (Reference.force_bias)
    force_bias: dict = field(default_factory=dict)
    smoothing: dict | None = None  # --smooth: cut-offs (Hz) per segment, iterations; None: off
    # the model corrected from a first pass's reference estimates: {first_pass, applied}
    corrections: dict | None = None
    orientation_sd: np.ndarray | None = None  # (F, S) smoother's posterior SD, rad
    step_s: dict = field(default_factory=dict)  # wall time of the main steps, s
    grf_filter: str = "matched"  # the kinetics' GRF filter (mocap_fit.kinetics)
    kinetics_window: float = DIFFERENTIATOR_S  # the kinetics' differentiator window, s
    # --range: the fitted frames' first and last times in the file's own time, s; None: all
    time_range_s: tuple[float, float] | None = None
    free_fit: tuple | None = None  # (q, r) of the jointed fit without the CM reference (exact)
    events: list = field(default_factory=list)  # detected Events (mocap_fit.fit.events)
    # the marker samples dropped and swapped before the fit (mocap_fit.fit.outliers), and the
    # file's markers (F, M, 3) before that; ``trial`` holds the markers the fit used
    cleaning: object = None
    raw_markers: np.ndarray | None = None
    gait_markers: object = None  # the markers the events came from (GaitMarkers)
    _cache: dict = field(default_factory=dict, repr=False, compare=False)  # derived arrays

    def determined(self) -> np.ndarray:
        """(F, S) orientation determined by the data (λ_min ≥ WEAK_M2) or by the roll rule."""
        det = self.determination >= WEAK_M2
        return det | self.roll_prior if self.roll_prior is not None else det

    # -- derived arrays -----------------------------------------------------------------------
    @property
    def time(self) -> np.ndarray:
        return self.trial.time

    @property
    def frames(self) -> np.ndarray:
        return self.trial.first_frame + np.arange(self.trial.n_frames)

    def residuals(self, state: State) -> dict[str, np.ndarray]:
        """Per-frame residual norms of a state (see the module docstring); computed once per
        state (the states of a result are not modified after the fit)."""
        key = id(state)
        if key in self._cache and self._cache[key][0] is state:
            return self._cache[key][1]
        prob = self.problem
        R = state.R
        gaps = np.linalg.norm(joint_gaps(prob, R, state.r), axis=-1)
        gapv = np.linalg.norm(gap_velocities(prob, R, state.w, state.v), axis=-1)
        p = np.linalg.norm(self.ref_com - com(prob, state.r), axis=-1)
        lres = np.linalg.norm(self.ref_L - linear_momentum(prob, state.v), axis=-1)
        hres = np.linalg.norm(self.ref_H - angular_momentum(prob, R, state.r, state.w, state.v),
                              axis=-1)
        p[~self.ref_valid] = np.nan
        lres[~self.ref_valid] = np.nan
        hres[~self.mom_valid] = np.nan
        mres = marker_residuals(prob, R, state.r)
        out = {"gap": gaps, "gap_velocity": gapv, "P": p, "L": lres, "H": hres, "marker": mres}
        self._cache[key] = (state, out)
        return out

    def joint_angles(self) -> tuple[list[str], np.ndarray]:
        """Joint names and ISB joint angles (F, J, 3) of the fitted state, degrees (flexion,
        adduction, internal rotation: see :mod:`mocap_fit.fit.angles`)."""
        if "joint_angles" not in self._cache:
            from mocap_fit.fit.angles import joint_angles

            self._cache["joint_angles"] = joint_angles(self.model, self.after.R)
        return self._cache["joint_angles"]

    def kinetics(self):
        """Joint loads and residual wrenches of the fit (:mod:`mocap_fit.kinetics`), computed
        once."""
        if "kinetics" not in self._cache:
            from mocap_fit.kinetics.dynamics import compute_kinetics, phase_kind

            self._cache["kinetics"] = compute_kinetics(
                self.problem, self.trial, self.model, self.before, self.after,
                phase_kind(self.phases, self.trial.n_frames), self.gravity, self.grf_filter,
                spans=[(a, b) for a, b, _ in self.reference_intervals],
                contacts=self.foot_stances(), window_s=self.kinetics_window)
        return self._cache["kinetics"]

    def segment_angles(self) -> tuple[list[str], np.ndarray]:
        """Segment names and lab angles (F, S, 3) of the fitted state, degrees (tilt,
        obliquity, rotation relative to the progression frame)."""
        if "segment_angles" not in self._cache:
            from mocap_fit.fit.angles import segment_angles

            self._cache["segment_angles"] = segment_angles(self.model, self.after.R,
                                                               self.after.r)
        return self._cache["segment_angles"]

    def joint_centres(self, state: State) -> np.ndarray:
        """(F, J, 3) joint centres: the mean of the parent's and the child's estimate."""
        a, b = joint_positions(self.problem, state.R, state.r)
        return 0.5 * (a + b)

    def fitted_markers(self) -> tuple[list[str], np.ndarray]:
        """Model marker labels and their fitted positions (F, M, 3)."""
        if "fitted_markers" not in self._cache:
            pred = predicted_markers(self.problem, self.after.R, self.after.r)
            labels, cols = [], []
            for k, labs in enumerate(self.problem.labels):
                for m, lab in enumerate(labs):
                    labels.append(lab)
                    cols.append(pred[:, k, m])
            self._cache["fitted_markers"] = (labels, np.stack(cols, axis=1))
        return self._cache["fitted_markers"]

    def marker_events(self) -> list:
        """The marker events (:class:`mocap_fit.fit.outliers.MarkerEvent`) in time order: the
        samples dropped and the swaps undone before the fit, and the model markers' gaps in the
        file that the fitted markers fill (gap_filled)."""
        from mocap_fit.fit.outliers import gap_events

        if "marker_events" not in self._cache:
            labels, pos = self.fitted_markers()
            raw = self.trial.markers if self.raw_markers is None else self.raw_markers
            index = self.trial.index()
            cols = np.array([index.get(lab, -1) for lab in labels], dtype=int)
            file = np.full(pos.shape, np.nan)
            file[:, cols >= 0] = raw[:, cols[cols >= 0]]
            ev = list(self.cleaning.events) if self.cleaning is not None else []
            ev += gap_events(file, pos, labels)
            self._cache["marker_events"] = sorted(ev, key=lambda e: (e.start, e.marker, e.kind))
        return self._cache["marker_events"]

    def cleaning_summary(self) -> dict:
        """summary.json ``marker_cleaning``: the options, the samples dropped and swapped, and
        per marker the samples of each kind (gap_filled included); ``enabled`` false with
        ``outliers="none"``."""
        from mocap_fit.fit.outliers import event_counts

        per = event_counts(self.marker_events())
        if self.cleaning is None:
            return {"enabled": False, "per_marker": per}
        return {"enabled": True, **self.cleaning.summary(), "per_marker": per}

    def summary(self) -> dict:
        """The content of summary.json."""
        def block(state: State) -> dict:
            res = self.residuals(state)

            def mx(x):
                x = np.asarray(x, dtype=float)
                return None if not np.isfinite(x).any() else float(np.nanmax(x))

            gaps = res["gap"]
            rms = (float(np.sqrt(np.nanmean(gaps ** 2))) if np.isfinite(gaps).any() else None)
            mk = res["marker"]
            return {
                "joint_gap_max_m": mx(gaps), "joint_gap_rms_m": rms,
                "joint_gap_velocity_max_m_s": mx(res["gap_velocity"]),
                "P_max_m": mx(res["P"]), "L_max_kg_m_s": mx(res["L"]),
                "H_max_kg_m2_s": mx(res["H"]),
                "marker_rms_m": (float(np.sqrt(np.nanmean(mk ** 2)))
                                 if np.isfinite(mk).any() else None),
            }

        t = self.time
        return {
            "trial": str(self.trial.source) if self.trial.source else None,
            "frames": self.trial.n_frames, "rate_hz": self.trial.rate, "method": self.method,
            "range_s": None if self.time_range_s is None else list(self.time_range_s),
            "subject": {"mass_kg": self.model.mass, "height_m": self.model.height,
                        "sex": self.model.sex},
            "phases": [{"kind": p.kind, "start_s": float(t[p.start]),
                        "end_s": float(t[p.stop - 1])} for p in self.phases],
            "reference": self.reference_source,
            "reference_intervals": [{"kind": k, "start_s": float(t[a]), "end_s": float(t[b - 1]),
                                     **self.force_bias_summary(a)}
                                    for a, b, k in self.reference_intervals],
            "before": block(self.before), "after": block(self.after),
            "gravity_m_s2": self.gravity,
            "determination": self.determination_summary(),
            "events": self.events_summary(),
            "gait": self.gait_summary(),
            **self.kinetics_summary(),
            "consistency_cost": self.consistency_cost(),
            "dynamic_consistency": self.dynamic_consistency(),
            "continuity": self.continuity(),
            "reference_estimates": {**self.reference_estimates()[0],
                                    **(self.corrections or {})},
            "marker_cleaning": self.cleaning_summary(),
            "smoothing": self.smoothing,
            "iterations": self.iterations, "runtime_s": self.runtime_s, "step_s": self.step_s,
            "frames_per_s": self.trial.n_frames / self.runtime_s if self.runtime_s else None,
            "warnings": self.warnings,
        }

    def bias_force(self) -> np.ndarray:
        """(F, 3) N: the force error the CM reference allowed for, Σ_p k_p F_z,p of the plates
        (as the kinetics filter them) inside each plate interval (:mod:`mocap_fit.fit.reference`,
        "Force bias"), zero elsewhere. The residual force after the fit is this, to rounding,
        inside those intervals."""
        out = np.zeros((self.trial.n_frames, 3))
        fz = self.kinetics().external.force[..., 2]  # (F, P)
        for a, b, _ in self.reference_intervals:
            if a in self.force_bias:
                out[a:b] = np.nan_to_num(fz[a:b]) @ np.nan_to_num(self.force_bias[a][0])
        return out

    def force_bias_summary(self, start: int) -> dict:
        """The force bias the CM reference allowed for on the interval from frame ``start``,
        per plate loaded in it (:mod:`mocap_fit.fit.reference`, "Force bias"), or nothing for a
        flight."""
        if start not in self.force_bias:
            return {}
        k, est, se = self.force_bias[start]
        weight = self.model.mass * self.gravity
        return {"force_bias": [
            {"plate": p.index, "per_vertical_force": [float(x) for x in k[i]],
             "at_body_weight_n": [float(x * weight) for x in k[i]],
             "estimate": [float(x) for x in est[i]], "estimate_se": [float(x) for x in se[i]]}
            for i, p in enumerate(self.trial.force_plates) if np.isfinite(k[i]).all()]}

    def foot_stances(self) -> np.ndarray | None:
        """(F, n_feet) each foot segment on a support as the phases had it where the trial is a
        walk or run (:func:`mocap_fit.fit.events.gait_contacts`), else None (the markers'
        contact rule decided the phases)."""
        from mocap_fit.fit.events import foot_sides, gait_contacts

        names = self.problem.names
        feet = [self.problem.meas[:, s] for s, n in enumerate(names) if n.startswith("foot")]
        c = gait_contacts(self.trial, feet, self.events, foot_sides(names))
        return None if c is None else c[0]

    def gait(self) -> dict | None:
        """Spatio-temporal parameters (:func:`mocap_fit.fit.gait.spatiotemporal`) from the
        detected events, or None where no side has a complete gait cycle; computed once."""
        if "gait" not in self._cache:
            from mocap_fit.fit.gait import spatiotemporal

            gm = self.gait_markers
            g = None
            if gm is not None and self.events:
                g = spatiotemporal(self.events, gm.heel, gm.toe, self.trial.rate)
                if not (g["left"]["n_cycles"] or g["right"]["n_cycles"]):
                    g = None
            self._cache["gait"] = g
        return self._cache["gait"]

    def gait_summary(self) -> dict | None:
        """summary.json ``gait``: the per-side and mean parameters without the per-cycle rows
        (gait.json has them)."""
        g = self.gait()
        if g is None:
            return None
        return {side: {k: v for k, v in g[side].items() if k != "cycles"}
                for side in ("left", "right", "both")}

    def events_summary(self) -> dict:
        """summary.json ``events``: counts by kind and source, and how the detected events
        compare with the file's own (:func:`mocap_fit.fit.events.compare_events`)."""
        from mocap_fit.fit.events import compare_events

        counts: dict = {}
        for e in self.events:
            key = f"{e.kind} ({e.source})"
            counts[key] = counts.get(key, 0) + 1
        cmp = compare_events(self.trial.events, self.events, self.trial.rate)
        diffs = [r["difference_frames"] for r in cmp if r["difference_frames"] is not None]
        return {"detected": len(self.events), "by_kind": counts,
                "file_events": len(self.trial.events),
                "file_events_matched": len(diffs),
                "max_difference_frames": max((abs(d) for d in diffs), default=None)}

    def reference_estimates(self) -> tuple[dict, list[str]]:
        """The force-plate reference's errors estimated from the trial, and the warnings they
        give (:mod:`mocap_fit.kinetics.estimates`), computed once."""
        if "estimates" not in self._cache:
            from mocap_fit.kinetics.estimates import reference_estimates

            self._cache["estimates"] = reference_estimates(
                self.problem, self.trial, self.model, self.free_fit, self.after.q,
                self.kinetics(), self.gravity)
        return self._cache["estimates"]

    def dynamic_consistency(self) -> dict:
        """summary.json ``dynamic_consistency`` of the fitted motion: ω integrated over 0.1 s
        against the orientation change, and the largest |dL/dt|
        (:func:`mocap_fit.fit.consistency.consistency_summary`), computed once."""
        if "dynamic_consistency" not in self._cache:
            from mocap_fit.fit.consistency import consistency_summary

            a = self.after
            self._cache["dynamic_consistency"] = consistency_summary(
                a.q, a.w, linear_momentum(self.problem, a.v), self.trial.rate,
                self.problem.total_mass, self.gravity, self.problem.names, self.time)
        return self._cache["dynamic_consistency"]

    def continuity(self) -> dict:
        """summary.json ``continuity`` of the fitted orientations: the largest frame-to-frame
        steps, and the steps where a segment's markers are still
        (:func:`mocap_fit.fit.consistency.continuity_summary`), computed once."""
        if "continuity" not in self._cache:
            from mocap_fit.fit.consistency import continuity_summary

            prob = self.problem
            self._cache["continuity"] = continuity_summary(
                self.after.q, prob.meas, prob.weight > 0, prob.names, self.time,
                joints=(self.joint_centres(self.after), prob.parent, prob.child))
        return self._cache["continuity"]

    def consistency_cost(self) -> dict | None:
        """What the physical consistency cost (summary.json ``consistency_cost``): the marker RMS
        of the jointed fit without the CM and momentum reference (the exact method's pre-fit)
        and of the fit, and how far the joint angles moved between them (max and RMS, degrees,
        over every joint, angle and frame). None for the paper method (it has no such fit).
        Computed once."""
        if self.free_fit is None:
            return None
        if "consistency_cost" not in self._cache:
            self._cache["consistency_cost"] = self._consistency_cost()
        return self._cache["consistency_cost"]

    def _consistency_cost(self) -> dict:
        from mocap_fit.fit.angles import joint_angles

        prob = self.problem
        qf, rf = self.free_fit
        Rf = quat_to_matrix(qf)
        free = marker_residuals(prob, Rf, rf)
        fit = self.residuals(self.after)["marker"]
        _, a0 = joint_angles(self.model, Rf)
        _, a1 = self.joint_angles()
        d = (a1 - a0 + 180.0) % 360.0 - 180.0

        def rms(x):
            return float(np.sqrt(np.nanmean(x ** 2))) if np.isfinite(x).any() else None

        return {"marker_rms_unconstrained_m": rms(free), "marker_rms_m": rms(fit),
                "joint_angle_max_change_deg": float(np.nanmax(np.abs(d)))
                if np.isfinite(d).any() else None,
                "joint_angle_rms_change_deg": rms(d)}

    def kinetics_summary(self) -> dict:
        """``residuals`` and ``kinetics`` (options, unknown loads) of summary.json."""
        from mocap_fit.fit.savgol import savgol_cutoff_hz
        from mocap_fit.kinetics.dynamics import residual_summary

        kin = self.kinetics()
        return {"residuals": residual_summary(kin, self.reference_intervals, self.time,
                                              self.gravity),
                "kinetics": {"grf_filter": kin.external.grf_filter,
                             "threshold_n": kin.external.threshold_n,
                             "window_s": self.kinetics_window,
                             "differentiator": (
                                 f"Savitzky-Golay, cubic, window {self.kinetics_window:g} s "
                                 f"({kin.external.window} frames), on v and ω"),
                             "cutoff_hz": savgol_cutoff_hz(kin.external.window, self.trial.rate),
                             "notes": kin.notes}}

    def determination_summary(self) -> dict:
        """Per segment: % of frames determined, weak frames, roll-rule frames, min λ (m²)."""
        if self.determination is None:
            return {}
        ok = self.determined()
        out = {}
        for s, name in enumerate(self.problem.names):
            lam = self.determination[:, s]
            out[name] = {"determined_pct": float(100.0 * ok[:, s].mean()),
                         "weak_frames": int((~ok[:, s]).sum()),
                         "roll_from_reference_frames": int(self.roll_prior[:, s].sum())
                         if self.roll_prior is not None else 0,
                         "min_m2": float(lam.min()) if lam.size else None}
        return out

    def save(self, out_dir: str | Path, output: OutputOptions | None = None,
             **output_values) -> Path:
        """Write every output file into ``out_dir`` atomically (``docs/outputs.md``), as
        ``output`` says (:class:`mocap_fit.options.OutputOptions`: the recording, the plots,
        the tables' format, the TRC's vertical axis, replacing an existing folder); keyword
        arguments named as its fields (``rrd=False``) update it."""
        from mocap_fit.report.save import save_result

        out = output if output is not None else OutputOptions()
        if output_values:
            out = replace(out, **output_values)
        return save_result(self, Path(out_dir), **out.save_arguments())


def _resolve_model(trial: Trial, model, static, config, mass, height, sex, subject,
                   functional=None) -> BodyModel:
    from mocap_fit.io import load_trial

    if model is not None:
        if functional is not None:
            raise InputError("--functional", "give --functional with a calibration, not with "
                                             "--model")
        if isinstance(model, BodyModel):
            return model
        return BodyModel.from_json(Path(model))
    st = trial if static is None else static if isinstance(static, Trial) else load_trial(static)
    if functional is not None and str(functional) == "self":
        functional = trial  # for a fit, "self" is the fitted trial (not the static)
    # the configuration's functional = "self" (cmu41) also stands for the fitted trial
    return calibrate(st, config, mass=mass, height=height, sex=sex, subject=subject,
                     functional=functional, self_trial=trial)


def model_config(config, model: BodyModel, warns: list[str]):
    """The configuration of the fit (``config``, else the one the model was calibrated with),
    loaded once, or None when neither is known or it cannot be read (with a warning)."""
    from mocap_fit.model.config import Config, load_config

    source = config if config is not None else model.config
    if source is None or isinstance(source, Config):
        return source
    try:
        return load_config(source)
    except InputError as exc:
        warns.append(f"configuration not used for joint-centre rules or g ({exc})")
        return None


#: --outliers: drop the outliers found, report them only, or seek none


def clean_trial(trial: Trial, model: BodyModel, cfg, outliers: str):
    """The trial with its swaps undone and, with ``outliers="drop"``, its marker outliers
    dropped (:func:`mocap_fit.fit.outliers.clean_markers`, thresholds from the configuration's
    ``[outliers]`` table), and the Cleaning; the trial itself and None with ``outliers="none"``.
    """
    from dataclasses import replace

    from mocap_fit.fit.outliers import OutlierOptions, clean_markers

    table = cfg.outliers if cfg is not None else {}
    where = f"{cfg.path or cfg.name} [outliers]" if cfg is not None else "[outliers]"
    opt = OutlierOptions.from_mapping(table, where)
    if outliers == "none" or not opt.enabled:
        return trial, None
    cleaning = clean_markers(trial.markers, trial.labels,
                             [list(s.markers) for s in model.segments], trial.index(),
                             trial.rate, opt, drop=outliers == "drop")
    if not cleaning.events:
        return trial, cleaning
    return replace(trial, markers=cleaning.markers), cleaning


def _gravity(gravity, cfg) -> float:
    """--gravity, else the configuration's ``gravity``, else 9.80665 m/s²."""
    if gravity is None:
        gravity = cfg.gravity if cfg is not None and cfg.gravity is not None else G0
    from mocap_fit import validate

    return validate.number(gravity, "--gravity", "local g (m/s²)", "gravity_m_s2")


def rule_joint_centres(trial: Trial, model: BodyModel, cfg, subject: dict | None
                       ) -> np.ndarray | None:
    """The model's joint centres in every frame by the configuration's rules, or None without a
    configuration."""
    from mocap_fit import validate
    from mocap_fit.model.config import joint_centres, with_joint_rules

    if cfg is None:
        return None
    if model.functional:
        cfg = with_joint_rules(cfg, model.functional)
    sub = {**cfg.defaults, **trial.subject, **model.measurements}
    sub.update(validate.subject({k: v for k, v in (subject or {}).items() if v is not None},
                                "--subject"))
    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore", RuntimeWarning)
        return joint_centres(trial, cfg, [j.name for j in model.joints], sub, model.sex)


def before_state(prob: Problem, ind, rate: float) -> State:
    """The "before" state: the independent fit ``ind``, differentiated as the fit is. A segment
    with one valid marker (a Plug-in Gait hand) keeps its reference's orientation and its
    marker-given CM there."""
    has_marker = (prob.weight.sum(axis=-1) > 0)[..., None]
    qb = np.where(has_marker, ind.q_init, np.nan)
    rb = np.where(has_marker, ind.r_init, np.nan)
    wb, vb = differentiate(qb, rb, rate)
    return State(qb, rb, wb, vb)


def _fit_options(options: FitOptions | None, values: dict) -> FitOptions:
    """``options`` (default ``FitOptions()``) updated by the keyword arguments ``values``."""
    base = options if options is not None else FitOptions()
    return base.updated(**values) if values else base


def fit_trial(trial: str | Path | Trial, model: BodyModel | str | Path | None = None,
              static: str | Path | Trial | None = None, options: FitOptions | None = None, *,
              schedule: Schedule | None = None, velocity_schedule: VelocitySchedule | None = None,
              progress=None, _log: bool = True, **option_values) -> FitResult:
    """Fit a trial: the independent fit, stage 1 and stage 2.

    Parameters
    ----------
    trial : path or Trial
    model : BodyModel or a model.json path (its markers define the segments; no config needed)
    static : a static trial to calibrate from (else the trial itself calibrates the model)
    options : every option of the fit (:class:`mocap_fit.options.FitOptions`, validated when
        made); default ``FitOptions()``. Keyword arguments named as its fields update it:
        ``fit_trial(t, method="paper")`` is ``fit_trial(t, options=FitOptions(method="paper"))``.
        The options, as its fields are named:
    config, mass, height, sex, subject : calibration options (see :func:`calibrate`)
    method : "exact" (constraints met exactly) or "paper" (Algo_p and Algo_v penalties)
    flight : explicit flight intervals in seconds [(t0, t1), ...]
    phases : "auto" (from force plates or ``flight``) or "none" (no CM/momentum constraint)
    metric : stage-2 metric of the exact method, "identity" or "kinetic"
    gravity : local g, m/s² (default: the configuration's ``gravity``, else 9.80665)
    progress : callable(stage: str, detail: str) or None
    functional : a range-of-motion trial (path or Trial), or "self" (this trial), for functional
        hips, shoulders and knees in the calibration (:mod:`mocap_fit.model.functional`)
    smooth : "none" (each frame on its own, then Savitzky-Golay), "auto" or a cut-off in Hz:
        the exact method's trajectory smoother (:mod:`mocap_fit.fit.smooth`), with the
        angular momentum conserved in flight; None: "auto" for the exact method, "none" for
        the paper's
    grf_filter : "matched" (the plates' forces get the kinematics' filter, Bisseling & Hof
        2006) or "none": the kinetics' GRF (:mod:`mocap_fit.kinetics`)
    kinetics_window : the kinetics' differentiator window, s (default 0.1; 0.02-0.5): the
        accelerations' and the plates' matched filter's
    correct : with the exact method and force plates, where the reference's estimates
        (:mod:`mocap_fit.kinetics.estimates`) find the model off beyond their uncertainty,
        correct the model (:func:`~mocap_fit.kinetics.estimates.corrected_model`) and fit again:
        "mass" (the default) the body mass the plates imply, where they determine it well;
        "all" also the model's CM offset; "none" report them only. summary.json
        ``reference_estimates`` gives the first pass's estimates and what was applied
    outliers : before the fit, find the marker samples that break their segment's rigid
        distances or jump as no body moves, and swap exchanged labels back
        (:mod:`mocap_fit.fit.outliers`; thresholds from the configuration's ``[outliers]``
        table): "drop" (the default) drops the outliers whose culprit is named (the fit treats
        them as missing), "report" keeps every one, "none" seeks nothing.
        ``marker_events.csv`` and summary.json ``marker_cleaning`` say what was found and done

    Examples
    --------
    >>> from mocap_fit import fit_trial
    >>> result = fit_trial("jump.c3d", static="static.c3d")  # doctest: +SKIP
    >>> result.summary()["after"]["joint_gap_max_m"]  # doctest: +SKIP
    """
    run = _FitRun(_fit_options(options, option_values), progress or (lambda *_: None),
                  _time.perf_counter(), schedule, velocity_schedule)
    _load(run, trial)
    _prepare(run, model, static)
    _reference(run)
    _held_momentum(run)
    _stage1(run)
    _check_stage1(run)
    _smooth(run)
    _stage2(run)
    res = _result(run, model)
    res = _corrected(run, res)
    if _log:
        for w in res.warnings:
            if w not in run.logged:
                log.warning("%s", w,
                            extra={"trial": str(run.tr.source) if run.tr.source else None})
    return res


@dataclass
class _FitRun:
    """What the steps of one :func:`fit_trial` share, in the order they fill it in."""

    opts: FitOptions
    say: Any  # progress(stage, detail)
    t0: float  # perf_counter at the start
    schedule: Schedule | None = None  # the paper's stage 1 weighting
    velocity_schedule: VelocitySchedule | None = None  # ... and its stage 2
    step_s: dict = field(default_factory=dict)  # wall time of the main steps
    iterations: dict = field(default_factory=dict)
    warns: list[str] = field(default_factory=list)
    logged: set[str] = field(default_factory=set)  # warnings the calibration logged already
    # _load, _prepare: the trial (cleaned of outliers) and the file's, the model, its
    # configuration (given and used), the cleaning and the problem
    tr: Trial | None = None
    raw_trial: Trial | None = None
    config: Any = None
    mdl: BodyModel | None = None
    cfg: Any = None
    cleaning: Any = None  # fit.outliers.Cleaning
    prob: Problem | None = None
    calibration_warns: list[str] = field(default_factory=list)
    static_given: bool = False  # the model was calibrated from a static trial given with it
    time_range_s: tuple[float, float] | None = None  # --range, in the file's time (s)
    # _reference: g, the event markers and events, the independent fit, the CM reference and
    # the jointed pre-fit it was fitted to
    g: float = G0
    gm: Any = None
    events: list | None = None
    ind: Any = None  # fit.independent.IndependentFit
    ref: Any = None  # fit.reference.Reference
    pre: Any = None  # fit.exact1.Exact1Result, or None
    # _held_momentum: where H is held (flights), follows the plates (contacts), the impulse
    h_held: np.ndarray | None = None
    contact_held: np.ndarray | None = None
    impulse: np.ndarray | None = None
    # _stage1: its result, the CM target and where it is held, the orientations and CMs
    s1: Any = None
    target: np.ndarray | None = None
    on: np.ndarray | None = None
    q1: np.ndarray | None = None
    r1: np.ndarray | None = None
    # _check_stage1, _smooth: rotation matrices, determination, roll prior, the smoother's
    # summary and SDs, and the velocities stage 2 starts from
    R1: np.ndarray | None = None
    det: np.ndarray | None = None
    roll_prior: np.ndarray | None = None
    smoothing: dict | None = None
    orientation_sd: np.ndarray | None = None
    w0: np.ndarray | None = None
    v0: np.ndarray | None = None
    # _stage2: the momentum reference and the velocities
    mref: Any = None
    w2: np.ndarray | None = None
    v2: np.ndarray | None = None
    # _result: the reference's estimates, their notes and the first pass's run time
    first: Any = None
    notes: list[str] = field(default_factory=list)
    runtime: float = 0.0


def _per_segment(prob: Problem, mask: np.ndarray) -> list[str]:
    """"name (n frames)" for each segment with frames in ``mask`` (F, S)."""
    counts = mask.sum(axis=0)
    return [f"{prob.names[s]} ({counts[s]} frames)" for s in np.flatnonzero(counts)]


def _load(run: _FitRun, trial) -> None:
    """The trial, read and checked against the options."""
    from mocap_fit.io import load_trial

    tr = trial if isinstance(trial, Trial) else load_trial(trial)
    if run.opts.time_range is not None:
        from mocap_fit.trial import cropped

        n_file = tr.first_frame
        tr = cropped(tr, run.opts.time_range)
        run.time_range_s = ((tr.first_frame - n_file) / tr.rate,
                            (tr.first_frame - n_file + tr.n_frames - 1) / tr.rate)
    run.opts.check_trial(tr.rate, tr.duration, tr.source)
    if tr.n_frames < 3:
        raise InputError(tr.source, f"{tr.n_frames} frames: a fit needs at least 3 (velocities "
                                    "are differentiated over time)")
    run.tr = tr


def _prepare(run: _FitRun, model, static) -> None:
    """The model (calibrated, or read), the configuration, the markers cleaned of outliers, the
    rule-based joint centres and the problem, and their warnings."""
    opts, tr = run.opts, run.tr
    config = opts.config
    run.say("model", "calibrating" if model is None else "reading the model")
    if model is None:
        from mocap_fit.model.config import Config, load_config

        if not isinstance(config, Config):  # loaded once, for calibration and the fit
            config = load_config(config)
    run.config = config
    run.static_given = static is not None
    mdl = _resolve_model(tr, model, static, config, opts.mass, opts.height, opts.sex,
                         opts.subject, opts.functional)
    warns = run.warns
    warns += list(tr.warnings)
    cfg = model_config(config, mdl, warns)
    run.raw_trial = tr
    tr, run.cleaning = clean_trial(tr, mdl, cfg, opts.outliers)
    jmeas = rule_joint_centres(tr, mdl, cfg, opts.subject)
    prob = build_problem(mdl, tr, joint_meas=jmeas)
    run.calibration_warns = [n.text for n in mdl.notes if n.kind == "warning"]
    warns += run.calibration_warns
    run.logged = set(run.calibration_warns) if model is None else set()  # calibrate logged them
    if prob.unused_markers:
        warns.append(f"{len(prob.unused_markers)} trial markers are not in the model and were "
                     f"ignored: {', '.join(prob.unused_markers[:12])}"
                     + (" ..." if len(prob.unused_markers) > 12 else ""))
    if prob.missing_markers:
        warns.append("model markers missing from the trial: " + ", ".join(prob.missing_markers))
    run.tr, run.mdl, run.cfg, run.prob = tr, mdl, cfg, prob


def _reference(run: _FitRun) -> None:
    """The independent fit, the events and phases, and the CM reference (the exact method's
    fitted to the jointed pre-fit's CM)."""
    from mocap_fit.fit.events import contacts_and_events, event_markers, foot_sides

    opts, tr, prob, warns = run.opts, run.tr, run.prob, run.warns
    flight, phases = opts.flight, opts.phases
    run.say("independent fit", f"{tr.n_frames} frames")
    g = run.g = _gravity(opts.gravity, run.cfg)
    feet = [prob.meas[:, s] for s, name in enumerate(prob.names) if name.startswith("foot")]
    # the events and the phases from the same contacts (mocap_fit.fit.events)
    run.gm = event_markers(tr, run.mdl, run.cfg)
    sides = foot_sides(prob.names)
    run.events, contacts = contacts_and_events(tr, run.gm, feet, sides, flight, phases,
                                               warns)[3:]
    ind = run.ind = independent_fit(prob)
    _misfit_warning(run)
    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore", RuntimeWarning)
        raw = com(prob, ind.r_init)  # the hands of Plug-in Gait have a CM, not a full pose
    bias = opts.method == "exact"  # the paper's reference is the plates' own
    ref = com_reference(tr, raw, prob.total_mass, flight, phases, feet, g, contacts,
                        force_bias=bias)
    pre = None
    if opts.method == "exact" and ref.valid.any():
        # the exact method fits the reference's initial conditions to the CM of an exactly
        # jointed fit without the CM constraint, which is far less noisy than the independent
        # fit's (a segment flipped by an occlusion no longer biases the whole trajectory)
        run.say("reference", "jointed fit for the CM reference")
        t_pre = _time.perf_counter()
        pre = exact_stage1(prob, None, None, init=ind)
        run.step_s["reference_prefit"] = _time.perf_counter() - t_pre
        ref = com_reference(tr, com(prob, pre.r), prob.total_mass, flight, phases, feet, g,
                            contacts, force_bias=bias)
    warns += ref.notes
    run.ref, run.pre = ref, pre


def _misfit_warning(run: _FitRun) -> None:
    """A warning naming the joints where the model's calibration does not fit the trial
    (:func:`mocap_fit.fit.independent.joint_misfit` over ``MISFIT_M``): there the jointed fit
    must bend its least determined segments to close the chain (pycgm's walk with its own
    static: a two-marker foot turned to 141° of ankle flexion)."""
    from mocap_fit.fit.independent import MISFIT_M, joint_misfit

    gap = joint_misfit(run.prob, run.ind)
    bad = np.flatnonzero(gap > MISFIT_M)
    if bad.size == 0:
        return
    names = [j.name for j in run.mdl.joints]
    parts = ", ".join(f"{names[k]} {100 * gap[k]:.1f}" for k in bad[np.argsort(-gap[bad])])
    hint = (" Markers placed differently in the static trial? Without --static the model is "
            "calibrated from the trial itself." if run.static_given else "")
    run.warns.append(f"the model's calibration does not fit this trial at {parts} cm (the median "
                     "distance between a joint's centre as its two segments' markers place it, "
                     f"over {100 * MISFIT_M:.0f} cm): the fit bends the segments least "
                     f"determined by their markers to close those joints.{hint}")


def _held_momentum(run: _FitRun) -> None:
    """Where the exact method holds the angular momentum: every flight given with --flight or
    measured by plates, of the flights found from the markers alone the credible ones; and the
    credible contacts, whose H follows the plates' angular impulse (the trajectory fit)."""
    tr, prob, ref, pre, mdl = run.tr, run.prob, run.ref, run.pre, run.mdl
    if (pre is not None and not run.opts.flight and not tr.force_plates
            and any(p.kind == "flight" for p in ref.phases)):
        from mocap_fit.fit.momentum_term import credible_flights

        run.h_held, notes = credible_flights(prob, ref.phases, ref.valid, pre.q, pre.r,
                                             tr.rate, mdl.height)
        run.warns += notes
    # those where the jointed pre-fit's H already follows the impulse, to H_TOLERANCE (a model
    # CM a centimetre off, as on the shared walks, would bend the motion to a drifting reference)
    if (pre is not None and run.opts.smoothing != "none" and tr.force_plates
            and any(p.kind == "contact" for p in ref.phases)):
        from mocap_fit.fit.momentum_term import credible_contacts, flight_free_impulse
        from mocap_fit.fit.stage2 import plate_impulse

        impulse = plate_impulse(ref, np.where(np.isfinite(ref.com), ref.com, com(prob, pre.r)),
                                tr.rate)
        if impulse is not None:
            impulse = flight_free_impulse(ref.phases, impulse)
            held = credible_contacts(prob, ref.phases, ref.valid, pre.q, pre.r, impulse,
                                     tr.rate, mdl.height)[0]
            if held.any():
                run.contact_held, run.impulse = held, impulse


def _stage1(run: _FitRun) -> None:
    """Stage 1: the paper's Algo_p, or the exact method's Newton on the joint chain with the
    CM target blended into the reference."""
    prob, ref, pre, ind, say = run.prob, run.ref, run.pre, run.ind, run.say
    und = ~ind.determined
    if und.any():
        parts = _per_segment(prob, und)
        run.warns.append("independent fit undetermined (fewer than two non-parallel marker "
                         f"vectors) for: {', '.join(parts)}; stage 1 fixes them through their "
                         "joints")
    t_stage1 = _time.perf_counter()
    if run.opts.method == "paper":
        say("stage 1", "Algo_p")
        s1 = algo_p(prob, ref.com, ref.valid, schedule=run.schedule, init=ind,
                    progress=lambda k, i, n: say("stage 1", f"κ={k} iteration {i}, {n} frames"))
        run.iterations["stage1_self_per_weighting"] = s1.iterations
    else:
        say("stage 1", "exact (Newton on the joint chain)")
        if pre is not None and ref.valid.any():
            target, on = cm_target(ref.com, ref.valid, com(prob, pre.r), run.tr.rate)
        else:
            target, on = ref.com, ref.valid
        if pre is not None and not on.any():
            s1 = pre  # the reference was dropped: the jointed pre-fit is this very solve
        else:
            s1 = exact_stage1(prob, target, on, init=ind, q0=None if pre is None else pre.q)
        run.iterations["stage1_newton"] = s1.iterations
        run.target, run.on = target, on
    run.step_s["stage1"] = _time.perf_counter() - t_stage1
    run.s1, run.q1, run.r1 = s1, s1.q, s1.r


def _check_stage1(run: _FitRun) -> None:
    """How well stage 1 determines each orientation: the determination, and the warnings for
    weakly determined and undetermined segments."""
    prob, s1, warns = run.prob, run.s1, run.warns
    run.R1 = quat_to_matrix(run.q1)
    det = run.det = determination(prob, run.R1, run.r1)
    roll_prior = s1.roll_prior
    if roll_prior is None:
        roll_prior = np.zeros(det.shape, dtype=bool)
    run.roll_prior = roll_prior
    weak = ~((det >= WEAK_M2) | roll_prior)
    if weak.any():
        parts = _per_segment(prob, weak)
        warns.append(f"orientation weakly determined (normal-equation λ_min < {WEAK_M2:g} m²) "
                     f"for: {', '.join(parts)}; see determination.csv")
    if s1.reseeded:
        run.iterations["stage1_frames_reseeded"] = s1.reseeded
    undetermined = s1.undetermined
    if undetermined is not None and undetermined.any():
        parts = _per_segment(prob, undetermined)
        warns.append("orientation not determined even through the joints (kept from the nearest "
                     f"frame): {', '.join(parts)}")


def _smooth(run: _FitRun) -> None:
    """The exact method's trajectory fit (its velocities the derivatives of its positions), or
    with ``smooth="none"`` the frames' velocities by the differentiator."""
    smooth, prob, ref, on, tr = run.opts.smoothing, run.prob, run.ref, run.on, run.tr
    if smooth == "none":
        run.w0, run.v0 = differentiate(run.q1, run.r1, tr.rate)
        return
    from mocap_fit.fit.momentum_term import conserved_pairs
    from mocap_fit.fit.smooth import smooth_stage1

    run.say("smoothing", f"cut-off {smooth}")
    t_smooth = _time.perf_counter()
    sm = smooth_stage1(prob, run.q1, np.where(on[:, None], run.target, np.nan) if on.any()
                       else None, on if on.any() else None, cutoff=smooth,
                       h_pairs=conserved_pairs(ref.phases, ref.valid if run.h_held is None
                                               else ref.valid & run.h_held, on,
                                               run.contact_held),
                       cm_held=ref.valid, h_impulse=run.impulse)
    run.step_s["smoother"] = _time.perf_counter() - t_smooth
    run.q1, run.r1, run.R1 = sm.q, sm.r, quat_to_matrix(sm.q)
    run.det = determination(prob, run.R1, run.r1)
    run.w0, run.v0 = sm.w, sm.v
    smoothing = {"cutoff_hz": {n: float(f) for n, f in zip(prob.names, sm.cutoff_hz,
                                                            strict=True)},
                 "requested": smooth, "iterations": sm.iterations,
                 "converged": sm.converged}
    if run.contact_held is not None:
        smoothing["angular_impulse_followed_s"] = [
            [a / tr.rate, (b - 1) / tr.rate] for a, b in intervals(run.contact_held)]
    run.smoothing = smoothing
    run.iterations["smoother"] = sm.iterations
    if not sm.converged:
        run.warns.append(f"smoother stopped after {sm.iterations} iterations without "
                         f"converging (last step {np.degrees(sm.last_step):.2g}°)")
    run.orientation_sd = sm.orientation_sd


def _stage2(run: _FitRun) -> None:
    """Stage 2: the velocities that meet the momentum reference (the paper's Algo_v, or the
    exact method's projection, H* met in flight only)."""
    prob, ref, R1, r1, w0, v0, rate = run.prob, run.ref, run.R1, run.r1, run.w0, run.v0, \
        run.tr.rate
    run.say("stage 2", "velocities")
    t_stage2 = _time.perf_counter()
    if run.opts.method == "paper":
        mref = momentum_reference(prob, ref, R1, r1, w0, v0, rate)
        run.w2, run.v2, its = algo_v(prob, R1, r1, w0, v0, mref, run.velocity_schedule)
        run.iterations["stage2_self_per_weighting"] = its
    else:
        # H* is met in flight only (momentum_reference); the targets continue C¹ past the
        # referenced intervals so that the velocities do not step at their edges
        mref = momentum_reference(prob, ref, R1, r1, w0, v0, rate, h_where="flight",
                                  h_held=run.h_held)
        run.w2, run.v2 = exact_stage2(prob, R1, r1, w0, v0,
                                      continued_reference(prob, mref, R1, r1, w0, v0, rate),
                                      run.opts.metric)
    run.mref = mref
    run.step_s["stage2"] = _time.perf_counter() - t_stage2


def _result(run: _FitRun, model) -> FitResult:
    """The FitResult, its kinetics computed (bad plate data is bad input, found here before any
    output is written) and the reference's estimates noted."""
    prob, ref, mref, pre, s1, tr = run.prob, run.ref, run.mref, run.pre, run.s1, run.tr
    method = run.opts.method
    before = before_state(prob, run.ind, tr.rate)
    t_kin = _time.perf_counter()
    runtime = _time.perf_counter() - run.t0
    res = FitResult(trial=tr, model=run.mdl, problem=prob, method=method,
                    before=before, after=State(run.q1, run.r1, run.w2, run.v2),
                    ref_com=np.where(ref.valid[:, None], ref.com, np.nan),
                    ref_vel=np.where(ref.valid[:, None], ref.vel, np.nan),
                    ref_valid=ref.valid.copy(), ref_L=mref.L, ref_H=mref.H,
                    mom_valid=mref.valid, phases=ref.phases, reference_source=ref.source,
                    iterations=run.iterations, runtime_s=runtime, warnings=run.warns,
                    before_valid=run.ind.determined, determination=run.det,
                    roll_prior=run.roll_prior, gravity=run.g,
                    reference_intervals=list(ref.intervals), force_bias=dict(ref.force_bias),
                    smoothing=run.smoothing,
                    orientation_sd=run.orientation_sd, step_s=run.step_s,
                    grf_filter=run.opts.grf_filter, kinetics_window=run.opts.kinetics_window,
                    time_range_s=run.time_range_s, free_fit=None if method == "paper" else
                    ((pre.q, pre.r) if pre is not None else (s1.q, s1.r)),
                    events=run.events, gait_markers=run.gm, cleaning=run.cleaning,
                    raw_markers=run.raw_trial.markers)
    res.kinetics()  # bad plate data is bad input: found here, before any output is written
    run.first, run.notes = res.reference_estimates()
    res.warnings.extend(run.notes)
    from mocap_fit.fit.consistency import continuity_warnings

    res.warnings.extend(continuity_warnings(res.continuity()))
    res.step_s["kinetics"] = _time.perf_counter() - t_kin
    run.runtime = runtime
    return res


def _corrected(run: _FitRun, res: FitResult) -> FitResult:
    """With plates, where the reference's estimates find the model off beyond their uncertainty
    (``correct``), the trial fitted again with the model corrected; else ``res``."""
    opts, tr = run.opts, run.tr
    if not (opts.method == "exact" and opts.phases != "none" and tr.force_plates):
        return res
    from mocap_fit.kinetics.estimates import corrected_model

    first, notes, runtime = run.first, run.notes, run.runtime
    fixed, applied = corrected_model(run.mdl, first, opts.correct)
    if fixed is None:
        return res
    run.say("reference", "fitting again with the model's estimated errors corrected")
    again = fit_trial(tr, model=fixed, options=FitOptions(
        config=run.cfg, subject=opts.subject, method=opts.method, flight=opts.flight,
        phases=opts.phases, metric=opts.metric, gravity=opts.gravity, smooth=opts.smoothing,
        grf_filter=opts.grf_filter, kinetics_window=opts.kinetics_window, correct="none",
        outliers="none"), schedule=run.schedule,
        velocity_schedule=run.velocity_schedule, progress=run.say, _log=False)
    again.cleaning, again.raw_markers = run.cleaning, run.raw_trial.markers
    again.time_range_s = res.time_range_s
    parts = []
    if "mass_kg" in applied:
        parts.append(f"the body mass set to the plates' {applied['mass_kg']['to']:.1f} "
                     f"kg (was {applied['mass_kg']['from']:.1f} kg)")
    if "cm_offset_m" in applied:
        off = applied["cm_offset_m"]
        cm = ", ".join(f"{v * 100:.1f}" for v in off["offset_m"])
        parts.append(f"the model's CM moved by ({cm}) cm in the {off['segment']}'s frame")
    again.warnings = [*notes, "corrected from the reference's estimates and fitted "
                      "again: " + "; ".join(parts),
                      *(w for w in again.warnings if w not in notes)]
    again.corrections = {"first_pass": first, "applied": applied}
    again.step_s["first_pass"] = runtime
    again.runtime_s += runtime
    return again
