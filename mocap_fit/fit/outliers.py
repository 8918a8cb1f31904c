"""Marker outliers, found before the fit: samples that break their segment's rigid distances or
that leave their own trajectory and come back as no body moves are dropped (the fit then treats
them as missing; ``drop=False`` reports and keeps them), and two labels exchanged for a while are
swapped back.

Conventions: markers are (frames, markers, 3) in m, NaN where missing; frames are the trial's
indices 0 .. F − 1 (the tables add the file's first frame number); distances in m.

The tests, applied in this order:

- **swap, from the jumps**: two markers that jump in the same frame (below), each onto where
  the other was heading, were exchanged from there to the next such crossed jump of the same
  two: they are swapped back.
- **ghost**: a marker whose displacement into a frame departs from what its neighbours' imply
  (the median of the two displacements before and the two after) by more than
  max(``jump_floor_m``, ``jump_acceleration`` Δt², ``jump_sds`` × the median of that marker's
  own departures) (an acceleration no body reaches for one frame, and beyond the marker's
  noise), and that comes back by about the opposite displacement (their sum under half of
  either) within ``max_ghost_frames`` frames, is dropped for the frames in between.
- **rigid**: for every pair of markers on one segment, |d(t) − d̃| ≤ max(``rigid_floor_m``,
  ``rigid_sds`` σ̂, ``skin_factor`` q), d̃ the pair's median distance over the trial, σ̂ = 1.4826
  MAD of d − d̃ and q the deviation exceeded in ``skin_fraction`` of the frames (the trial's own
  distances, so a static with other placements raises no alarm; a pair on moving skin, as a
  shoulder marker against the thorax's in a serve, departs often and gets a wider band). In a
  frame where pairs break, markers are dropped one by one, the one in the most broken pairs
  first (ties: the larger sum of deviations over bands, then the marker that departs more from
  its own trajectory), until every pair left holds; where no pair is left that holds, no marker
  confirms another and the culprit is not known: those samples are reported and kept.
- **swap, from the distances**: two markers dropped by the rigid test in the same frame whose
  exchange makes every pair of both hold (each in at least one pair) were exchanged: they are
  swapped back there (a swap that began before the trial, or whose jumps were lost in a gap).
- **bridge**: a marker whose culprit samples (the rigid test's, named) lie on both sides of at
  most ``bridge_frames`` frames is dropped in between as well: a glitch seldom passes the test
  for a frame or two (85_12's right heel and fifth metatarsal at 20.3 s, dropped every other
  frame, made the foot's orientation alternate by 25-40° a frame between two marker subsets).

With the defaults the walks and jumps of the test corpus keep every sample, the tennis serve's
outliers are real glitches, and the faults injected into simulated trials are found
(``tests/test_outliers.py``).
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass, fields

import numpy as np

from mocap_fit.robust import nanmedian, nanquantile

KINDS = ("outlier", "swap", "gap_filled")


@dataclass(frozen=True)
class OutlierOptions:
    """The thresholds of the tests (module docstring); ``enabled=False`` keeps every sample."""

    enabled: bool = True
    rigid_floor_m: float = 0.025
    rigid_sds: float = 8.0
    skin_fraction: float = 0.05
    skin_factor: float = 2.0
    jump_floor_m: float = 0.01
    jump_sds: float = 6.0
    jump_acceleration: float = 600.0
    max_ghost_frames: int = 10
    bridge_frames: int = 2
    drop_unknown: bool = True
    segment_gap_frames: int = 6

    @classmethod
    def from_mapping(cls, values: dict, where="[outliers]") -> OutlierOptions:
        """From a configuration's ``[outliers]`` table; an unknown key or a value that is not a
        positive number is an :class:`~mocap_fit.errors.InputError` naming ``where``."""
        from mocap_fit.errors import InputError

        known = {f.name: f.type for f in fields(cls)}
        out = {}
        for key, value in values.items():
            if key not in known:
                raise InputError(where, f"unknown key {key!r} (known: {', '.join(known)})")
            if key in ("enabled", "drop_unknown"):
                if not isinstance(value, bool):
                    raise InputError(where, f"{key} must be true or false, not {value!r}")
                out[key] = value
                continue
            whole = key in ("max_ghost_frames", "bridge_frames", "segment_gap_frames")
            zero_ok = key in ("bridge_frames", "segment_gap_frames")
            low_ok = value >= 0 if zero_ok else value > 0
            if isinstance(value, bool) or not isinstance(value, int | float) or not low_ok:
                what = "a number of frames, 0 or more" if zero_ok else "a positive number"
                raise InputError(where, f"{key} must be {what}, not {value!r}")
            out[key] = int(value) if whole else float(value)
            if whole and out[key] != value:
                raise InputError(where, f"{key} must be a whole number of frames, not {value!r}")
        return cls(**out)


@dataclass
class MarkerEvent:
    """One run of frames of one marker: ``kind`` in :data:`KINDS`, frames ``start`` ..
    ``start + n − 1`` (trial indices), and what was found (``detail``)."""

    marker: str
    kind: str
    start: int
    n: int
    detail: str
    partner: str = ""  # a swap's other label


@dataclass
class Cleaning:
    """What :func:`clean_markers` did: the markers the fit uses (F, M, 3), the outliers found
    (F, M), those of them dropped (F, M; none with ``drop=False``), the samples swapped back
    (F, M: the partner's column, −1 elsewhere), the events, the options and the mode."""

    markers: np.ndarray
    flagged: np.ndarray
    dropped: np.ndarray
    swapped: np.ndarray
    events: list[MarkerEvent]
    options: OutlierOptions
    drop: bool = True

    def summary(self) -> dict:
        """The mode, options and sample counts (summary.json ``marker_cleaning``; the pipeline
        adds the per-marker counts of :func:`event_counts`, gap_filled included)."""
        n_samples = int(np.isfinite(self.markers[..., 0]).sum() + self.dropped.sum())
        return {"mode": "drop" if self.drop else "report", "options": asdict(self.options),
                "outlier_samples": int(self.flagged.sum()),
                "dropped_samples": int(self.dropped.sum()),
                "swapped_samples": int((self.swapped >= 0).sum()),
                "dropped_fraction": float(self.dropped.sum()) / max(n_samples, 1)}


def event_counts(events: list[MarkerEvent]) -> dict[str, dict[str, int]]:
    """Samples per marker and kind of the events (markers with none left out)."""
    out: dict[str, dict[str, int]] = {}
    for e in events:
        out.setdefault(e.marker, {}).setdefault(e.kind, 0)
        out[e.marker][e.kind] += e.n
    return out


def segment_columns(segment_markers: list[list[str]], index: dict[str, int]) -> list[list[int]]:
    """Per segment, the trial columns of its markers that the trial has."""
    return [[index[m] for m in ms if m in index] for ms in segment_markers]


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, length) of each run of True in a 1-D mask."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return [(int(a), int(b - a)) for a, b in zip(starts, ends, strict=True)]


def _jumps(x: np.ndarray):
    """The displacements into each frame v (F − 1, M, 3), what the neighbours imply for them
    (the median of the two before and the two after), and the jumps v − expected."""
    v = np.diff(x, axis=0)  # v[t]: the displacement into frame t + 1
    pad = np.full((2,) + v.shape[1:], np.nan)
    vp = np.concatenate([pad, v, pad])
    m = len(v)
    near = np.stack([vp[0:m], vp[1:m + 1], vp[3:m + 3], vp[4:m + 4]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        expect = np.nan_to_num(nanmedian(near, axis=0))
    return v, expect, v - expect


def jump_thresholds(x: np.ndarray, jump_m: float, sds: float) -> np.ndarray:
    """(M,) each marker's jump threshold: ``jump_m``, or ``sds`` times the median of its own
    departures from what its neighbours imply where that is larger (noisy markers: the paper's
    1 cm noise)."""
    if x.shape[0] < 4:
        return np.full(x.shape[1], jump_m)
    _, _, jump = _jumps(x)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        typical = np.nan_to_num(nanmedian(np.linalg.norm(jump, axis=-1), axis=0))
    return np.maximum(jump_m, sds * typical)


def departures(x: np.ndarray, jump_m) -> np.ndarray:
    """(F, M) each sample's larger jump, into it or out of it, over the jump threshold ``jump_m``
    (m, or per marker (M,)); 0 where unknown."""
    n_f, n_m = x.shape[:2]
    out = np.zeros((n_f, n_m))
    if n_f < 4:
        return out
    _, _, jump = _jumps(x)
    size = np.nan_to_num(np.linalg.norm(jump, axis=-1)) / np.broadcast_to(jump_m, (n_m,))
    out[1:] = size  # the jump into frame t + 1
    out[:-1] = np.maximum(out[:-1], size)  # and out of frame t
    return out


def jump_swaps(x: np.ndarray, jump_m) -> np.ndarray:
    """(F, M) the partner of each sample in a swap found from the jumps, −1 elsewhere: two
    markers that jump in the same frame by about opposite displacements (their sum under half
    the smaller), each onto where the other was heading (within a quarter of the smaller jump),
    were exchanged from that frame to the next such crossed jump of the same two. ``jump_m``:
    the jump threshold (m, or per marker (M,))."""
    n_f, n_m = x.shape[:2]
    partner = np.full((n_f, n_m), -1)
    if n_f < 4:
        return partner
    _, expect, jump = _jumps(x)
    size = np.nan_to_num(np.linalg.norm(jump, axis=-1))
    big = size > np.broadcast_to(jump_m, size.shape[1:])
    pred = x[:-1] + expect  # where each column was heading in frame t + 1
    crossings: dict[tuple[int, int], list[int]] = {}
    for t in np.flatnonzero(big.sum(axis=1) >= 2):
        ms = np.flatnonzero(big[t])
        for i in range(len(ms)):
            for j in range(i + 1, len(ms)):
                a, b = int(ms[i]), int(ms[j])
                tol = 0.25 * min(size[t, a], size[t, b])
                if (np.linalg.norm(x[t + 1, b] - pred[t, a]) < tol
                        and np.linalg.norm(x[t + 1, a] - pred[t, b]) < tol
                        and np.linalg.norm(jump[t, a] + jump[t, b]) < 2.0 * tol):
                    crossings.setdefault((a, b), []).append(int(t))
    for (a, b), ts in crossings.items():
        for k in range(0, len(ts) - 1, 2):
            lo, hi = ts[k] + 1, ts[k + 1] + 1
            free = (partner[lo:hi, a] < 0) & (partner[lo:hi, b] < 0)
            if free.all():
                partner[lo:hi, a], partner[lo:hi, b] = b, a
    return partner


def ghost_samples(x: np.ndarray, jump_m, max_frames: int) -> np.ndarray:
    """(F, M) the samples of the ghost test (module docstring) in markers x (F, M, 3), with a
    jump over ``jump_m`` (m, or per marker (M,): :func:`jump_thresholds`) and a return within
    ``max_frames``."""
    n_f, n_m = x.shape[:2]
    out = np.zeros((n_f, n_m), dtype=bool)
    if n_f < 4:
        return out
    _, _, jump = _jumps(x)
    size = np.linalg.norm(jump, axis=-1)
    big = np.nan_to_num(size) > np.broadcast_to(jump_m, size.shape[1:])
    for k in np.flatnonzero(big.any(axis=0)):
        ts = np.flatnonzero(big[:, k])
        used = set()
        for i, t in enumerate(ts):
            if t in used:
                continue
            for u in ts[i + 1:]:
                if u - t > max_frames:
                    break
                if u in used:
                    continue
                back = np.linalg.norm(jump[t, k] + jump[u, k])
                if back < 0.5 * min(size[t, k], size[u, k]):
                    out[t + 1:u + 1, k] = True
                    used.update((t, u))
                    break
    return out


def _pair_bands(x: np.ndarray, cols: list[list[int]], opt: OutlierOptions):
    """The rigid pairs: per segment (a, b) column arrays, their median distances and bands."""
    pairs = []
    for c in cols:
        if len(c) < 2:
            pairs.append(None)
            continue
        ia, ib = np.triu_indices(len(c), 1)
        a, b = np.asarray(c)[ia], np.asarray(c)[ib]
        d = np.linalg.norm(x[:, a] - x[:, b], axis=-1)  # (F, P)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = nanmedian(d, axis=0)
            dev = np.abs(d - med)
            sig = 1.4826 * nanmedian(dev, axis=0)
            skin = nanquantile(dev, 1.0 - opt.skin_fraction)
        band = np.maximum(opt.rigid_floor_m, np.maximum(opt.rigid_sds * np.nan_to_num(sig),
                                                        opt.skin_factor * np.nan_to_num(skin)))
        pairs.append((ia, ib, np.nan_to_num(med, nan=np.inf), band))
    return pairs


def _pair_state(x: np.ndarray, c: list[int], pr) -> tuple[np.ndarray, np.ndarray]:
    """(F, m, m) broken pairs and their deviations over the band (0 where fine or missing)."""
    ia, ib, med, band = pr
    ca = np.asarray(c)
    d = np.linalg.norm(x[:, ca[ia]] - x[:, ca[ib]], axis=-1)
    over = np.nan_to_num(np.abs(d - med) / band)
    m = len(c)
    n_f = x.shape[0]
    dev = np.zeros((n_f, m, m))
    dev[:, ia, ib] = over
    dev[:, ib, ia] = over
    return dev > 1.0, dev


def rigid_samples(x: np.ndarray, cols: list[list[int]], pairs,
                  motion: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(F, M) the samples the rigid test (module docstring) finds, and (F, M) those of them in a
    frame where no pair of their segment holds (no marker confirms another: the culprit is not
    known). ``motion`` (F, M): how far each sample departs from its own trajectory
    (:func:`departures`), which decides between markers in as many broken pairs (the one broken
    pair of a three-marker segment names two)."""
    n_f, n_m = x.shape[:2]
    out = np.zeros((n_f, n_m), dtype=bool)
    unknown = np.zeros((n_f, n_m), dtype=bool)
    for c, pr in zip(cols, pairs, strict=True):
        if pr is None:
            continue
        bad, dev = _pair_state(x, c, pr)
        if not bad.any():
            continue
        present = np.isfinite(x[:, c, 0])
        kept = present.copy()
        broke = bad.any(axis=2)
        rows = np.arange(n_f)
        while True:
            live = bad & kept[:, :, None] & kept[:, None, :]
            cnt = live.sum(axis=2)
            todo = cnt.max(axis=1) > 0
            if not todo.any():
                break
            score = cnt * 1e6 + (dev * live).sum(axis=2)
            if motion is not None:
                score = score + motion[:, c]
            worst = np.argmax(score, axis=1)
            kept[rows[todo], worst[todo]] = False
        # no pair left that holds: no marker of a broken pair is confirmed by another
        ok_pair = (~bad) & kept[:, :, None] & kept[:, None, :] & present[:, :, None] \
            & present[:, None, :]
        np.einsum("fii->fi", ok_pair)[:] = False
        lone = ~ok_pair.any(axis=(1, 2))
        kept &= ~(lone[:, None] & broke)
        out[:, c] = present & ~kept
        unknown[:, c] = out[:, c] & lone[:, None]
    return out, unknown


def bridge_gaps(mask: np.ndarray, frames: int) -> np.ndarray:
    """(F, M) True in the runs of at most ``frames`` False frames that have True on both sides,
    per column of ``mask`` (F, M)."""
    out = np.zeros_like(mask)
    if frames <= 0:
        return out
    for k in range(mask.shape[1]):
        idx = np.flatnonzero(mask[:, k])
        for a, b in zip(idx[:-1], idx[1:], strict=True):
            if 1 < b - a <= frames + 1:
                out[a + 1:b, k] = True
    return out


def whole_segment_runs(flagged: np.ndarray, unknown: np.ndarray, x: np.ndarray,
                       cols: list[list[int]], gap_frames: int) -> np.ndarray:
    """(F, M) every present sample of a segment over each run of frames in which some marker of
    the segment is flagged (``flagged`` (F, M), the rigid test's; runs joined across at most
    ``gap_frames`` unflagged frames) that contains a frame where no pair of the segment holds
    (``unknown``). There no marker confirms another, and the markers around such frames are of
    the same kind: CMU 85_12's left foot at 26.2-26.5 s and 33.6-33.9 s, whose three markers
    drift apart smoothly for 0.25-0.4 s (LHEE-LTOE up to 373 mm against 223), pass the test a
    pair at a time between them, and the few kept flipped the fit by up to 72° a frame. Dropped,
    the segment is filled across the run: its joint angle interpolated (stage 1), then smoothed
    (the smoother's gap prior)."""
    out = np.zeros_like(unknown)
    present = np.isfinite(x[..., 0])
    for c in cols:
        unk = unknown[:, c].any(axis=1)
        if not unk.any():
            continue
        fl = flagged[:, c].any(axis=1)
        fl = fl | bridge_gaps(fl[:, None], gap_frames)[:, 0]
        for start, n in _runs(fl):
            if unk[start:start + n].any():
                rows = slice(start, start + n)
                out[rows, c] = present[rows][:, c]
    return out


def _segment_of(cols: list[list[int]], n_m: int) -> np.ndarray:
    seg = np.full(n_m, -1)
    for s, c in enumerate(cols):
        seg[c] = s
    return seg


def _swaps(x: np.ndarray, dropped: np.ndarray, cols, pairs) -> np.ndarray:
    """(F, M) each sample's partner in a swap the swap test finds, −1 elsewhere."""
    n_f, n_m = dropped.shape
    partner = np.full((n_f, n_m), -1)
    seg = _segment_of(cols, n_m)
    frames = np.flatnonzero(dropped.sum(axis=1) >= 2)
    if frames.size == 0:
        return partner
    cand: dict[tuple[int, int], list[int]] = {}
    for f in frames:
        ms = np.flatnonzero(dropped[f])
        for i in range(len(ms)):
            for j in range(i + 1, len(ms)):
                cand.setdefault((int(ms[i]), int(ms[j])), []).append(int(f))
    for (i, j), fl in cand.items():
        fl = np.asarray(fl)
        y = x[fl].copy()
        y[:, [i, j]] = y[:, [j, i]]
        ok = np.ones(len(fl), dtype=bool)
        for k in (i, j):
            s = seg[k]
            if s < 0 or pairs[s] is None:
                ok[:] = False
                break
            c = cols[s]
            bad, _ = _pair_state(y, c, pairs[s])
            pos = c.index(k)
            others = np.isfinite(y[:, c, 0])
            others[:, pos] = False
            ok &= ~bad[:, pos].any(axis=1) & others.any(axis=1)
        free = (partner[fl, i] < 0) & (partner[fl, j] < 0)
        ok &= free
        partner[fl[ok], i] = j
        partner[fl[ok], j] = i
    return partner


def _exchange(x: np.ndarray, partner: np.ndarray) -> None:
    """Exchange, in place, each sample that has a partner (F, M) with the partner's."""
    f_idx, m_idx = np.nonzero(partner >= 0)
    x[f_idx, m_idx] = x[f_idx, partner[f_idx, m_idx]]  # fancy indexing: a copy, then written


def clean_markers(markers: np.ndarray, labels: list[str], segment_markers: list[list[str]],
                  index: dict[str, int], rate: float, options: OutlierOptions | None = None,
                  drop: bool = True) -> Cleaning:
    """The ghost, rigid and swap tests (module docstring) on a trial's markers (F, M, 3).

    Parameters
    ----------
    markers : (F, M, 3) m, NaN where missing
    labels : the M labels (for the events)
    segment_markers : per segment of the body model, the labels of its markers
    index : label -> column (a trial's ``index()``: labels and their bare names)
    rate : the frame rate, Hz
    options : the thresholds; default :class:`OutlierOptions`
    drop : drop the outliers (NaN); False reports them and keeps them (swaps are undone either
        way: that restores measured data)

    Returns
    -------
    Cleaning : the markers with the dropped samples NaN and the swaps undone, and the events
    """
    opt = options or OutlierOptions()
    x = np.array(markers, dtype=float)
    n_f, n_m = x.shape[:2]
    nothing = np.zeros((n_f, n_m), dtype=bool)
    none = Cleaning(x, nothing, nothing, np.full((n_f, n_m), -1), [], opt, drop)
    if not opt.enabled or n_f < 4:
        return none
    cols = segment_columns(segment_markers, index)
    used = sorted({k for c in cols for k in c})
    ghost = np.zeros((n_f, n_m), dtype=bool)
    jump = jump_thresholds(x[:, used], max(opt.jump_floor_m, opt.jump_acceleration / rate**2),
                           opt.jump_sds)
    partner = np.full((n_f, n_m), -1)
    sub = jump_swaps(x[:, used], jump)
    partner[:, used] = np.where(sub >= 0, np.asarray(used)[sub], -1)
    _exchange(x, partner)
    ghost[:, used] = ghost_samples(x[:, used], jump, opt.max_ghost_frames)
    kept = x.copy()  # the swapped-back markers, outliers kept (drop=False)
    x[ghost] = np.nan
    pairs = _pair_bands(x, cols, opt)
    motion = np.zeros((n_f, n_m))
    motion[:, used] = departures(x[:, used], jump)
    rigid, unknown = rigid_samples(x, cols, pairs, motion)
    more = _swaps(x, rigid, cols, pairs)
    if (more >= 0).any():
        _exchange(x, more)
        _exchange(kept, more)
        partner = np.where(more >= 0, more, partner)
        motion[:, used] = departures(x[:, used], jump)
        rigid, unknown = rigid_samples(x, cols, pairs, motion)
    sw = partner >= 0
    known = rigid & ~unknown  # the culprits named: dropped with drop=True
    bridged = bridge_gaps(known, opt.bridge_frames) & ~rigid & np.isfinite(x[..., 0])
    known |= bridged
    whole = whole_segment_runs(rigid | bridged, unknown, x, cols, opt.segment_gap_frames) \
        if opt.drop_unknown else np.zeros_like(unknown)
    unknown &= ~whole
    known |= whole
    x[known] = np.nan
    x[unknown] = kept[unknown]
    flagged = ghost | rigid | bridged | whole
    dropped = (ghost | known) if drop else np.zeros_like(flagged)
    if not drop:
        x = kept
    events = []
    for k in range(n_m):
        lab = labels[k]
        for kind, mask, what, sure in (
                ("outlier", ghost[:, k], "left its trajectory and came back", True),
                ("outlier", (known & ~bridged & ~whole)[:, k],
                 "broke its segment's rigid distances", True),
                ("outlier", whole[:, k], "in a run of its segment's outliers in which no pair "
                 "of the segment holds, with all of the segment's markers", True),
                ("outlier", (bridged & ~whole)[:, k], "lies between two runs of its outliers "
                 f"at most {opt.bridge_frames} frames apart", True),
                ("outlier", unknown[:, k], "broke its segment's rigid distances, no pair of "
                 "the segment holding", False),
                ("swap", sw[:, k], None, True)):
            if not mask.any():
                continue
            for start, n in _runs(mask):
                other = ""
                if what is None:
                    other = labels[int(partner[start, k])]
                    detail = f"swapped with {other} for {n} frames: swapped back"
                elif not sure:
                    detail = f"{what} for {n} frames: kept (the culprit is not known)"
                elif not drop:
                    detail = f"{what} for {n} frames: kept (--outliers drop drops it)"
                else:
                    detail = f"{what} for {n} frames: dropped (the fit treats it as missing)"
                events.append(MarkerEvent(lab, kind, start, n, detail, other))
    events.sort(key=lambda e: (e.start, e.marker, e.kind))
    return Cleaning(x, flagged, dropped, partner, events, opt, drop)


def gap_events(raw: np.ndarray, fitted: np.ndarray, labels: list[str]) -> list[MarkerEvent]:
    """gap_filled events: runs where a marker is missing in the file (raw (F, K, 3), NaN) and the
    fit gives it (fitted (F, K, 3))."""
    out = []
    filled = np.isnan(raw[..., 0]) & np.isfinite(fitted[..., 0])
    for k in np.flatnonzero(filled.any(axis=0)):
        for start, n in _runs(filled[:, k]):
            out.append(MarkerEvent(labels[k], "gap_filled", start, n,
                                   f"missing in the file for {n} frames: markers_fit.csv gives "
                                   "the fitted position"))
    return out
