"""Force plates from the C3D FORCE_PLATFORM group, types 1 to 4, into the lab frame.

Conventions
-----------
- Plate frame: the C3D spec's, read from FORCE_PLATFORM:CORNERS: corner 1 lies in the plate's
  (+x, +y) quadrant, corner 2 in (-x, +y), corner 3 in (-x, -y), corner 4 in (+x, -y). So the
  plate x axis is along (c1 - c2) + (c4 - c3), y along (c1 - c4) + (c2 - c3), z = x cross y (for
  most plates z points down into the plate).
- FORCE_PLATFORM:ORIGIN (types 2 and 4) is the vector from the centre of the working surface to the
  transducer origin, in plate coordinates; for type 3 it holds (a, b, az0), the sensor offsets and
  the height of the sensor plane below the surface.
- Sign: the channels mapped through the corner-defined plate axes give the force on the subject
  (the ground reaction force, upward for a standing subject), as BTK and ezc3d read them; the
  free moment is likewise the one the plate exerts on the subject.
- A plate is loaded while the vertical GRF is at least ``THRESHOLD_N``; outside that its centre of
  pressure is NaN.
- Resampling to the point rate averages the analog samples of each point frame (force and moment),
  and the COP is computed from the averaged values.
"""

from __future__ import annotations

import numpy as np

from mocap_fit.trial import ForcePlate

#: Standard gravity, m/s² (the default local g).
G0 = 9.80665
#: Vertical force (N) below which a plate counts as unloaded.
THRESHOLD_N = 20.0


def moment_unit_scale(unit: str, length_scale: float) -> float:
    """Factor to N m for an analog moment unit such as ``Nmm``, ``N.mm``, ``ntmm``, ``Nm``."""
    u = unit.strip().lower().replace(".", "").replace("*", "").replace(" ", "").replace("·", "")
    u = u.replace("nt", "n")
    if u.endswith("mm"):
        return 1e-3
    if u.endswith("cm"):
        return 1e-2
    if u.endswith("m"):
        return 1.0
    return length_scale


def plate_axes(corners: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) from plate coordinates to lab coordinates (columns: plate x, y, z)."""
    c1, c2, c3, c4 = corners
    x = (c1 - c2) + (c4 - c3)
    x = x / np.linalg.norm(x)
    y = (c1 - c4) + (c2 - c3)
    y = y - x * (x @ y)
    y = y / np.linalg.norm(y)
    z = np.cross(x, y)
    return np.column_stack([x, y, z])


def _plate_wrench(ptype: int, ch: np.ndarray, origin: np.ndarray):
    """Types 2, 3, 4: force and moment (plate coordinates) about the transducer origin, and the
    surface centre seen from that origin (its z is the surface height)."""
    if ptype == 3:
        a, b, az0 = origin
        fx12, fx34, fy14, fy23, fz1, fz2, fz3, fz4 = ch.T[:8]
        f = np.column_stack([fx12 + fx34, fy14 + fy23, fz1 + fz2 + fz3 + fz4])
        mx = b * (fz1 + fz2 - fz3 - fz4)
        my = a * (-fz1 + fz2 + fz3 - fz4)
        mz = b * (-fx12 + fx34) + a * (fy14 - fy23)
        # Kistler's formulas with a, b as signed in ORIGIN; the moments are about the centre of
        # the sensor plane, and the surface lies at z = az0 from it (negative: z points down).
        return f, np.column_stack([mx, my, mz]), np.array([0.0, 0.0, az0])
    # types 2 and 4 (type 4 already multiplied by CAL_MATRIX by the caller). ORIGIN goes from
    # the surface centre to the transducer, so the surface centre lies at -ORIGIN from it.
    return ch[:, 0:3], ch[:, 3:6], -np.asarray(origin, dtype=float)


def compute_plate(index: int, ptype: int, corners: np.ndarray, origin: np.ndarray,
                  channels: np.ndarray, moment_scale: np.ndarray, analog_rate: float,
                  ratio: int, zero: tuple[int, int] | None = None) -> ForcePlate:
    """Ground reaction force, COP and free moment of one plate in the lab frame (SI units).

    Parameters
    ----------
    channels : (samples, k) float array
        The plate's analog channels, scale and offset applied, in the file's units (type 4:
        already multiplied by its CAL_MATRIX).
    moment_scale : (k,) float array
        Per-channel factor to SI (moments to N m; 1 for forces; length_scale for type-1 COPs).
    corners, origin : in metres (lab frame / plate frame).
    ratio : int
        Analog samples per point frame.
    zero : [first, last) point-frame range (0-based) whose mean is subtracted (the C3D
        FORCE_PLATFORM:ZERO baseline), or None.
    """
    ch = channels * moment_scale[None, :]
    if zero is not None:
        a, b = zero
        if 0 <= a < b and b * ratio <= ch.shape[0]:
            base = ch[a * ratio : b * ratio].mean(axis=0)
            if ptype == 1:
                base[3:5] = 0.0  # type 1 stores the COP itself: no baseline on a position
            ch = ch - base
    rot = plate_axes(corners)
    centre = corners.mean(axis=0)

    def wrench_to_lab(chan: np.ndarray):
        if ptype == 1:  # Fx, Fy, Fz, COPx, COPy (from the surface centre), Tz
            f = chan[:, 0:3]
            cop_surface = np.column_stack([chan[:, 3], chan[:, 4], np.zeros(len(f))])
            tz = chan[:, 5]
        else:
            f, m, surf = _plate_wrench(ptype, chan, origin)
            with np.errstate(invalid="ignore", divide="ignore"):
                # M = c x F + Tz e_z about the transducer origin, c on the surface (z = sz)
                sz = surf[2]
                cx = (sz * f[:, 0] - m[:, 1]) / f[:, 2]
                cy = (m[:, 0] + sz * f[:, 1]) / f[:, 2]
            tz = m[:, 2] - cx * f[:, 1] + cy * f[:, 0]
            cop_surface = np.column_stack([cx - surf[0], cy - surf[1], np.zeros(len(f))])
        grf = f @ rot.T
        cop = centre + cop_surface @ rot.T
        free = tz[:, None] * rot[:, 2][None, :]
        loaded = grf[:, 2] >= THRESHOLD_N
        cop[~loaded] = np.nan
        free = np.where(loaded[:, None], free, 0.0)
        return grf, cop, free

    grf, cop, free = wrench_to_lab(ch)
    n_frames = ch.shape[0] // ratio if ratio else 0
    chp = ch[: n_frames * ratio].reshape(n_frames, ratio, -1).mean(axis=1)
    grf_pt, cop_pt, free_pt = wrench_to_lab(chp)
    return ForcePlate(index=index, type=ptype, corners=corners, analog_rate=analog_rate,
                      force=grf, cop=cop, free_moment=free, force_pt=grf_pt, cop_pt=cop_pt,
                      free_moment_pt=free_pt, threshold_n=THRESHOLD_N)


def cumtrapz(y: np.ndarray, dt: float) -> np.ndarray:
    """Cumulative trapezoid integral along axis 0, starting at 0 (a plate force's impulse and
    its double integral)."""
    out = np.zeros_like(y)
    out[1:] = np.cumsum(0.5 * (y[1:] + y[:-1]) * dt, axis=0)
    return out


#: quiet standing: the total vertical force within this fraction of its median ...
QUIET_TOLERANCE = 0.02
#: ... for at least this long (s)
QUIET_MIN_S = 0.3


def quiet_standing_weight(trial) -> tuple[float, float, float] | None:
    """The subject's weight (N) from the force plates: the mean total vertical force over the
    longest stretch (at least ``QUIET_MIN_S``) in which it stays within ``QUIET_TOLERANCE`` of
    that stretch's median and above 200 N (quiet standing with every foot on a plate). Returns
    (weight, t0, t1), or None without plates or without such a stretch (e.g. a walk, where no
    moment has the whole weight still on the plates)."""
    plates = trial.force_plates
    if not plates:
        return None
    n = trial.n_frames
    fz = np.zeros(n)
    for p in plates:
        f = p.force_pt[:n, 2]
        fz[: len(f)] += np.nan_to_num(f)
    win = max(2, int(round(QUIET_MIN_S * trial.rate)))
    best = None
    k = 0
    while k + win <= n:
        seg = fz[k:k + win]
        med = np.median(seg)
        if med > 200.0 and np.all(np.abs(seg - med) <= QUIET_TOLERANCE * med):
            end = k + win
            while end < n and abs(fz[end] - med) <= QUIET_TOLERANCE * med:
                end += 1
            if best is None or end - k > best[1] - best[0]:
                best = (k, end)
            k = end
        else:
            k += max(1, win // 4)
    if best is None:
        return None
    a, b = best
    return float(fz[a:b].mean()), float(trial.time[a]), float(trial.time[b - 1])
