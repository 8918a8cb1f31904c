"""Dynamic consistency of a fitted motion (issue 26): velocities that are the derivatives of the
positions, and momentum without jumps. The checks a biomechanist runs on a fit's outputs,
reported in ``summary.json`` (``dynamic_consistency``).

- **ω against the orientations.** For each segment and every window of ``window_s`` (0.1 s), ω
  integrated by the trapezoid rule, frame by frame in the lab frame
  (R(t + 1) ≈ exp([½ (ω(t) + ω(t + 1)) Δt]×) R(t)), against the orientation change
  R(t + n) R(t)ᵀ: the angle between the two rotations, degrees. Every window start is taken.
- **|dL/dt|.** The first difference of the whole-body linear momentum L = Σ m_i v_i, per frame
  interval, in body weights (M g): the net external force the motion implies.

Conventions: arrays are (frames, segments, ...); quaternions scalar-last, R body -> lab; NaN where
missing (a window with a missing sample gives NaN).
"""

from __future__ import annotations

import numpy as np

from mocap_fit.fit.exact1 import rotvec_quat
from mocap_fit.geometry.quaternion import quat_conj, quat_mul


def integration_error(q: np.ndarray, w: np.ndarray, rate: float, window_s: float = 0.1
                      ) -> np.ndarray:
    """The angle (deg) between ω integrated over each window and the orientation change of
    that window (module docstring), (F − n, S) for the windows starting at frames 0 .. F − n − 1,
    n = round(window_s · rate) frames (at least 1); NaN where a sample of the window is missing.

    Parameters
    ----------
    q : (F, S, 4) orientations, scalar-last, body -> lab
    w : (F, S, 3) angular velocities in the lab frame, rad/s
    rate : frame rate, Hz
    """
    n = max(1, int(round(window_s * rate)))
    n_f = q.shape[0]
    if n_f <= n:
        return np.full((0,) + q.shape[1:2], np.nan)
    dt = 1.0 / rate
    inc = rotvec_quat(0.5 * (w[1:] + w[:-1]) * dt)  # (F − 1, S, 4)
    m = n_f - n
    acc = np.zeros((m,) + q.shape[1:])
    acc[..., 3] = 1.0
    for j in range(n):  # compose the window's n increments: acc <- inc(t0 + j) ⊗ acc
        acc = quat_mul(inc[j:j + m], acc)
    true = quat_mul(q[n:], quat_conj(q[:m]))
    d = quat_mul(acc, quat_conj(true))
    ang = np.degrees(2.0 * np.arctan2(np.linalg.norm(d[..., :3], axis=-1), np.abs(d[..., 3])))
    ok = np.isfinite(q).all(axis=-1) & np.isfinite(w).all(axis=-1)  # (F, S)
    bad = np.zeros((m,) + ok.shape[1:], dtype=bool)
    for j in range(n + 1):
        bad |= ~ok[j:j + m]
    return np.where(bad, np.nan, ang)


def momentum_rate(L: np.ndarray, rate: float) -> np.ndarray:
    """|L(t + 1) − L(t)| · rate (F − 1,), N: the net external force the motion implies."""
    return np.linalg.norm(np.diff(L, axis=0), axis=-1) * rate


def consistency_summary(q, w, L, rate: float, mass: float, gravity: float, names: list[str],
                        time: np.ndarray, window_s: float = 0.1) -> dict:
    """summary.json's ``dynamic_consistency``: the worst ω integration error (deg) with its
    segment and window start (s), and the largest |dL/dt| (N and body weights) with its time."""
    err = integration_error(q, w, rate, window_s)
    out: dict = {"window_s": window_s, "omega_integration_max_deg": None,
                 "omega_integration_segment": None, "omega_integration_at_s": None,
                 "dL_dt_max_n": None, "dL_dt_max_body_weights": None, "dL_dt_at_s": None}
    if np.isfinite(err).any():
        t0, s = np.unravel_index(np.nanargmax(err), err.shape)
        out.update(omega_integration_max_deg=float(err[t0, s]),
                   omega_integration_segment=names[s], omega_integration_at_s=float(time[t0]))
    dl = momentum_rate(L, rate)
    if np.isfinite(dl).any():
        i = int(np.nanargmax(dl))
        out.update(dL_dt_max_n=float(dl[i]), dL_dt_max_body_weights=float(dl[i] / (mass * gravity)),
                   dL_dt_at_s=float(time[i]))
    return out
