"""The lab's vertical axis: every trial leaves the readers Z-up.

A file's vertical axis is taken from an explicit option, else from the C3D POINT:Y_SCREEN
parameter ("+Y" means Y-up, "+Z" Z-up), else from the markers: over the frames, the axis along
which the body extends most (head to feet) while standing or moving is vertical. A Y-up trial is
rotated by +90 degrees about the lab X axis, (x, y, z) -> (x, -z, y), a proper rotation, applied to
markers, plate corners, forces, centres of pressure and free moments (model outputs such as joint
angles stay as stored).
"""

from __future__ import annotations

import numpy as np

from mocap_fit.errors import InputError
from mocap_fit.trial import Trial

#: Rotation taking Y-up lab coordinates to Z-up ones.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def detect_vertical(markers: np.ndarray) -> str:
    """Guess "z" or "y" from (frames, markers, 3) positions: the axis of largest body extent."""
    if markers.shape[1] < 4:
        return "z"
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            extent = np.nanmedian(np.nanmax(markers, axis=1) - np.nanmin(markers, axis=1), axis=0)
    if not np.isfinite(extent).all():
        return "z"
    return "y" if extent[1] > 1.3 * max(extent[2], 1e-12) and extent[1] >= extent[0] else "z"


def rotate_trial(trial: Trial, rot: np.ndarray) -> None:
    """Apply a lab rotation (3, 3) in place to every vector quantity of the trial."""
    trial.markers = trial.markers @ rot.T
    for p in trial.force_plates:
        p.corners = p.corners @ rot.T
        for name in ("force", "cop", "free_moment", "force_pt", "cop_pt", "free_moment_pt"):
            setattr(p, name, getattr(p, name) @ rot.T)


def to_z_up(trial: Trial, vertical: str = "auto", y_screen_hint: str = "") -> Trial:
    """Return the trial in the Z-up lab frame, recording the file's own axis."""
    v = (vertical or "auto").lower()
    if v not in ("auto", "z", "y"):
        raise InputError(trial.source, f"unknown vertical axis {vertical!r} (auto, z or y)")
    if v == "auto":
        hint = y_screen_hint.strip().upper()
        if hint in ("+Y", "Y"):
            v = "y"
        elif hint in ("+Z", "Z"):
            v = "z"
        else:
            v = detect_vertical(trial.markers)
    trial.vertical_axis = v
    if v == "y":
        rotate_trial(trial, Y_UP_TO_Z_UP)
        trial.warnings.append("the file is Y-up; it was rotated into the Z-up lab frame")
    return trial
