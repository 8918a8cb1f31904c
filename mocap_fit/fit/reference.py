"""The whole-body CM trajectory r_c*(t) implied by the external forces (method.md section 2).

Phases
------
- From force plates (``phases="auto"``): contact while the summed vertical GRF of all plates is at
  least ``CONTACT_THRESHOLD_N`` (50 N), flight otherwise.
- Given explicitly: ``flight`` intervals in seconds; the rest of the trial is then contact when the
  trial has plates, and unconstrained ("none") when it has not.
- ``phases="none"``, or a trial with neither plates nor flight intervals: no CM constraint (only
  the integrity constraints apply; the summary says so).

Reference
---------
- With force plates: r_c*'' = (Σ GRF)/M + g over the whole plate-covered span (in flight Σ GRF = 0,
  so the acceleration is g there), integrated twice (trapezoid rule at the analog rate, sampled at
  the frame times); the initial position and velocity are fitted by least squares to the raw
  whole-body CM.
- Flight without plates: one parabola per flight interval, acceleration g, initial conditions fitted
  by least squares to the raw CM.
- A reference that disagrees with the raw CM by more than ``MAX_RMS_M`` (RMS; e.g. a foot on the
  floor outside the plates) is dropped with a warning: a wrong constraint is worse than none.

Angular momentum reference (for stage 2): in flight a constant H* fitted by least squares to the
raw H; with plates H*(t) = H*(0) + ∫ M_ext dt, M_ext = Σ (COP − r_c) × GRF + free moment
(integrated at the analog rate), with H*(0) fitted likewise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mocap_fit.inspect import intervals
from mocap_fit.trial import Trial

G = np.array([0.0, 0.0, -9.80665])
CONTACT_THRESHOLD_N = 50.0
MAX_RMS_M = 0.03


@dataclass
class Phase:
    kind: str  # "flight", "contact" or "none"
    start: int  # frame index (inclusive)
    stop: int  # frame index (exclusive)


@dataclass
class Reference:
    """r_c*, v_c* (F, 3) with ``valid`` (F,) where a CM constraint applies; phases; notes."""

    com: np.ndarray
    vel: np.ndarray
    valid: np.ndarray
    phases: list[Phase]
    source: str  # "plates", "flight", "none"
    notes: list[str] = field(default_factory=list)
    grf: np.ndarray | None = None  # (F, 3) summed GRF, N
    moment_cop: np.ndarray | None = None  # (F, 3) Σ COP × GRF + free moment about the lab origin
    plates: list | None = None  # the trial's force plates (analog-rate data for the integrals)


def cumtrapz(y: np.ndarray, dt: float) -> np.ndarray:
    """Cumulative trapezoid integral along axis 0, starting at 0."""
    out = np.zeros_like(y)
    out[1:] = np.cumsum(0.5 * (y[1:] + y[:-1]) * dt, axis=0)
    return out


def _segments_of(mask: np.ndarray) -> list[tuple[int, int]]:
    return intervals(mask)


def plate_totals(trial: Trial) -> tuple[np.ndarray, np.ndarray] | None:
    """Summed GRF (F, 3) and summed moment of the plate wrenches about the lab origin (F, 3)."""
    if not trial.force_plates:
        return None
    n = trial.n_frames
    f = np.zeros((n, 3))
    m = np.zeros((n, 3))
    for p in trial.force_plates:
        fp = p.force_pt[:n]
        cop = np.nan_to_num(p.cop_pt[:n])
        f[: len(fp)] += fp
        m[: len(fp)] += np.cross(cop, fp) + p.free_moment_pt[:n]
    return f, m


def make_phases(trial: Trial, flight: list[tuple[float, float]] | None, phases: str
                ) -> tuple[list[Phase], np.ndarray, str]:
    """Phases and a per-frame kind array ("flight", "contact", "none")."""
    n = trial.n_frames
    kind = np.full(n, "none", dtype=object)
    t = trial.time
    if phases == "none":
        return [Phase("none", 0, n)], kind, "none"
    totals = plate_totals(trial)
    if flight:
        if totals is not None:
            kind[:] = "contact"
        for a, b in flight:
            kind[(t >= a - 1e-9) & (t <= b + 1e-9)] = "flight"
        source = "plates" if totals is not None else "flight"
    elif totals is not None:
        loaded = totals[0][:, 2] >= CONTACT_THRESHOLD_N
        kind[:] = np.where(loaded, "contact", "flight")
        source = "plates"
    else:
        return [Phase("none", 0, n)], kind, "none"
    out = []
    for k in ("flight", "contact", "none"):
        for a, b in _segments_of(kind == k):
            out.append(Phase(k, a, b))
    out.sort(key=lambda p: p.start)
    return out, kind, source


def com_reference(trial: Trial, raw_com: np.ndarray, mass: float,
                  flight: list[tuple[float, float]] | None = None, phases: str = "auto"
                  ) -> Reference:
    """The CM reference trajectory for a trial, given the raw whole-body CM (F, 3)."""
    n = trial.n_frames
    t = trial.time
    plist, kind, source = make_phases(trial, flight, phases)
    com = np.full((n, 3), np.nan)
    vel = np.full((n, 3), np.nan)
    valid = np.zeros(n, dtype=bool)
    notes: list[str] = []
    ok_raw = np.isfinite(raw_com).all(axis=1)
    totals = plate_totals(trial)
    if source == "none":
        notes.append("no force plates and no flight phase: only the joint (integrity) constraints "
                     "apply, no CM or momentum constraint")
        return Reference(com, vel, valid, plist, "none", notes)
    if source == "plates":
        v_part, p_part = _plate_integrals(trial, mass, kind)
        span = np.ones(n, dtype=bool)
        fitted = _fit_initial(t, p_part, raw_com, ok_raw & span)
        if fitted is None:
            notes.append("too few frames with a complete body to fit the CM trajectory's initial "
                         "conditions: no CM or momentum constraint")
        else:
            r0, v0 = fitted
            com = r0 + v0 * t[:, None] + p_part
            vel = v0 + v_part
            valid[:] = True
    else:
        for ph in plist:
            if ph.kind != "flight":
                continue
            sl = slice(ph.start, ph.stop)
            tt = t[sl] - t[ph.start]
            p_part = 0.5 * G * tt[:, None] ** 2
            fitted = _fit_initial(tt, p_part, raw_com[sl], ok_raw[sl])
            if fitted is None:
                notes.append(f"flight {t[ph.start]:.3f}-{t[ph.stop - 1]:.3f} s: too few frames "
                             "with a complete body to fit the parabola; not constrained")
                continue
            r0, v0 = fitted
            com[sl] = r0 + v0 * tt[:, None] + p_part
            vel[sl] = v0 + G * tt[:, None]
            valid[sl] = True
    if valid.any():
        d = np.linalg.norm(com - raw_com, axis=1)
        rms = float(np.sqrt(np.nanmean(d[valid & ok_raw] ** 2))) if (valid & ok_raw).any() else 0
        if rms > MAX_RMS_M:
            notes.append(f"the raw CM departs from the force-implied trajectory by {rms * 1000:.0f}"
                         " mm RMS (a contact outside the plates?): CM and momentum constraints "
                         "not applied")
            valid[:] = False
    ref = Reference(com, vel, valid, plist, source, notes)
    if totals is not None:
        ref.grf, ref.moment_cop = totals
        ref.plates = trial.force_plates
    return ref


def _plate_integrals(trial: Trial, mass: float, kind: np.ndarray):
    """∫ and ∬ of (Σ GRF)/M + g, integrated at the analog rate (trapezoid) where the plates'
    samples cover the trial, and taken at the frame times; else at the point rate."""
    n = trial.n_frames
    plates = trial.force_plates
    ratio = int(round(plates[0].analog_rate / trial.rate)) if plates else 0
    if ratio >= 1 and all(len(p.force) >= (n - 1) * ratio + 1 for p in plates):
        m = (n - 1) * ratio + 1
        f = sum(p.force[:m] for p in plates)
        acc = f / mass + G
        flight_a = np.repeat(kind == "flight", ratio)[:m]
        acc[flight_a] = G
        dta = 1.0 / (trial.rate * ratio)
        v = cumtrapz(acc, dta)
        pos = cumtrapz(v, dta)
        return v[::ratio][:n], pos[::ratio][:n]
    totals = plate_totals(trial)
    acc = totals[0] / mass + G
    acc[kind == "flight"] = G
    dt = 1.0 / trial.rate
    v = cumtrapz(acc, dt)
    return v, cumtrapz(v, dt)


def _fit_initial(t, p_part, raw, ok):
    """Least squares r0, v0 with raw ≈ r0 + v0 t + p_part, over frames ``ok``."""
    if ok.sum() < 3:
        return None
    a = np.column_stack([np.ones(ok.sum()), t[ok]])
    y = raw[ok] - p_part[ok]
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    return coef[0], coef[1]
