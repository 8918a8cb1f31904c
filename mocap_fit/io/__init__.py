"""Readers and writers: C3D, wide CSV, Vicon Nexus CSV and OpenSim TRC, into :class:`Trial`.

:func:`load_trial` dispatches on the file's content, not only its extension.
"""

from __future__ import annotations

from pathlib import Path

from mocap_fit.errors import InputError
from mocap_fit.io.c3d_reader import load_c3d
from mocap_fit.io.tables import read_trc, read_vicon_csv, read_wide_csv, write_trc, write_wide_csv
from mocap_fit.trial import Trial

__all__ = ["load_trial", "load_c3d", "read_trc", "read_vicon_csv", "read_wide_csv", "write_trc",
           "write_wide_csv", "sniff_format"]


def sniff_format(path: Path, head: bytes) -> str:
    """"c3d", "trc", "vicon_csv" or "csv" from the first bytes of a file."""
    if len(head) >= 2 and head[1] == 0x50 and head[0] >= 1:
        return "c3d"
    try:
        text = head.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = ""
    first = text.lstrip().split("\n", 1)[0].strip() if text else ""
    if first.startswith("PathFileType"):
        return "trc"
    if first.split(",")[0].strip() in ("Trajectories", "Devices"):
        return "vicon_csv"
    stripped = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    if stripped and stripped[0].lower().startswith("frame,time"):
        return "csv"
    if path.suffix.lower() == ".c3d":
        return "c3d"
    raise InputError(path, "not a C3D, CSV or TRC file (unrecognised content)")


def load_trial(path: str | Path, vertical: str = "auto") -> Trial:
    """Load a marker trial from C3D, wide CSV, Vicon Nexus CSV or TRC.

    Raises :class:`~mocap_fit.errors.InputError` (one line naming the file and the problem) for a
    missing, unreadable, empty, truncated or unrecognised file.

    Examples
    --------
    >>> from mocap_fit.io import load_trial
    >>> trial = load_trial("tests/data/c3d/pycgm/Static_trial.c3d")  # doctest: +SKIP
    >>> trial.markers.shape  # (frames, markers, 3), metres  # doctest: +SKIP
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file")
    if path.is_dir():
        raise InputError(path, "is a directory, not a trial file")
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError as exc:
        raise InputError(path, f"cannot be read ({exc.strerror or exc})") from None
    if not head:
        raise InputError(path, "the file is empty")
    kind = sniff_format(path, head)
    try:
        if kind == "c3d":
            return checked(load_c3d(path, vertical=vertical))
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(path, "not a C3D, CSV or TRC file (binary content)") from None
    except OSError as exc:
        raise InputError(path, f"cannot be read ({exc.strerror or exc})") from None
    reader = {"trc": read_trc, "vicon_csv": read_vicon_csv, "csv": read_wide_csv}[kind]
    return checked(reader(path, text=text, vertical=vertical))


def checked(trial):
    """The boundary checks every reader's trial passes (:mod:`mocap_fit.validate`): a rate and a
    first frame that are finite and possible (an error otherwise); marker coordinates that are
    not finite or beyond 10 km, and analog samples that are not finite, read as missing with a
    warning; subject measurements within their possible ranges (an error) and plausible ones (a
    warning)."""
    import numpy as np

    from mocap_fit import validate

    src = trial.source
    trial.rate = validate.number(trial.rate, src, "point rate", "rate_hz")
    trial.first_frame = int(validate.number(trial.first_frame, src, "first frame number",
                                            "frame", lo_inclusive=True))
    trial.markers, dropped = validate.coordinates(trial.markers)
    if dropped:
        trial.warnings.append(f"{dropped} marker samples beyond {validate.MAX_COORDINATE_M:g} m "
                              "from the origin read as missing (corrupt values)")
    if trial.analog is not None and np.size(trial.analog):
        bad = ~np.isfinite(trial.analog)
        if bad.any():
            trial.analog = np.where(bad, np.nan, trial.analog)
            cols = [trial.analog_labels[i] for i in np.flatnonzero(bad.any(axis=0))]
            trial.warnings.append(f"{int(bad.sum())} analog samples are not finite (channels "
                                  f"{', '.join(cols[:6])}): read as missing; no force-plate "
                                  "reference where they fall")
        trial.analog_rate = validate.number(trial.analog_rate, src, "analog rate", "rate_hz")
    for p in trial.force_plates:
        for name in ("force", "cop", "free_moment", "force_pt", "cop_pt", "free_moment_pt"):
            a = getattr(p, name)
            if a is not None and not np.isfinite(a).all():
                setattr(p, name, np.where(np.isfinite(a), a, np.nan))
    trial.subject = validate.subject(trial.subject, src, trial.warnings, drop_unset=True)
    return trial
