"""Continuous (C¹) continuation of a correction beyond the frames where it is defined.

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


#: how long, beyond an interval's edge, :func:`join_edges` takes to join a curve (s)
JOIN_S = 0.1


def join_edges(base: np.ndarray, corr: np.ndarray, valid: np.ndarray, rate: float,
               join_s: float = JOIN_S) -> np.ndarray:
    """``base`` (F, ...), equal to ``corr`` where ``valid``, made C¹ at every edge of the valid
    intervals: within ``join_s`` beyond an edge (at most half the gap to the next interval) it
    is replaced by (1 − s) ℓ + s base, ℓ the edge's line (value and rate of ``corr``'s last
    (first) ``EDGE_FRAMES`` frames) and s = 3x² − 2x³ of the distance x (0 at the edge, 1 at the
    window's end), so that value and rate are continuous at both ends of the window. ``base``
    is continuous but may have a kink at the edges (a linear interpolation, a fade)."""
    out = np.array(base, dtype=float, copy=True)
    n = len(valid)
    runs = intervals(valid)
    shape = (-1, *([1] * (corr.ndim - 1)))
    for k, (a, b) in enumerate(runs):
        lo = runs[k - 1][1] if k > 0 else 0
        hi = runs[k + 1][0] if k + 1 < len(runs) else n
        w_before = a - lo if k == 0 else (a - lo) // 2
        w_after = hi - b if k + 1 == len(runs) else (hi - b) // 2
        span = max(join_s * rate, 1.0)
        for side, room in ((-1, w_before), (1, w_after)):
            m = int(min(room, np.ceil(span)))
            if m <= 0:
                continue
            v, r = _start(corr, a, b) if side < 0 else _end(corr, a, b)
            edge = a if side < 0 else b - 1
            d = np.arange(1, m + 1, dtype=float)
            idx = (edge + side * d).astype(int)
            x = np.clip(d / span, 0.0, 1.0)
            s = (3 * x**2 - 2 * x**3).reshape(shape)
            line = v + (side * r) * d.reshape(shape)
            out[idx] = (1 - s) * line + s * out[idx]
    return out
