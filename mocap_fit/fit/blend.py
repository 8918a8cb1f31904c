"""Continuation of a correction beyond the frames where it is defined: C¹ for stage 2's
momentum targets (:func:`continue_c1`), C² for the CM the fit holds (:func:`continue_c2`,
:func:`cm_target`). Time first, shapes (F, ...).

Stage 2 corrects the unconstrained velocities only where a reference applies: its momentum
targets are the reference's L and H, the unconstrained ones plus a correction. Where that
correction simply stopped at an interval's edge, the velocities would step there (the momentum
jumps of issue 26: 1.2 body weights in one frame on the btk walk).
:func:`continue_c1` carries a correction defined on some frames to every frame, with its value
and its rate continuous at every edge (time first, shapes (F, ...)):

- between two intervals less than two fades apart, a cubic Hermite curve from one edge's value
  and rate to the next's;
- elsewhere (before the first interval, after the last, and across longer gaps) each edge's value
  and rate continued as a line and faded to zero by a cosine over ``fade_s`` seconds (zero rate
  at both ends of the fade), and zero beyond.

An edge's rate is the slope of the least-squares line through the correction's last (first)
``EDGE_FRAMES`` frames of the interval.

The CM the trajectory fit holds is differentiated twice by the kinetics, so its continuation
must also keep the acceleration continuous: :func:`continue_c2` matches the correction's value,
rate and curvature at each edge (quintic fades), with the fades' accelerations bounded
(``FADE_ACCEL``) and the shift a carried rate puts on the body bounded too (``FADE_SHIFT_M``).
"""

from __future__ import annotations

import numpy as np

from mocap_fit.runs import intervals

#: frames of an interval that give its edge's rate
EDGE_FRAMES = 5
#: how long a correction fades beyond the outermost intervals (s)
FADE_S = 0.25


def _edge(c: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Value at frame idx[0] and rate (per frame, forwards in time) of the least-squares line
    through c[idx]."""
    if idx.size == 1:
        return c[idx[0]], np.zeros(c.shape[1:])
    t = (idx - idx[0]).astype(float)
    a = np.column_stack([np.ones(idx.size), t])
    coef, *_ = np.linalg.lstsq(a, c[idx].reshape(idx.size, -1), rcond=None)
    return coef[0].reshape(c.shape[1:]), coef[1].reshape(c.shape[1:])


def _start(c, a, b):
    """Value and rate at an interval's first frame a (interval [a, b))."""
    return _edge(c, np.arange(a, min(a + EDGE_FRAMES, b)))


def _end(c, a, b):
    """Value and rate at an interval's last frame b - 1."""
    return _edge(c, np.arange(b - 1, max(b - 1 - EDGE_FRAMES, a - 1), -1))


def continue_c1(corr: np.ndarray, valid: np.ndarray, rate: float, fade_s: float = FADE_S
                ) -> tuple[np.ndarray, np.ndarray]:
    """``corr`` (F, ...) where ``valid`` (F,), continued C¹ to every frame (module docstring).

    Returns the continued correction (F, ...) and where it is non-zero or defined (F,)."""
    n = len(valid)
    out = np.zeros(corr.shape)
    runs = intervals(valid)
    if not runs:
        return out, np.zeros(n, dtype=bool)
    on = np.asarray(valid, dtype=bool).copy()
    shape = (-1, *([1] * (corr.ndim - 1)))
    for a, b in runs:
        out[a:b] = corr[a:b]
    span = max(fade_s * rate, 1.0)

    def fade(d):
        return np.where(d < span, 0.5 * (1.0 + np.cos(np.pi * d / span)), 0.0)

    # between intervals less than two fades apart: the cubic Hermite from one edge's value and
    # rate to the next's; otherwise (and before the first, after the last) each edge's line,
    # faded by a cosine
    for k, (a, b) in enumerate(runs):
        nxt = runs[k + 1] if k + 1 < len(runs) else None
        prv = runs[k - 1] if k > 0 else None
        if prv is None or a - prv[1] >= 2 * span:
            v, r = _start(corr, a, b)
            lo = 0 if prv is None else prv[1]
            d = (a - np.arange(lo, a)).astype(float)  # frames before the edge
            out[lo:a] += (v - r * d.reshape(shape)) * fade(d).reshape(shape)
            on[lo:a] |= fade(d) > 0
        if nxt is None or nxt[0] - b >= 2 * span:
            v, r = _end(corr, a, b)
            hi = n if nxt is None else nxt[0]
            d = (np.arange(b, hi) - (b - 1)).astype(float)  # frames after the edge
            out[b:hi] += (v + r * d.reshape(shape)) * fade(d).reshape(shape)
            on[b:hi] |= fade(d) > 0
        else:
            c, e = nxt
            ve, re = _end(corr, a, b)
            vs, rs = _start(corr, c, e)
            h = float(c - (b - 1))
            t = ((np.arange(b, c) - (b - 1)) / h).reshape(shape)
            out[b:c] = ((2 * t**3 - 3 * t**2 + 1) * ve + (t**3 - 2 * t**2 + t) * h * re
                        + (-2 * t**3 + 3 * t**2) * vs + (t**3 - t**2) * h * rs)
            on[b:c] = True
    return out, on


#: the acceleration (m/s²) :func:`continue_c2`'s fades may add beyond the edge's own curvature,
#: where the fades are long enough: 2.5 % of g, 21 N on an 85 kg walker (with 1 m/s² and fades
#: from 0.1 s the shortest fades took pycgm's residual force to 200 N just before its reference)
FADE_ACCEL = 0.25
#: the fades :func:`continue_c2` may take (s): the shortest that keeps ``FADE_ACCEL``, else the
#: longest. Longer fades hold the CM off the markers' for longer, and a stance leg with it off
#: its plate's centre of pressure: with fades up to 0.5 s, btk's right knee and hip moments
#: moved from Vicon's by 0.16 and 0.17 N m/kg RMS, against 0.09 and 0.10 with 0.25 s (and 0.11
#: and 0.12 with the earlier cosine fade, its reference without the force bias)
FADE_CHOICES_S = (0.1, 0.15, 0.25)
#: ... and a fade no longer than keeps the shift its edge's rate carries under this (m): a fade
#: of T s moves the body by 0.2 T Δv (CMU 85_12's flights meet its markers' CM at up to
#: 0.5 m/s; carried over 0.5 s, the target stood 15 cm off them and the trajectory fit did not
#: converge)
FADE_SHIFT_M = 0.01

#: the largest value of :func:`_p1` on [0, 1]
_P1_MAX = 0.197


def _p0(s):
    """1 at s = 0 to 0 at s = 1, its first and second derivatives zero at both ends."""
    return 1.0 - s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


def _p1(s):
    """0 at both ends, slope 1 at s = 0 and 0 at s = 1, second derivative zero at both."""
    return s - s**3 * (6.0 - 8.0 * s + 3.0 * s**2)


def _p2(s):
    """0 with zero slope at s = 0, second derivative 1 there; value, slope and second
    derivative zero at s = 1."""
    return 0.5 * s**2 * (1.0 - s) ** 3


#: the frames of an interval (at least; else 0.1 s) whose local quadratic gives its edge's
#: rate and curvature in :func:`continue_c2`
CURVE_FRAMES = 5


def _edge_quadratic(c: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """c[idx[0]], and the rate and curvature (per frame, per frame², along idx) of the
    least-squares quadratic through c[idx] that passes through it (the curvature zero with
    fewer than three frames)."""
    v = c[idx[0]]
    zero = np.zeros(c.shape[1:])
    if idx.size == 1:
        return v, zero, zero
    d = np.abs(idx - idx[0]).astype(float)
    y = (c[idx] - v).reshape(idx.size, -1)
    if idx.size == 2:
        return v, (y[1] / d[1]).reshape(c.shape[1:]), zero
    a = np.column_stack([d, 0.5 * d**2])
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    return v, coef[0].reshape(c.shape[1:]), coef[1].reshape(c.shape[1:])


def _p0dd(s):
    return -s * (60.0 - 180.0 * s + 120.0 * s**2)


def _p1dd(s):
    return -s * (36.0 - 96.0 * s + 60.0 * s**2)


def _p2dd(s):
    return (1.0 - s) * ((1.0 - s) ** 2 - 6.0 * s * (1.0 - s) + 3.0 * s**2)


_S = np.linspace(0.0, 1.0, 101)
_DD = np.stack([_p0dd(_S), _p1dd(_S), _p2dd(_S)])  # (3, grid)


def _fade_span(v, r, q, rate: float, room: float, accel: float) -> float:
    """Frames of the fade of value v (m), rate r (m per frame) and curvature q (m per frame²)
    by _p0, _p1 and _p2 together: the shortest choice in ``FADE_CHOICES_S`` whose combined
    acceleration stays under ``accel`` (m/s²; the curvature's own |q| at the edge excepted), no
    longer than keeps the rate's shift under ``FADE_SHIFT_M``, at most ``room``."""
    v, r, q = (np.asarray(x, dtype=float).reshape(-1) for x in (v, r, q))
    r_s = float(np.max(np.abs(r))) * rate  # m/s
    longest = FADE_SHIFT_M / (_P1_MAX * r_s) if r_s > 0 else np.inf
    budget = accel + float(np.max(np.abs(q))) * rate**2
    pick = FADE_CHOICES_S[-1]
    for t_s in FADE_CHOICES_S:
        span = t_s * rate
        peak = np.abs(v[:, None] * _DD[0] / span**2 + r[:, None] * _DD[1] / span
                      + q[:, None] * _DD[2]).max() * rate**2
        if peak <= budget:
            pick = t_s
            break
    pick = min(pick, max(longest, FADE_CHOICES_S[0]))
    return max(min(pick * rate, room), 1.0)


def continue_c2(corr: np.ndarray, valid: np.ndarray, rate: float, accel: float = FADE_ACCEL
                ) -> tuple[np.ndarray, np.ndarray]:
    """``corr`` (F, ...) where ``valid`` (F,), continued to every frame with its value, rate and
    curvature continuous at the intervals' edges, and all three continuous where a fade ends:

    - at each edge, the value is the interval's own edge sample and the rate and curvature
      those of the least-squares quadratic through its first (last) ``CURVE_FRAMES`` frames or
      0.1 s, through that sample (:func:`_edge_quadratic`);
    - beyond the outermost edges the three fade together by quintic polynomials (:func:`_p0`,
      :func:`_p1`, :func:`_p2`, each with zero value, slope and curvature at the far end) over
      the shortest fade in ``FADE_CHOICES_S`` whose acceleration stays within ``accel`` (m/s²,
      for a correction in metres) of the edge's own curvature, else the longest, no longer than
      keeps the shift a carried rate gives under ``FADE_SHIFT_M`` (:func:`_fade_span`), and at
      most the room to the trial's end;
    - between two intervals the edges' values are joined by the quintic with zero slopes and
      curvatures at both ends across the whole gap, and each edge's rate and curvature fade as
      above within half the gap.

    Returns the continued correction (F, ...) and where it is held (F,): valid, between
    intervals, or within a fade."""
    n = len(valid)
    out = np.zeros(corr.shape)
    runs = intervals(valid)
    if not runs:
        return out, np.zeros(n, dtype=bool)
    on = np.asarray(valid, dtype=bool).copy()
    shape = (-1, *([1] * (corr.ndim - 1)))
    edges = []
    m = max(CURVE_FRAMES, int(round(0.1 * rate)))
    for a, b in runs:
        out[a:b] = corr[a:b]
        vs, rs, qs = _edge_quadratic(corr, np.arange(a, min(a + m, b)))
        ve, re, qe = _edge_quadratic(corr, np.arange(b - 1, max(b - 1 - m, a - 1), -1))
        # rates away from the interval, per frame; curvatures the same either way
        edges.append(((vs, -rs, qs), (ve, -re, qe)))

    def add_fade(idx, d, v, r, q, room):
        span = _fade_span(v, r, q, rate, room, accel)
        s = np.clip(d / span, 0.0, 1.0).reshape(shape)
        out[idx] += v * _p0(s) + r * span * _p1(s) + q * span**2 * _p2(s)
        return d < span

    zero = np.zeros(corr.shape[1:])
    for k, (a, b) in enumerate(runs):
        (vs, rs, qs), (ve, re, qe) = edges[k]
        if k == 0 and a > 0:  # before the first interval
            idx = np.arange(0, a)
            on[idx] = add_fade(idx, (a - idx).astype(float), vs, rs, qs, a + 1.0)
        if k + 1 == len(runs):  # after the last
            if b < n:
                idx = np.arange(b, n)
                on[idx] = add_fade(idx, (idx - (b - 1)).astype(float), ve, re, qe,
                                   n - b + 1.0)
            continue
        c = runs[k + 1][0]
        (vn, rn, qn), _ = edges[k + 1]
        idx = np.arange(b, c)
        h = float(c - (b - 1))
        t = ((idx - (b - 1)) / h).reshape(shape)
        out[idx] = ve * _p0(t) + vn * _p0(1.0 - t)
        add_fade(idx, (idx - (b - 1)).astype(float), zero, re, qe, h / 2.0)
        add_fade(idx, (c - idx).astype(float), zero, rn, qn, h / 2.0)
        on[idx] = True
    return out, on


def cm_target(ref_com: np.ndarray, valid: np.ndarray, free_com: np.ndarray, rate: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """The whole-body CM (F, 3) that stage 1 and the trajectory fit hold, and where (F,): the
    reference ``ref_com`` where it applies (``valid``); elsewhere the unconstrained jointed
    fit's CM ``free_com`` plus the reference's offset from it, continued by
    :func:`continue_c2` (joined across the gaps between intervals, faded beyond the outermost
    edges). Without the offset the body would jump by it at an interval's ends (up to the 3 cm
    the reference may depart from the markers); with a continuation that is only C¹ (a 0.25 s
    cosine fade), the acceleration steps at the edge by the fade's curvature: a 1 cm offset
    faded so is 0.8 m/s², 70 N on a 90 kg walker."""
    finite = np.isfinite(free_com).all(axis=1)
    use = valid & finite
    if not use.any():
        return ref_com, valid
    corr = np.where(use[:, None], ref_com - np.nan_to_num(free_com), 0.0)
    cont, on = continue_c2(corr, use, rate)
    target = np.where(valid[:, None], ref_com, free_com + cont)
    return target, (on & finite) | valid
