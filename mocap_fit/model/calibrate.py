"""Calibration: a subject's :class:`BodyModel` from a static (or dynamic) trial.

Steps (all batched over frames):

1. Landmarks per frame from the configuration's rules: markers, virtual points, joint centres.
2. Per segment and frame: the anatomical frame (config ``axes``), the length |end − origin| and
   the de Leva CM, ``origin + cm% (end − origin)``.
3. A first template: each marker's and joint centre's coordinates in that frame, relative to the
   CM, as the median over frames.
4. Rigid registration of the template to every frame (markers and the segment's joint centres,
   q-method), then the median over frames of the coordinates in the registered frames (the robust
   average after rigid registration); twice. A segment whose points cannot fix a rigid frame (a
   hand with one marker and the wrist) keeps the anatomical frame of step 2.
5. Joint positions in both adjacent segments (L_ij, L_ji) from the same registered frames.
6. Masses (de Leva fractions normalised to the body mass), CM and inertia (de Leva radii of
   gyration times the calibrated length, principal axes along the segment frame).

Length is the median over frames; markers, lengths and joint positions use only frames where their
inputs are present.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from mocap_fit.errors import InputError
from mocap_fit.geometry.quaternion import quat_to_matrix
from mocap_fit.geometry.rigid import register
from mocap_fit.model import deleva
from mocap_fit.model.body import BodyModel, Joint, Note, Segment
from mocap_fit.model.config import (
    Config,
    Landmarks,
    _Missing,
    load_config,
    missing_markers,
    rank_configs,
    segment_axes,
)
from mocap_fit.robust import nanmedian
from mocap_fit.trial import Trial

log = logging.getLogger(__name__)


def resolve_markers(trial: Trial, config: Config) -> tuple[dict[str, list[str]], list[str]]:
    """Segment -> marker labels present in the trial; a missing required marker is an error.

    Returns the mapping and the list of trial markers the configuration does not use.
    """
    index = trial.index()
    present = {lab for lab, i in index.items() if np.isfinite(trial.markers[:, i, 0]).any()}
    missing = missing_markers(config, present)
    if missing:
        first = next(n for n, sp in config.segments.items() for m in sp.markers
                     if "|".join(m if isinstance(m, list) else [m]) == missing[0])
        msg = (f"markers missing for configuration {config.ident or config.name}: "
               f"{', '.join(m.replace('|', ' or ') for m in missing[:8])}"
               + (" ..." if len(missing) > 8 else "") + f" (segment {first} needs {missing[0]})")
        others = [(n, miss) for n, miss in rank_configs(present) if n != config.ident]
        if others:
            n, miss = others[0]
            msg += (f"; closest shipped configuration: {n} ("
                    + (f"missing {', '.join(miss[:6])}" if miss else "all its markers present")
                    + ")")
        raise InputError(trial.source, msg)
    out: dict[str, list[str]] = {}
    for name, spec in config.segments.items():
        labels = []
        for m in spec.markers:
            alts = m if isinstance(m, list) else [m]
            labels.append(next(a for a in alts if a in present))
        for m in spec.optional:
            alts = m if isinstance(m, list) else [m]
            found = next((a for a in alts if a in present), None)
            if found is not None and found not in labels:
                labels.append(found)
        out[name] = labels
    used = {index[lab] for labs in out.values() for lab in labs}
    unused = [lab for i, lab in enumerate(trial.labels) if i not in used]
    return out, unused


def subject_measurements(trial: Trial, overrides: dict | None) -> dict:
    """Subject measurements: the command line (``overrides``) over the file's PROCESSING group."""
    from mocap_fit import validate

    sub = dict(trial.subject)
    sub.update(validate.subject({k: v for k, v in (overrides or {}).items() if v is not None},
                                "--subject"))
    return sub


def calibrate(trial: Trial, config: Config | str | None = None, mass: float | None = None,
              height: float | None = None, sex: str | None = None,
              subject: dict | None = None, return_poses: bool = False,
              functional: Trial | str | Path | None = None, self_trial: Trial | None = None):
    """Build the subject's body model from a trial (static preferred; a dynamic one works).

    Parameters
    ----------
    trial : Trial
    config : Config, name or path (default: Plug-in Gait full body)
    mass : body mass, kg (else PROCESSING:Bodymass, else the weight on the force plates in a
        quiet standing stretch, with a warning, else an error)
    height : m (else PROCESSING:Height, else derived from the calibrated trunk, thigh and shank
        lengths in de Leva's proportions, with a warning in ``model.notes``)
    sex : "male" or "female" (default male, with a warning)
    subject : extra measurements in SI units (``LeftKneeWidth``, ``MarkerDiameter``, ...)
    return_poses : also return the per-frame segment poses used, {name: (R (F, 3, 3), r (F, 3))}
    functional : a range-of-motion Trial or trial file (or "self": this trial) from which the
        hips and shoulders (SCoRE, or a sphere fit for a child with fewer than three markers) and
        the knees (SARA, with marker clusters) are located functionally
        (:mod:`mocap_fit.model.functional`); their rules are tried before the configuration's and
        are kept in the model (``model.functional``) for the fits that use it. None: the
        configuration's top-level ``functional`` ("self"), else none; where that default
        finds no range of motion (a static, a short trial), the rules are kept, with a note
    self_trial : the trial the configuration's ``functional = "self"`` stands for (a fit's
        own trial, when the model is calibrated from a static); default ``trial``

    Returns
    -------
    BodyModel (and the poses with ``return_poses``)

    Examples
    --------
    >>> from mocap_fit.io import load_trial
    >>> from mocap_fit.model import calibrate
    >>> model = calibrate(load_trial("static.c3d"), mass=70.0)  # doctest: +SKIP
    >>> model.to_json("model.json")  # doctest: +SKIP
    """
    cfg = config if isinstance(config, Config) else load_config(config)
    notes: list[Note] = []
    src = trial.source
    if sex is None:
        sex = "male"
        notes.append(Note("warning", "sex not given: male de Leva parameters used (give --sex)"))
    if sex not in ("male", "female"):
        raise InputError("--sex", f"must be male or female, not {sex!r}")
    sub = subject_measurements(trial, subject)
    if mass is None:
        mass = sub.get("Bodymass")
    from_dynamics = False
    if mass is None:
        from mocap_fit.io.forceplates import G0, quiet_standing_weight

        quiet = quiet_standing_weight(trial)
        if quiet is not None:
            weight, t0, t1 = quiet
            mass = weight / (cfg.gravity or G0)
            notes.append(Note("warning", f"mass not given: {mass:.1f} kg from the force plates "
                                         f"(quiet standing {t0:.2f}-{t1:.2f} s; give --mass)"))
        elif trial.force_plates and not any(sp.mass_kg for sp in cfg.segments.values()):
            mass, from_dynamics = 1.0, True  # provisional: the masses scale with it, below
        else:
            raise InputError(src, "body mass unknown: give --mass (no PROCESSING:Bodymass, and "
                                  "no force plates to weigh the subject)")
    if not from_dynamics:
        mass = _checked(mass, "--mass", "body mass", "mass_kg", notes)
    if height is None:
        height = sub.get("Height")
    if height is not None:
        height = _checked(height, "--height", "height", "height_m", notes)

    functional_rules: dict = {}
    by_default = functional is None and cfg.functional == "self"
    if by_default:  # the configuration's default (e.g. cmu41: no static, no widths)
        functional = trial if self_trial is None else self_trial
    if functional is not None:
        from mocap_fit.model.config import joint_centres, with_joint_rules
        from mocap_fit.model.functional import functional_joints

        if isinstance(functional, Trial):
            rom = functional
        elif str(functional) == "self":
            rom = trial
        else:
            from mocap_fit.io import load_trial

            rom = load_trial(functional)
        rom_markers, _ = resolve_markers(rom, cfg)
        rom_sub = {**cfg.defaults, **subject_measurements(rom, subject)}
        try:
            functional_rules, fnotes = functional_joints(
                rom, cfg, rom_markers,
                rule_centre=lambda j: joint_centres(rom, cfg, [j], rom_sub, sex)[:, 0])
        except InputError as exc:
            if not by_default:
                raise
            # a static (or a short trial) is no range of motion: the configuration's rules
            functional_rules, fnotes = {}, [f"not used, the configuration's rules are ({exc})"]
        notes += [Note("functional", f"functional ({rom.source or 'trial'}): {n}")
                  for n in fnotes]
        cfg = with_joint_rules(cfg, functional_rules)
    seg_markers, unused = resolve_markers(trial, cfg)
    if unused:
        notes.append(Note("info", f"markers not in the configuration, ignored: "
                                  f"{', '.join(unused)}"))
    sub["Bodymass"] = mass
    if height is not None:
        sub["Height"] = float(height)
    lm = Landmarks(trial, cfg, sub, sex)

    def get(name, what):
        try:
            return lm.get(name)
        except _Missing as exc:
            raise InputError(src, f"cannot compute {what}: {exc} is missing (give the marker, "
                                  "or the measurement as --subject NAME=VALUE in metres)"
                             ) from None

    # joint centres first (everything else may depend on them)
    jc = {j: get(j, f"joint centre {j}") for j in cfg.topology}
    if height is None:
        height = _height_from_lengths(lm, cfg, sex)
        sub["Height"] = height
        notes.append(Note("warning", f"height not given: {height:.3f} m derived from the "
                                     "calibrated segment lengths (give --height)"))
    height = float(height)

    names = list(cfg.segments)
    fractions = _mass_fractions(cfg, sex, mass, notes)
    frames, cms, lengths, pts = {}, {}, {}, {}
    for name in names:
        spec = cfg.segments[name]
        rot = segment_axes_checked(lm, spec, src)
        origin = get(spec.origin, f"landmark {spec.origin} of segment {name}")
        end = get(spec.end, f"landmark {spec.end} of segment {name}")
        seg_len = np.linalg.norm(end - origin, axis=-1)
        length = float(nanmedian(seg_len))
        if not np.isfinite(length) or length <= 0:
            raise InputError(src, f"segment {name}: no frame has both {spec.origin} and {spec.end}")
        cm_frac = _cm_fraction(spec, sex)
        cm = origin + cm_frac * (end - origin)
        frames[name], cms[name], lengths[name] = rot, cm, length
        # registration points: markers and the joint centres of this segment
        labels = seg_markers[name]
        joints = [j for j, (p, c) in cfg.topology.items() if name in (p, c)]
        pts[name] = (labels, joints, np.stack([trial.marker(lab) for lab in labels]
                                              + [jc[j] for j in joints], axis=1))

    if from_dynamics:
        from mocap_fit.io.forceplates import G0

        mass = _checked(_mass_from_dynamics(trial, cms, fractions, cfg.gravity or G0), src,
                        "body mass from the plates", "mass_kg", notes)
        fractions = {n: f * mass for n, f in fractions.items()}
        sub["Bodymass"] = mass
        notes.append(Note("warning", f"mass not given: {mass:.1f} kg from the force plates' "
                                     "impulse and the markers' CM trajectory (give --mass)"))

    body_coords: dict[str, np.ndarray] = {}
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name in names:
        rot, cm = frames[name], cms[name]
        labels, joints, p = pts[name]
        local = np.einsum("fji,fnj->fni", rot, p - cm[:, None])  # R^T (p - cm)
        template = nanmedian(local, axis=0)
        q_frames = None
        for _ in range(2):
            q, r, ok = register(template, p)
            if ok.sum() < max(1, 0.5 * ok.size) or not np.isfinite(template).all():
                q_frames = None
                break
            q_frames, r_frames = q, r
            rmat = quat_to_matrix(np.where(ok[:, None], q, [0.0, 0.0, 0.0, 1.0]))
            loc = np.einsum("fji,fnj->fni", rmat, p - r[:, None])
            loc[~ok] = np.nan
            template = nanmedian(loc, axis=0)
        if q_frames is None:
            poses[name] = (frames[name], cms[name])
            body_coords[name] = template
        else:
            rmat = quat_to_matrix(np.where(np.isfinite(q_frames), q_frames, [0, 0, 0, 1.0]))
            rmat[~np.isfinite(q_frames[:, 0])] = np.nan
            poses[name] = (rmat, r_frames)
            body_coords[name] = template

    segments = []
    parent_of = {c: p for p, c in cfg.topology.values()}
    for name in names:
        spec = cfg.segments[name]
        labels, _, _ = pts[name]
        coords = body_coords[name]
        markers = {lab: coords[i] for i, lab in enumerate(labels)}
        bad = [lab for lab, v in markers.items() if not np.isfinite(v).all()]
        if bad:
            raise InputError(src, f"segment {name}: markers {', '.join(bad)} have no usable frame")
        m = fractions[name]
        inertia = _inertia(spec, sex, m, lengths[name])
        segments.append(Segment(name=name, parent=parent_of.get(name), mass=m, inertia=inertia,
                                length=lengths[name], markers=markers,
                                roll_reference=spec.roll_reference, isb_axes=spec.isb_axes))
    joints = []
    for jname, (p, c) in cfg.topology.items():
        vals = []
        for seg in (p, c):
            rmat, origin = poses[seg]
            loc = np.einsum("fji,fj->fi", rmat, jc[jname] - origin)
            v = nanmedian(loc, axis=0)
            if not np.isfinite(v).all():
                raise InputError(src, f"joint {jname}: no frame gives its position in {seg}")
            vals.append(v)
        joints.append(Joint(name=jname, parent=p, child=c, in_parent=vals[0], in_child=vals[1]))
    rules = sorted({f"{k}: {v}" for k, v in lm.used_rule.items() if k in cfg.topology})
    notes.append(Note("info", "joint-centre rules used: " + "; ".join(rules)))
    measurements = {k: float(v) for k, v in sub.items()
                    if isinstance(v, int | float) and np.isfinite(v)}
    for n in notes:
        if n.kind == "warning":
            log.warning("%s", n.text)
    model = BodyModel(sex=sex, mass=mass, height=height, segments=segments, joints=joints,
                      notes=notes, config=cfg.ident, measurements=measurements,
                      functional=functional_rules)
    model.validate(src)
    return (model, poses) if return_poses else model


def segment_axes_checked(lm: Landmarks, spec, src) -> np.ndarray:
    try:
        return segment_axes(lm, spec)
    except _Missing as exc:
        raise InputError(src, f"segment {spec.name} axes: {exc} is missing") from None


def _cm_fraction(spec, sex: str) -> float:
    if spec.cm is not None:
        return float(spec.cm)
    return deleva.row(spec.deleva, sex).cm / 100.0


def _mass_from_dynamics(trial: Trial, cms: dict[str, np.ndarray], fractions: dict[str, float],
                        g: float) -> float:
    """Body mass (kg) from the plates and the markers, when neither the command line, the file
    nor a quiet standing gives it: the whole-body CM of the calibration (which does not depend on
    the total mass) must follow z(t) = z0 + v0 t − g t²/2 + (1/m) ∬ (F_z − b) dt², linear in z0,
    v0 and 1/m; b is the plates' offset, their mean reading while unloaded (under 50 N). This
    holds only where every contact is on a plate (a jump on plates); an error when it does not
    fit (RMS over 30 mm) or the plates are loaded for less than 0.3 s."""
    from mocap_fit.io.forceplates import cumtrapz

    src = trial.source
    w = np.array([fractions[n] for n in cms])
    c = np.einsum("s,sfk->fk", w, np.stack(list(cms.values()))) / w.sum()
    n = trial.n_frames
    fz = np.zeros(n)
    for p in trial.force_plates:
        f = np.nan_to_num(p.force_pt[:n, 2])
        fz[: len(f)] += f
    unloaded = fz <= 50.0
    if (~unloaded).sum() < 0.3 * trial.rate:
        raise InputError(src, "body mass unknown: give --mass (the plates are loaded for less "
                              "than 0.3 s)")
    b = float(fz[unloaded].mean()) if unloaded.sum() >= 0.05 * trial.rate else 0.0
    load = np.where(unloaded, 0.0, fz - b)
    dt = 1.0 / trial.rate
    t = np.arange(n) * dt
    pos = cumtrapz(cumtrapz(load, dt), dt)
    ok = np.isfinite(c[:, 2])
    design = np.stack([np.ones(ok.sum()), t[ok], pos[ok]], axis=1)
    y = c[ok, 2] + 0.5 * g * t[ok] ** 2
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    rms = float(np.sqrt(np.mean((design @ coef - y) ** 2)))
    if not (coef[2] > 0 and rms < 0.03):
        raise InputError(src, "body mass unknown: give --mass (the markers' CM does not follow "
                              f"the plates' impulse: {rms * 1000:.0f} mm RMS)")
    return float(1.0 / coef[2])


def _checked(value, where, field: str, quantity: str, notes: list[Note]) -> float:
    """``validate.number``, its warning (an implausible value) added to ``notes``."""
    from mocap_fit import validate

    warned: list[str] = []
    out = validate.number(value, where, field, quantity, warned)
    notes += [Note("warning", w) for w in warned]
    return out


def _mass_fractions(cfg: Config, sex: str, mass: float, notes: list[Note] | None = None
                    ) -> dict[str, float]:
    """Segment masses (kg): ``mass_kg`` as given; the others from their percentages
    (``mass_percent``, ``mass_fraction`` × 100, else the de Leva row's), scaled so that all add up
    to the body mass. A scaling by more than 1 % is reported in ``notes``."""
    fixed = {n: float(s.mass_kg) for n, s in cfg.segments.items() if s.mass_kg is not None}
    pct = {}
    for n, s in cfg.segments.items():
        if s.mass_kg is not None:
            continue
        pct[n] = (float(s.mass_percent) if s.mass_percent is not None
                  else deleva.row(s.deleva, sex).mass)
    rest = mass - sum(fixed.values())
    if rest <= 0 and pct:
        raise InputError(cfg.path, f"the segments' mass_kg ({sum(fixed.values()):g} kg) leave "
                                   f"nothing of the body mass ({mass:g} kg) for the others")
    total = sum(pct.values())
    covered = total + 100.0 * sum(fixed.values()) / mass
    if notes is not None and pct and abs(covered - 100.0) > 1.0:
        notes.append(Note("info", f"segment masses: the configuration's percentages cover "
                                  f"{covered:.1f} % of the body mass; scaled to 100 %"))
    out = dict(fixed)
    for n, f in pct.items():
        out[n] = rest * f / total
    return {n: out[n] for n in cfg.segments}


def _inertia(spec, sex: str, m: float, length: float) -> np.ndarray:
    if spec.radii is not None:
        r = np.asarray(spec.radii, dtype=float)
    else:
        row = deleva.row(spec.deleva, sex)
        r = np.array([row.r_sag, row.r_trans, row.r_long]) / 100.0
    return np.diag(m * (r * length) ** 2)


def _height_from_lengths(lm: Landmarks, cfg: Config, sex: str) -> float:
    """Height from trunk, thigh and shank lengths in de Leva's proportions."""
    total, ref = 0.0, 0.0
    for name in ("trunk", "thigh_l", "shank_l"):
        spec = cfg.segments.get(name)
        if spec is None or spec.deleva is None:
            continue
        try:
            length = float(nanmedian(np.linalg.norm(lm.get(spec.end) - lm.get(spec.origin),
                                                     axis=-1)))
        except _Missing:
            continue
        total += length
        ref += deleva.row(spec.deleva, sex).length_mm / 1000.0
    if ref == 0 or not np.isfinite(total):
        raise InputError(lm.trial.source, "height unknown: give --height")
    return total / ref * deleva.REFERENCE_HEIGHT_MM[sex] / 1000.0
