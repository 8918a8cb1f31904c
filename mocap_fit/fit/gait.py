"""Spatio-temporal gait parameters and cycle-normalised curves, from foot strikes and foot offs.

Conventions: a gait cycle of one side runs from a foot strike to the next foot strike of the same
foot; it is complete when the opposite foot off, the opposite foot strike and the foot off of its
own foot lie inside it, in that order. Times in s, lengths in m, percentages of the cycle; the
direction of a stride is the horizontal displacement of its toe marker.

Definitions (stated once; they are Vicon Nexus's, whose values for the btk FlatFoot walk stored in
its ``ANALYSIS`` group they reproduce, see ``tests/test_events.py``):

- stride time: foot strike to the next foot strike of the same foot; cadence: 120 / stride time
  (steps per minute); step time: opposite foot strike to the foot strike closing the cycle;
- opposite foot off, opposite foot contact, foot off: those events' times in % of the cycle;
  stance = foot off − foot strike, swing = stride time − stance (s and %);
- single support: opposite foot off to opposite foot strike; double support: the two stretches
  with both feet down, (opposite foot off − foot strike) + (foot off − opposite foot strike);
- stride length: the horizontal distance the toe marker moves from the cycle's foot strike to
  the next (the stride's direction is that displacement); walking speed: stride length / stride
  time;
- step length: from the opposite toe at the opposite foot strike to this toe at the foot strike
  closing the cycle, along the stride's direction; step width (which Vicon does not report): the
  two heels' distance at those strikes across the stride's direction.

Per side the parameters are the mean over the complete cycles (each cycle is also kept), and the
"both" entry is the mean of the two sides.
"""

from __future__ import annotations

import numpy as np

from mocap_fit.trial import Event

OTHER = {"left": "right", "right": "left"}
N_POINTS = 101  # 0, 1, ..., 100 % of the cycle


def cycles(events: list[Event], side: str) -> list[dict]:
    """The complete gait cycles of one side: dicts with the times (s) of its foot strike
    ``start``, ``opposite_off``, ``opposite_strike``, ``off`` and the next strike ``end``."""
    def times(s, kind):
        return sorted(e.time for e in events if e.side == s and e.kind == kind)

    strikes = times(side, "Foot Strike")
    offs = times(side, "Foot Off")
    o_strikes = times(OTHER[side], "Foot Strike")
    o_offs = times(OTHER[side], "Foot Off")
    out = []
    for a, b in zip(strikes[:-1], strikes[1:], strict=True):
        def inside(ts, lo, hi):
            return [t for t in ts if lo < t < hi]
        oo, os_, of = inside(o_offs, a, b), inside(o_strikes, a, b), inside(offs, a, b)
        if len(oo) != 1 or len(os_) != 1 or len(of) != 1:
            continue
        if not (oo[0] < os_[0] < of[0]):
            continue
        out.append({"start": a, "opposite_off": oo[0], "opposite_strike": os_[0], "off": of[0],
                    "end": b})
    return out


def _at(x: np.ndarray, t: float, rate: float) -> np.ndarray:
    """A trajectory (F, 3) at time t (linear between frames)."""
    f = t * rate
    k = int(np.clip(np.floor(f), 0, len(x) - 2))
    w = f - k
    return (1.0 - w) * x[k] + w * x[k + 1]


def spatiotemporal(events: list[Event], heel: dict[str, np.ndarray],
                   toe: dict[str, np.ndarray], rate: float) -> dict:
    """The parameters per side ("left", "right": mean over complete cycles, with "cycles" the
    per-cycle values and "n_cycles") and "both" (mean of the sides); see the module docstring.
    ``heel``, ``toe``: side -> marker trajectory (F, 3)."""
    out: dict = {}
    for side in ("left", "right"):
        rows = []
        for c in cycles(events, side):
            a, b = c["start"], c["end"]
            T = b - a
            row = {
                "start_s": a, "end_s": b, "stride_time_s": T, "cadence_steps_min": 120.0 / T,
                "step_time_s": b - c["opposite_strike"],
                "opposite_foot_off_pct": 100.0 * (c["opposite_off"] - a) / T,
                "opposite_foot_contact_pct": 100.0 * (c["opposite_strike"] - a) / T,
                "foot_off_pct": 100.0 * (c["off"] - a) / T,
                "stance_s": c["off"] - a, "swing_s": b - c["off"],
                "stance_pct": 100.0 * (c["off"] - a) / T, "swing_pct": 100.0 * (b - c["off"]) / T,
                "single_support_s": c["opposite_strike"] - c["opposite_off"],
                "double_support_s": (c["opposite_off"] - a) + (c["off"] - c["opposite_strike"]),
            }
            row["double_support_pct"] = 100.0 * row["double_support_s"] / T
            row["single_support_pct"] = 100.0 * row["single_support_s"] / T
            o = OTHER[side]
            if side in toe and o in toe:
                t0, t1 = _at(toe[side], a, rate)[:2], _at(toe[side], b, rate)[:2]
                to = _at(toe[o], c["opposite_strike"], rate)[:2]
                stride = t1 - t0
                length = float(np.linalg.norm(stride))
                if np.isfinite(length) and length > 0:
                    d = stride / length
                    row["stride_length_m"] = length
                    row["step_length_m"] = float(np.dot(t1 - to, d))
                    row["walking_speed_m_s"] = length / T
                    if side in heel and o in heel:
                        h1 = _at(heel[side], b, rate)[:2]
                        ho = _at(heel[o], c["opposite_strike"], rate)[:2]
                        row["step_width_m"] = float(abs(d[0] * (h1 - ho)[1] - d[1] * (h1 - ho)[0]))
            rows.append({k: float(v) for k, v in row.items()})
        mean = {}
        for key in (rows[0] if rows else {}):
            if key in ("start_s", "end_s"):
                continue
            vals = [r[key] for r in rows if key in r and np.isfinite(r[key])]
            if vals:
                mean[key] = float(np.mean(vals))
        out[side] = {**mean, "n_cycles": len(rows), "cycles": rows}
    both = {}
    for key in out["left"]:
        if key in ("cycles", "n_cycles") or key not in out["right"]:
            continue
        both[key] = 0.5 * (out["left"][key] + out["right"][key])
    out["both"] = both
    return out


def normalise_cycles(values: np.ndarray, rate: float, spans: list[tuple[float, float]],
                     partial: bool = False) -> np.ndarray:
    """Curves (F, ...) resampled at 0-100 % of each cycle (C, N_POINTS, ...), linear between
    frames. A cycle with a missing frame is NaN throughout, unless ``partial`` (the joint moments,
    known only where the plates measure a stance): then only the points between a missing frame
    and its neighbours are NaN."""
    n = len(values)
    t = np.arange(n) / rate
    flat = values.reshape(n, -1)
    out = np.full((len(spans), N_POINTS, flat.shape[1]), np.nan)
    for c, (a, b) in enumerate(spans):
        tq = a + (b - a) * np.linspace(0.0, 1.0, N_POINTS)
        lo, hi = int(np.floor(a * rate)), min(n, int(np.ceil(b * rate)) + 1)
        for j in range(flat.shape[1]):
            y = flat[:, j]
            ok = np.isfinite(y)
            if ok.sum() < 2:
                continue
            if partial:
                r = np.interp(tq, t, np.where(ok, y, 0.0))
                r[np.interp(tq, t, ok.astype(float)) < 1.0 - 1e-9] = np.nan
            else:
                r = np.interp(tq, t[ok], y[ok])
                if not ok[lo:hi].all():  # a cycle that spans a gap is not interpolated across it
                    r[:] = np.nan
            out[c, :, j] = r
    return out.reshape((len(spans), N_POINTS) + values.shape[1:])
