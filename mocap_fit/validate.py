"""The one place for the rules every number entering mocap-fit must satisfy (below every layer).

Each quantity has a *possible* range (outside it: an :class:`InputError` naming the file or
option, the field and the value) and, for body measurements, a narrower *plausible* one (outside
it: a warning, returned to the caller to report). Values must be real numbers (not text, not a
boolean, not NaN or ±inf). Units are SI.
"""

from __future__ import annotations

import math

import numpy as np

from mocap_fit.errors import InputError

#: quantity -> (possible (lo, hi), plausible (lo, hi) or None); lo exclusive where 0
LIMITS: dict[str, tuple[tuple[float, float], tuple[float, float] | None]] = {
    "rate_hz": ((0.0, 1e5), None),
    "mass_kg": ((0.0, 600.0), (10.0, 250.0)),
    "height_m": ((0.0, 3.0), (0.8, 2.3)),
    "segment_mass_kg": ((0.0, 300.0), None),
    "length_m": ((0.0, 3.0), None),  # leg lengths, segment lengths
    "width_m": ((0.0, 1.0), (0.01, 0.3)),  # joint widths, thicknesses, offsets, marker diameter
    "offset_m": ((-3.0, 3.0), None),  # body coordinates of markers and joints
    "inertia_kg_m2": ((0.0, 100.0), None),  # principal moments of a segment
    "gravity_m_s2": ((9.7, 9.9), None),
    "time_s": ((-1e7, 1e7), None),
    "frame": ((-1e9, 1e9), None),
}
#: marker coordinates beyond this (m) are read as missing (a corrupt sample, not a position)
MAX_COORDINATE_M = 1e4


def number(value, where, field: str, quantity: str, warnings: list[str] | None = None,
           lo_inclusive: bool = False) -> float:
    """``value`` as a float within the quantity's possible range (an InputError otherwise), with
    a warning appended to ``warnings`` outside the plausible range."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                raise InputError(where, f"{field}: {value!r} is not a number") from None
        else:
            raise InputError(where, f"{field}: {value!r} is not a number")
    v = float(value)
    if not math.isfinite(v):
        raise InputError(where, f"{field}: {v} is not finite")
    (lo, hi), plausible = LIMITS[quantity]
    if not ((v >= lo if lo_inclusive else v > lo) and v <= hi):
        raise InputError(where, f"{field}: {v:g} is outside the possible range "
                                f"({lo:g}, {hi:g}]")
    if plausible and warnings is not None and not plausible[0] <= v <= plausible[1]:
        warnings.append(f"implausible value: {field} = {v:g} is outside {plausible[0]:g}-"
                        f"{plausible[1]:g} (check the units)")
    return v


def measurement_quantity(name: str) -> str | None:
    """The quantity of a subject measurement by its name (Plug-in Gait's PROCESSING names)."""
    n = name.lower()
    if n == "bodymass":
        return "mass_kg"
    if n == "height":
        return "height_m"
    if n.endswith("leglength") or n.endswith("asistrocanterdistance") or \
            n in ("interasisdistance", "pelvislength"):
        return "length_m"
    if n.endswith(("width", "thickness", "offset")) or n == "markerdiameter":
        return "width_m"
    return None


def subject(values: dict, where, warnings: list[str] | None = None,
            drop_unset: bool = False) -> dict[str, float]:
    """Subject measurements checked by their names' quantities (unknown names pass as finite
    numbers). With ``drop_unset`` (a file's PROCESSING group, where 0 means "not entered"), a
    measurement of exactly 0 is left out with a warning instead of being an error."""
    out = {}
    for k, v in values.items():
        if drop_unset and isinstance(v, int | float) and not isinstance(v, bool) and v == 0 \
                and measurement_quantity(k) is not None:
            if warnings is not None:
                warnings.append(f"{k} is 0 in the file (not entered): ignored")
            continue
        q = measurement_quantity(k)
        if q is None:
            try:
                f = float(v)
            except (TypeError, ValueError):
                raise InputError(where, f"{k}: {v!r} is not a number") from None
            if not math.isfinite(f):
                raise InputError(where, f"{k}: {f} is not finite")
            out[k] = f
        else:
            out[k] = number(v, where, k, q, warnings)
    return out


def inertia(matrix: np.ndarray, where, field: str) -> np.ndarray:
    """A segment inertia tensor (3, 3), kg m²: symmetric, positive definite, principal moments
    within the possible range and satisfying the triangle inequality (I1 + I2 ≥ I3, as every
    rigid body's do)."""
    a = np.asarray(matrix, dtype=float)
    if a.shape != (3, 3) or not np.isfinite(a).all():
        raise InputError(where, f"{field} must be a finite 3 x 3 matrix")
    scale = np.abs(a).max()
    if not np.allclose(a, a.T, atol=1e-12 + 1e-9 * scale):
        raise InputError(where, f"{field} is not symmetric")
    ev = np.linalg.eigvalsh(0.5 * (a + a.T))
    if ev.min() <= 0:
        raise InputError(where, f"{field} is not positive definite")
    if ev.max() > LIMITS["inertia_kg_m2"][0][1]:
        raise InputError(where, f"{field}: a principal moment of {ev.max():g} kg m² is beyond "
                                "any human segment's")
    if ev[0] + ev[1] < ev[2] * (1.0 - 1e-9):
        raise InputError(where, f"{field}: principal moments {ev[0]:.3g}, {ev[1]:.3g}, "
                                f"{ev[2]:.3g} violate the triangle inequality")
    return a


def coordinates(markers: np.ndarray) -> tuple[np.ndarray, int]:
    """Marker coordinates with non-finite or impossible values (beyond ``MAX_COORDINATE_M``) set
    missing (the whole sample); returns the array and how many samples were so dropped."""
    bad = ~np.isfinite(markers).all(axis=-1) | (np.abs(markers) > MAX_COORDINATE_M).any(axis=-1)
    finite_before = np.isfinite(markers).all(axis=-1)
    dropped = int((bad & finite_before).sum())
    if bad.any():
        markers = np.where(bad[..., None], np.nan, markers)
    return markers, dropped
