"""The data that flows out of the readers: :class:`Trial` and :class:`ForcePlate`.

Conventions (stated once, here, for every reader and writer):

- SI units: metres, seconds, newtons, newton-metres. Readers convert from the file's units.
- The first dimension of every time-series array is time (frames).
- Marker positions are shaped (frames, markers, 3); a missing sample is NaN in all three columns.
- The lab frame is Z-up and right-handed; a Y-up file is rotated on reading (see
  :mod:`mocap_fit.io.vertical`), and ``Trial.vertical_axis`` says what the file itself used.
- Ground reaction force is the force the plate exerts on the subject (upward when standing).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class ForcePlate:
    """One force plate, already in the lab frame and in SI units.

    Attributes
    ----------
    index : int
        1-based plate number as in the file.
    type : int
        C3D FORCE_PLATFORM:TYPE (1, 2, 3 or 4).
    corners : (4, 3) float array, m
        Plate corners in the lab frame, in the file's order.
    analog_rate : float, Hz
    force, cop, free_moment : (samples, 3) arrays at the analog rate
        Ground reaction force on the subject (N), centre of pressure (m; NaN while unloaded) and
        free moment about the vertical through the COP (N m), lab frame.
    force_pt, cop_pt, free_moment_pt : (frames, 3) arrays at the point rate
        The same, resampled by averaging the analog samples of each point frame (COP computed from
        the averaged force and moment).
    threshold_n : float
        Vertical force below which the plate counts as unloaded (COP is NaN).
    """

    index: int
    type: int
    corners: np.ndarray
    analog_rate: float
    force: np.ndarray
    cop: np.ndarray
    free_moment: np.ndarray
    force_pt: np.ndarray
    cop_pt: np.ndarray
    free_moment_pt: np.ndarray
    threshold_n: float

    def loaded(self) -> np.ndarray:
        """Boolean (frames,) mask of point frames in which the plate is loaded."""
        return self.force_pt[:, 2] >= self.threshold_n


EVENT_KINDS = ("Foot Strike", "Foot Off", "Take-Off", "Landing")


@dataclass(frozen=True)
class Event:
    """One gait or jump event.

    Attributes
    ----------
    time : float, s
        Trial time (0 at the first frame, as in every table).
    side : str
        "left", "right" or "general" (a jump's take-off and landing).
    kind : str
        One of ``EVENT_KINDS`` for the events mocap-fit detects; a file's own event keeps its
        label otherwise (Vicon's "General" events, "Start", "End").
    source : str
        "plates", "markers" or "file".
    """

    time: float
    side: str
    kind: str
    source: str

    def frame(self, rate: float) -> int:
        """The nearest frame index (0-based) at the point rate ``rate``."""
        return int(round(self.time * rate))


@dataclass
class Trial:
    """A motion-capture trial as mocap-fit sees it.

    Attributes
    ----------
    labels : list of str
        Marker labels, stripped and unique.
    rate : float, Hz
        Point (marker) rate.
    markers : (frames, markers, 3) float array, m
        NaN where a sample is missing.
    first_frame : int
        Frame number of the first frame, as in the file.
    source : Path or None
    analog_labels, analog_units : list of str
    analog_rate : float, Hz
    analog : (samples, channels) float array
        Analog values with scale and offset applied, in the units of ``analog_units``.
    force_plates : list of ForcePlate
    subject : dict
        Subject parameters found in the file, SI units where they are lengths or masses
        (e.g. ``Bodymass`` kg, ``Height`` m, ``LeftLegLength`` m, ``MarkerDiameter`` m).
    vertical_axis : str
        The file's vertical axis ("z" or "y") before conversion to the Z-up lab frame.
    units_stored : str
        Length unit of the points as stored in the file ("mm", "cm" or "m").
    model_outputs : dict
        Non-marker points of processed C3D files (angles, forces, moments, powers, scalars), by
        label, as stored (not converted); shaped (frames, 3).
    events : list of Event
        The file's own events (C3D ``EVENT`` group) inside the trial, source "file", in time
        order.
    warnings : list of str
        What the reader had to say (duplicate labels renamed, units assumed, ...).
    """

    labels: list[str]
    rate: float
    markers: np.ndarray
    first_frame: int = 1
    source: Path | None = None
    analog_labels: list[str] = field(default_factory=list)
    analog_units: list[str] = field(default_factory=list)
    analog_rate: float = 0.0
    analog: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    force_plates: list[ForcePlate] = field(default_factory=list)
    subject: dict = field(default_factory=dict)
    vertical_axis: str = "z"
    units_stored: str = "m"
    model_outputs: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return int(self.markers.shape[0])

    @property
    def n_markers(self) -> int:
        return int(self.markers.shape[1])

    @property
    def time(self) -> np.ndarray:
        """(frames,) time in seconds, 0 at the first frame."""
        return np.arange(self.n_frames) / self.rate

    @property
    def duration(self) -> float:
        return (self.n_frames - 1) / self.rate if self.n_frames else 0.0

    def marker(self, label: str) -> np.ndarray:
        """(frames, 3) trajectory of one marker, by label or bare name (KeyError if absent)."""
        return self.markers[:, self.index()[label]]

    def index(self) -> dict[str, int]:
        """Label -> column index, including bare names for ``Subject:Marker`` labels.

        A label ``Derrick:C7`` is also found as ``C7`` when no other label has that bare name.
        """
        idx = {lab: i for i, lab in enumerate(self.labels)}
        bare: dict[str, list[int]] = {}
        for i, lab in enumerate(self.labels):
            if ":" in lab:
                bare.setdefault(lab.rsplit(":", 1)[1], []).append(i)
        for name, cols in bare.items():
            if name not in idx and len(cols) == 1:
                idx[name] = cols[0]
        return idx
