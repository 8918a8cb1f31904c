"""Gait and jump events: foot strike and foot off per side, take-off and landing.

Conventions: times in seconds of trial time (0 at the first frame, as every table); an event's
frame is the nearest frame (:meth:`mocap_fit.trial.Event.frame`); sides "left" and "right"
("general" for a jump's take-off and landing); positions in the Z-up lab frame (m).

Methods, in the order they are trusted:

- **Plates.** A foot strike where one plate's vertical force, its unloaded offset removed
  (:func:`mocap_fit.fit.reference.plate_offsets`), rises through ``PLATE_ON_N`` (20 N) and a foot
  off where it then falls below ``PLATE_OFF_N`` (10 N: hysteresis), each timed at the analog
  sample where it crosses; the foot is the one whose markers lie nearest the centre of pressure
  in the first ``ATTRIBUTE_S`` of the contact. A contact already under way at the first frame
  gives no strike, one still loaded at the last frame no foot off.
- **Markers** (where the pelvis progresses at ``MIN_WALK_SPEED`` or faster, net over the trial
  and in median: walks and runs over ground; not a treadmill, a jump or a serve).
  Foot strike: the heel marker's speed in the sagittal plane (along the direction of progression
  and vertically) falls below ``STRIKE_SPEED_FRACTION`` of the walking speed while the heel is
  within ``STRIKE_HEIGHT_M`` of one of its support levels
  (:func:`mocap_fit.fit.reference.support_levels`: its heights when still): the velocity-threshold
  method of Ghoussayni et al. (2004, Gait & Posture 20:266-272), with the threshold scaled by the
  walking speed rather than fixed. Foot off: the toe marker's most posterior position relative to
  the pelvis along the direction of progression (Zeni et al. 2008, Gait & Posture 27:710-714).
  A marker event within ``MERGE_S`` of a plate event of the same side and kind gives way to it.
- **Phases.** Take-off at the first frame of each flight phase and landing at the first frame
  after it (the phases of :func:`mocap_fit.fit.reference.make_phases`, so that phases and events
  agree).

The marker thresholds were set on the btk FlatFoot walk's own (Vicon) events and checked against
the plate events of the pycgm walk (``tests/test_events.py``); they are module constants.
"""

from __future__ import annotations

import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from mocap_fit.fit.reference import support_levels
from mocap_fit.fit.signal1d import find_peaks, moving_mean
from mocap_fit.runs import intervals
from mocap_fit.trial import Event, Trial

PLATE_ON_N = 20.0
PLATE_OFF_N = 10.0
ATTRIBUTE_S = 0.05
MIN_WALK_SPEED = 0.3  # m/s
STRIKE_SPEED_FRACTION = 0.17
STRIKE_HEIGHT_M = 0.04
SWING_SPEED_FRACTION = 0.5  # the heel moved at least this fraction of the walking speed before
FOOT_OFF_PROMINENCE_M = 0.10
MIN_STEP_S = 0.3
MERGE_S = 0.1
MIN_RUN_S = 0.05  # plate contacts and gaps shorter than this are noise
CONTACT_CHECK_S = 0.1  # a marker event needs the foot on a support this near it
SMOOTH_S = 0.5  # window of the direction of progression
MISSING_STANCE_S = 0.3  # a foot marker missing this long or longer is named in a warning


@dataclass
class GaitMarkers:
    """The markers the events use: per side a heel and a toe trajectory (F, 3), every marker of
    each foot (F, K, 3), and the pelvis centre (F, 3)."""

    heel: dict[str, np.ndarray]
    toe: dict[str, np.ndarray]
    feet: dict[str, np.ndarray]
    pelvis: np.ndarray | None
    labels: dict[str, tuple[str, str]] = field(default_factory=dict)


def _present(trial: Trial, names) -> list[str]:
    idx = trial.index()
    out = []
    for n in names:
        for alt in (n if isinstance(n, list | tuple) else [n]):
            if alt in idx:
                out.append(alt)
                break
    return out


def gait_markers(trial: Trial, feet: dict[str, list], heel_toe: dict[str, tuple[str, str]],
                 pelvis: list) -> GaitMarkers:
    """Collect the event markers of ``trial``: ``feet`` side -> the foot segment's marker names
    (alias lists allowed), ``heel_toe`` side -> (heel, toe) names (the foot segment's origin and
    end), ``pelvis`` -> marker names whose centroid stands for the pelvis."""
    heel, toe, fx, labels = {}, {}, {}, {}
    for side, names in feet.items():
        present = _present(trial, names)
        if not present:
            continue
        fx[side] = np.stack([trial.marker(m) for m in present], axis=1)
        h, t = heel_toe.get(side, (None, None))
        h = _present(trial, [h]) if h else []
        t = _present(trial, [t]) if t else []
        if h and t:
            heel[side], toe[side] = trial.marker(h[0]), trial.marker(t[0])
            labels[side] = (h[0], t[0])
    pel = _present(trial, pelvis)
    centre = None
    if pel:
        with np.errstate(invalid="ignore"), _quiet():
            centre = np.nanmean(np.stack([trial.marker(m) for m in pel], axis=1), axis=1)
    if centre is not None and not np.isfinite(centre).any():
        centre = None
    return GaitMarkers(heel=heel, toe=toe, feet=fx, pelvis=centre, labels=labels)


@contextmanager
def _quiet():
    """numpy's warnings on all-NaN slices silenced (a foot marker missing for a while)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def progression(pelvis: np.ndarray, rate: float) -> tuple[np.ndarray, float]:
    """Direction of progression (F, 2) (unit, horizontal; the pelvis velocity averaged over
    ``SMOOTH_S``) and the walking speed (m/s, the median horizontal speed of the pelvis)."""
    n = len(pelvis)
    xy = pelvis[:, :2].copy()
    ok = np.isfinite(xy).all(axis=1)
    if ok.sum() < 3:
        return np.tile([1.0, 0.0], (n, 1)), 0.0
    t = np.arange(n)
    for c in range(2):
        xy[:, c] = np.interp(t, t[ok], xy[ok, c])
    v = np.gradient(xy, axis=0) * rate
    win = max(3, int(round(SMOOTH_S * rate)) | 1)
    vs = moving_mean(v, win)
    norm = np.linalg.norm(vs, axis=1, keepdims=True)
    mean_dir = vs.sum(axis=0)
    mean_dir = mean_dir / np.linalg.norm(mean_dir) if np.linalg.norm(mean_dir) > 0 else \
        np.array([1.0, 0.0])
    dirn = np.where(norm > 1e-6, vs / np.where(norm > 1e-6, norm, 1.0), mean_dir)
    return dirn, float(np.median(np.linalg.norm(v[ok], axis=1)))


def marker_events(gm: GaitMarkers, rate: float, warns: list[str] | None = None,
                  on: dict[str, np.ndarray] | None = None) -> list[Event]:
    """Foot strikes (Ghoussayni et al. 2004) and foot offs (Zeni et al. 2008) from the markers;
    nothing where the pelvis does not progress (speed under ``MIN_WALK_SPEED``). ``on``: side ->
    (F,) the foot on a support by its markers (:func:`mocap_fit.fit.reference.foot_contacts`):
    a foot strike must be followed, a foot off preceded, by the foot on a support within
    ``CONTACT_CHECK_S`` (a body moving through the air has neither)."""
    if gm.pelvis is None or not gm.heel:
        return []
    dirn, speed = progression(gm.pelvis, rate)
    ok = np.flatnonzero(np.isfinite(gm.pelvis).all(axis=1))
    if ok.size < 2:
        return []
    net = np.linalg.norm(gm.pelvis[ok[-1], :2] - gm.pelvis[ok[0], :2]) * rate / (ok[-1] - ok[0])
    if speed < MIN_WALK_SPEED or net < MIN_WALK_SPEED:
        return []  # no progression: a jump, a serve, a treadmill (not a walk over ground)
    out: list[Event] = []
    thr = STRIKE_SPEED_FRACTION * speed
    check = max(1, int(round(CONTACT_CHECK_S * rate)))
    min_gap = max(2, int(round(MIN_STEP_S * rate)))
    back = max(2, int(round(0.2 * rate)))
    for side in sorted(gm.heel):
        heel, toe = gm.heel[side], gm.toe[side]
        vel = np.gradient(heel, axis=0) * rate
        fwd = np.einsum("fa,fa->f", vel[:, :2], dirn)
        sag = np.hypot(fwd, vel[:, 2])
        speed3 = np.linalg.norm(vel, axis=1)
        levels = support_levels(heel[:, 2], np.where(np.isfinite(speed3), speed3, np.inf), rate)
        last = -min_gap
        crossings = np.flatnonzero((sag[:-1] >= thr) & (sag[1:] < thr)) + 1
        for k in crossings:
            if k - last < min_gap:
                continue
            if not (levels.size and np.abs(heel[k, 2] - levels).min() < STRIKE_HEIGHT_M):
                continue  # the heel is not at one of its support levels
            before = sag[max(0, k - back):k]
            if not (np.nanmax(before) >= SWING_SPEED_FRACTION * speed):
                continue
            if not (np.nanmean(vel[max(0, k - check):k + 1, 2]) < 0.0):
                continue  # a heel slowing as it rises (a heel-off) is no strike
            # the crossing, linearly between frames
            frac = (sag[k - 1] - thr) / (sag[k - 1] - sag[k])
            if on is not None and side in on and not on[side][k:k + check + 1].any():
                continue
            out.append(Event((k - 1 + frac) / rate, side, "Foot Strike", "markers"))
            last = k
        rel = np.einsum("fa,fa->f", toe[:, :2] - gm.pelvis[:, :2], dirn)
        ok = np.isfinite(rel)
        if ok.sum() > 3:
            filled = np.interp(np.arange(len(rel)), np.flatnonzero(ok), rel[ok])
            filled[~ok] = np.nanmax(rel)  # a gap is no minimum
            peaks = find_peaks(-filled, distance=min_gap, prominence=FOOT_OFF_PROMINENCE_M)
            for k in peaks:
                if 0 < k < len(rel) - 1 and ok[k - 1:k + 2].all():
                    a, b, c = rel[k - 1:k + 2]
                    den = a - 2 * b + c
                    sub = 0.5 * (a - c) / den if den > 0 else 0.0
                    if on is not None and side in on and \
                            not on[side][max(0, k - check):k + 1].any():
                        continue
                    out.append(Event((k + sub) / rate, side, "Foot Off", "markers"))
        if warns is not None:
            for name, x in zip(gm.labels.get(side, ("heel", "toe")), (heel, toe), strict=True):
                for a, b in intervals(~np.isfinite(x).all(axis=1)):
                    if (b - a) / rate >= MISSING_STANCE_S:
                        warns.append(f"events: marker {name} is missing from {a / rate:.2f} to "
                                     f"{(b - 1) / rate:.2f} s ({b - a} frames): no {side} foot "
                                     "strike or foot off is detected there")
    return out


def plate_events(trial: Trial, gm: GaitMarkers, kind: np.ndarray,
                 feet_list: list[np.ndarray] | None = None,
                 on_n: float = PLATE_ON_N, off_n: float = PLATE_OFF_N) -> list[Event]:
    """Foot strike and foot off where a plate measures one foot (see the module docstring)."""
    from mocap_fit.fit.reference import plate_offsets, removable_offset

    plates = trial.force_plates
    if not plates or not gm.feet:
        return []
    offsets = plate_offsets(trial, kind, feet_list)
    n = trial.n_frames
    out: list[Event] = []
    for p, off in zip(plates, offsets, strict=True):
        fz = np.nan_to_num(p.force[:, 2].copy())
        if removable_offset(off):
            fz -= off["offset"][2]
        ratio = p.analog_rate / trial.rate
        m = min(len(fz), int(round((n - 1) * ratio)) + 1)
        # averaged over one frame period (centred): analog noise (pycgm's plates swing by ±25 N
        # from sample to sample) does not cross the thresholds, the timing stays sub-frame
        fz = moving_mean(fz, max(1, int(round(ratio))))[:m]
        loaded = _hysteresis(fz, on_n, off_n)
        # a dip shorter than MIN_RUN_S is no foot off, a touch shorter than it no contact (a
        # plate's noise crosses the thresholds at the edges of a contact)
        short = max(1, int(round(MIN_RUN_S * p.analog_rate)))
        for a, b in intervals(~loaded):
            if b - a < short and a > 0 and b < m:
                loaded[a:b] = True
        for a, b in intervals(loaded):
            if b - a < short:
                loaded[a:b] = False
        for a, b in intervals(loaded):
            frame_a = int(min(n - 1, round(a / ratio)))
            span = slice(frame_a, min(n, frame_a + max(1, int(round(ATTRIBUTE_S * trial.rate)))))
            side = _nearest_foot(gm, p.cop_pt[span], span, p)
            if side is None:
                continue
            if a > 0:
                t = (a - 1 + (on_n - fz[a - 1]) / (fz[a] - fz[a - 1])) / p.analog_rate
                out.append(Event(float(t), side, "Foot Strike", "plates"))
            if b < m:
                t = (b - 1 + (fz[b - 1] - off_n) / (fz[b - 1] - fz[b])) / p.analog_rate
                out.append(Event(float(t), side, "Foot Off", "plates"))
    return out


def _hysteresis(fz: np.ndarray, on_n: float, off_n: float) -> np.ndarray:
    """Loaded from where ``fz`` reaches ``on_n`` until it falls below ``off_n``: the state of the
    last sample outside the band between them (unloaded before the first)."""
    fz = np.asarray(fz, dtype=float)
    code = np.where(fz >= on_n, 1, np.where(fz < off_n, 0, -1))
    last = np.where(code >= 0, np.arange(len(fz)), 0)
    np.maximum.accumulate(last, out=last)
    return code[last] == 1 if len(fz) else np.zeros(0, dtype=bool)


def _nearest_foot(gm: GaitMarkers, cop: np.ndarray, span: slice, plate=None) -> str | None:
    """The side whose foot stands on the plate over ``span`` (a marker over its outline, within
    5 cm, at its height: :func:`mocap_fit.fit.reference.over_plate`) nearest (horizontally) the
    COP; without such a foot, the foot nearest the COP within 0.3 m."""
    from mocap_fit.fit.reference import over_plate

    best, best_d, best_over = None, np.inf, False
    with _quiet():
        c = np.nanmean(cop, axis=0)
        if not np.isfinite(c).all():
            return None
        for side, x in gm.feet.items():
            d = np.nanmin(np.linalg.norm(x[span, :, :2] - c[None, None, :2], axis=-1))
            over = plate is not None and bool(over_plate(x[span], plate, 0.05).any())
            if not np.isfinite(d):
                continue
            if (over and not best_over) or (over == best_over and d < best_d):
                best, best_d, best_over = side, d, over
    return best if best_over or best_d < 0.3 else None


def phase_events(kind: np.ndarray, rate: float, source: str) -> list[Event]:
    """Take-off at the first frame of each flight phase, landing at the first frame after it;
    a flight at the trial's start has no take-off, one at its end no landing. ``source``: what
    decided the phases ("plates" where the trial has them, else "markers")."""
    out = []
    for a, b in intervals(np.asarray(kind) == "flight"):
        if a > 0:
            out.append(Event(a / rate, "general", "Take-Off", source))
        if b < len(kind):
            out.append(Event(b / rate, "general", "Landing", source))
    return out


def detect_events(trial: Trial, gm: GaitMarkers, kind: np.ndarray,
                  feet_list: list[np.ndarray] | None = None,
                  warns: list[str] | None = None,
                  plate_n: tuple[float, float] = (PLATE_ON_N, PLATE_OFF_N),
                  on: dict[str, np.ndarray] | None = None) -> list[Event]:
    """Every event of the trial (plates first, markers elsewhere, take-off and landing from the
    phases), in time order. ``plate_n``: a plate's (on, off) thresholds, N; ``on``: side -> (F,)
    the foot on a support by the markers' rule, where the caller has it (else computed)."""
    from mocap_fit.fit.reference import foot_contacts

    plates = plate_events(trial, gm, kind, feet_list, *plate_n)
    if on is None:
        sides = [s for s in ("left", "right") if s in gm.feet]
        on_m = foot_contacts(trial, [gm.feet[s] for s in sides])[0]
        on = {s: on_m[:, i] for i, s in enumerate(sides)}
    marks = [e for e in marker_events(gm, trial.rate, warns, on)
             if not any(p.side == e.side and p.kind == e.kind and abs(p.time - e.time) < MERGE_S
                        for p in plates)]
    jumps = phase_events(kind, trial.rate, "plates" if trial.force_plates else "markers")
    return sorted(plates + marks + jumps, key=lambda e: (e.time, e.side, e.kind))


def foot_sides(names: list[str]) -> list[str]:
    """The side ("left", "right") of each foot segment among ``names``, in their order."""
    return [{"l": "left", "r": "right"}.get(n.rsplit("_", 1)[-1], n) for n in names
            if n.startswith("foot")]


def stance_contacts(events: list[Event], sides: list[str], n: int, rate: float
                    ) -> tuple[np.ndarray, np.ndarray] | None:
    """Per foot (``sides``, in the order of the phases' feet) and frame: in stance (from each
    foot strike to the next foot off; before a first foot off and after a last foot strike), and
    measured (not in stance, or in a stance whose foot strike and foot off, where it has them,
    both come from a plate). None unless every foot has marker events (a walk or run over
    ground)."""
    on = np.zeros((n, len(sides)), dtype=bool)
    measured = np.ones((n, len(sides)), dtype=bool)

    def frame(t):
        return int(np.clip(np.ceil(t * rate - 1e-6), 0, n))

    for i, side in enumerate(sides):
        own = sorted((e for e in events if e.side == side and e.kind in ("Foot Strike",
                                                                          "Foot Off")
                      and e.source != "file"), key=lambda e: e.time)
        if not any(e.source == "markers" for e in own):
            return None
        start: Event | None = None
        if own and own[0].kind == "Foot Off":
            start = Event(0.0, side, "Foot Strike", own[0].source)  # in stance from the start
        for e in own + [Event(n / rate, side, "Foot Off", "end")]:
            if e.kind == "Foot Strike" and start is None:
                start = e
            elif e.kind == "Foot Off" and start is not None:
                a, b = frame(start.time), frame(e.time)
                on[a:b, i] = True
                plates = start.source == "plates" and e.source in ("plates", "end")
                measured[a:b, i] = plates
                start = None
    return on, measured


def gait_contacts(trial: Trial, feet: list[np.ndarray], events: list[Event], sides: list[str],
                  marker: tuple[np.ndarray, np.ndarray] | None = None
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """The feet's contacts of a walk or run (None for other trials): a foot is on a support in
    its stance (:func:`stance_contacts`) or where its markers rest on one
    (:func:`mocap_fit.fit.reference.foot_contacts`), and measured only where both say so. The
    union keeps a walk free of flights; the intersection keeps the force reference off the frames
    where either finds a foot on an unmeasured support (the toe still low just after a foot off,
    a marker event a frame or two off the true one). ``marker``: the markers' contacts of
    ``feet`` where the caller has them."""
    from mocap_fit.fit.reference import foot_contacts

    stance = stance_contacts(events, sides, trial.n_frames, trial.rate)
    if stance is None:
        return None
    on_m, meas_m = marker if marker is not None else foot_contacts(trial, feet)
    return stance[0] | on_m, stance[1] & meas_m


def contacts_and_events(trial: Trial, gm: GaitMarkers, feet: list[np.ndarray],
                        sides: list[str], flight=None, phases: str = "auto",
                        warns: list[str] | None = None,
                        plate_n: tuple[float, float] = (PLATE_ON_N, PLATE_OFF_N)):
    """The phases and the events from the same contacts: the foot markers' contacts decide the
    phases first (:func:`mocap_fit.fit.reference.make_phases`); where every foot has marker
    events (a walk or a run), the feet's stances join in (:func:`gait_contacts`) and decide them
    again, so that a walk has no flight and a run has its flights between a foot off and the
    other foot's strike. Returns (phases, kind, measured, events, contacts or None)."""
    from mocap_fit.fit.reference import foot_contacts, make_phases

    marker = foot_contacts(trial, feet)  # computed once: the phases, the events and the stances
    on = {s: marker[0][:, i] for i, s in enumerate(sides)}
    plist, kind, measured = make_phases(trial, flight, phases, feet, marker)
    if phases == "none":  # no reference: the events are still the trial's
        auto = make_phases(trial, flight, "auto", feet, marker)[1]
        return plist, kind, measured, detect_events(trial, gm, auto, feet, warns, plate_n,
                                                    on), None
    events = detect_events(trial, gm, kind, feet, warns, plate_n, on)
    contacts = gait_contacts(trial, feet, events, sides, marker)
    if contacts is not None:
        plist, kind, measured = make_phases(trial, flight, phases, feet, contacts)
        events = [e for e in events if e.kind not in ("Take-Off", "Landing")]
        events = sorted(events + phase_events(kind, trial.rate, "markers"),
                        key=lambda e: (e.time, e.side, e.kind))
    return plist, kind, measured, events, contacts


_HEEL_NAMES = ("HEE", "HEEL", "CAL")
_TOE_NAMES = ("TOE", ".TO", "TTIP", "MT2", "MH2")
_PELVIS_NAMES = ("ASI", "PSI", "SACR", "SAC")


def _pick(labels: list[str], keys: tuple[str, ...]) -> str | None:
    for lab in labels:
        if any(k in lab.upper() for k in keys):
            return lab
    return None


def event_markers(trial: Trial, model=None, config=None) -> GaitMarkers:
    """The event markers of ``trial`` from a body model (its foot segments' markers) or a
    marker-set configuration: heel and toe are the foot segment's ``origin`` and ``end`` where
    the configuration names markers there, else the markers named like a heel (HEE, HEEL, CAL)
    and a toe (TOE, .TO, MT2); the pelvis is the centroid of the ``pelvis`` segment's markers,
    else of the root segment's ASIS, PSIS and sacrum markers."""
    segs: dict[str, list] = {}
    ends: dict[str, tuple] = {}
    root = None
    if config is not None:
        root = config.root
        for name, spec in config.segments.items():
            segs[name] = list(spec.markers) + list(spec.optional)
            ends[name] = (spec.origin, spec.end)
    if model is not None:
        root = root or model.root
        for seg in model.segments:
            segs.setdefault(seg.name, list(seg.markers))
    feet, heel_toe = {}, {}
    idx = trial.index()
    for name, labels in segs.items():
        if not name.startswith("foot"):
            continue
        side = "left" if name.endswith("_l") else "right" if name.endswith("_r") else None
        if side is None:
            continue
        present = _present(trial, labels)
        feet[side] = labels
        origin, end = ends.get(name, (None, None))
        heel = origin if origin in idx else _pick(present, _HEEL_NAMES)
        toe = end if end in idx else _pick(present, _TOE_NAMES)
        if heel and toe and heel != toe:
            heel_toe[side] = (heel, toe)
    pel_seg = "pelvis" if "pelvis" in segs else root
    pelvis = segs.get(pel_seg, []) if pel_seg else []
    if pel_seg != "pelvis":
        flat = [n for n in _present(trial, pelvis)]
        named = [n for n in flat if any(k in n.upper() for k in _PELVIS_NAMES)]
        pelvis = named or flat
    return gait_markers(trial, feet, heel_toe, pelvis)


def trial_events(trial: Trial, model=None, config=None, flight=None,
                 warns: list[str] | None = None,
                 plate_n: tuple[float, float] = (PLATE_ON_N, PLATE_OFF_N)) -> list[Event]:
    """Detect the events of a trial without fitting it (``mocap-fit events``): the phases from
    the same foot contacts as a fit's (:func:`mocap_fit.fit.reference.make_phases`);
    ``plate_n``: a plate's (on, off) thresholds for foot strike and foot off, N."""
    gm = event_markers(trial, model, config)
    sides = [s for s in ("left", "right") if s in gm.feet]
    return contacts_and_events(trial, gm, [gm.feet[s] for s in sides], sides, flight,
                               warns=warns, plate_n=plate_n)[3]


def compare_events(file_events: list[Event], detected: list[Event], rate: float,
                   max_s: float = 0.25) -> list[dict]:
    """Per file event (of a kind mocap-fit detects): the nearest detected event of the same side
    and kind within ``max_s``, and the difference in frames (detected − file), None if none."""
    rows = []
    for e in file_events:
        if e.kind not in ("Foot Strike", "Foot Off", "Take-Off", "Landing"):
            continue
        same = [d for d in detected if d.side == e.side and d.kind == e.kind
                and abs(d.time - e.time) <= max_s]
        best = min(same, key=lambda d: abs(d.time - e.time)) if same else None
        rows.append({"time_file_s": e.time, "frame_file": e.frame(rate), "side": e.side,
                     "event": e.kind, "time_ours_s": None if best is None else best.time,
                     "frame_ours": None if best is None else best.frame(rate),
                     "source": None if best is None else best.source,
                     "difference_frames": None if best is None
                     else best.frame(rate) - e.frame(rate)})
    return rows


def unmatched_detected(file_events: list[Event], detected: list[Event], rate: float,
                       max_s: float = 0.25) -> list[Event]:
    """Detected events with no file event of the same side and kind within ``max_s``, inside
    the stretch the file annotates for that side (its first to its last event)."""
    out = []
    for d in detected:
        side_events = [e for e in file_events if e.side == d.side]
        if not side_events:
            continue
        lo, hi = min(e.time for e in side_events), max(e.time for e in side_events)
        if not (lo - max_s <= d.time <= hi + max_s):
            continue
        if not any(e.kind == d.kind and abs(e.time - d.time) <= max_s for e in side_events):
            out.append(d)
    return out
