"""C3D files into :class:`~mocap_fit.trial.Trial`.

The `c3d` package reads the file; where it fails on a valid file (see the README's notes on
dependencies), mocap-fit's own parser (:mod:`mocap_fit.io.c3d_raw`) reads it instead. Both feed
the same interpretation below: POINT:UNITS to metres, residual < 0 to NaN (the stale x, y, z of a
missing point are never used), analog scale and offset, force plates, PROCESSING subject
parameters, and the vertical axis.
"""

from __future__ import annotations

import warnings as _warnings
from pathlib import Path

import numpy as np

from mocap_fit.errors import InputError
from mocap_fit.io.c3d_raw import RawC3D, read_raw, read_with_c3d_package
from mocap_fit.io.forceplates import compute_plate, moment_unit_scale
from mocap_fit.io.vertical import to_z_up
from mocap_fit.trial import Event, Trial

LENGTH_UNITS = {"mm": 1e-3, "millimeters": 1e-3, "millimetres": 1e-3, "cm": 1e-2, "m": 1.0,
                "meters": 1.0, "metres": 1.0}
_LONG_UNITS = {"millimeters": 1e-3, "millimetres": 1e-3, "centimeters": 1e-2, "centimetres": 1e-2,
               "meters": 1.0, "metres": 1.0}


def length_unit_scale(value) -> float | None:
    """Metres per unit of a POINT:UNITS value as files store it, or None if unknown.

    Accepts any case, surrounding blanks and NULs, a one-element array (``['mm']``), the short
    forms mm, cm, m, and the long forms (millimeters, millimetres, centimeters, meters, metres)
    and their truncations to a parameter's dimension (``mete``, ``milli``, ``centim``); a bare
    ``m`` is metres."""
    if value is not None and not isinstance(value, str):
        items = [str(v) for v in np.ravel(np.asarray(value, dtype=object))]
        items = [v for v in items if v.strip(" \x00")]
        if len(items) != 1:
            return None
        value = items[0]
    u = (value or "").strip(" \x00").lower().rstrip(".")
    if not u:
        return None
    if u in LENGTH_UNITS:
        return LENGTH_UNITS[u]
    hits = {scale for name, scale in _LONG_UNITS.items() if len(u) >= 2 and name.startswith(u)}
    return hits.pop() if len(hits) == 1 else None
MODEL_OUTPUT_GROUPS = ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS", "REACTIONS")


def zero_warning(n_samples: int, n_markers: int) -> str:
    return (f"{n_samples} marker samples of {n_markers} markers stored as exactly (0, 0, 0) "
            "read as missing (how several systems write a gap)")


def read_raw_c3d(path: Path) -> RawC3D:
    """Read through the `c3d` package, falling back to our parser where it fails."""
    data = Path(path).read_bytes()
    # Our parser validates the header and parameter section first: it gives the clear error for a
    # broken file, and it is the fallback reader for a valid file the c3d package rejects.
    raw = read_raw(path, data)
    try:
        pkg = read_with_c3d_package(path)
    except Exception as exc:  # the package's own failures on real files: use our parser
        raw.notes.append(f"read with mocap-fit's C3D parser (c3d package: "
                         f"{type(exc).__name__}: {str(exc)[:80]})")
        return raw
    if pkg.points.shape != raw.points.shape or pkg.analog.shape != raw.analog.shape:
        raw.notes.append("read with mocap-fit's C3D parser (the c3d package read "
                         f"{pkg.points.shape[:2]} points, POINT:USED says {raw.points.shape[:2]})")
        return raw
    pkg.notes = raw.notes
    pkg.params = raw.params  # ours (validated; the first of repeated parameters)
    pkg.processor = raw.processor
    return pkg


def _strings(value) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value] if value else []
    return [str(v) for v in value]


def _labels(raw: RawC3D, n: int) -> list[str]:
    labels: list[str] = []
    for key in ["LABELS"] + [f"LABELS{i}" for i in range(2, 100)]:
        v = raw.get(f"POINT:{key}")
        if v is None:
            if key != "LABELS":
                break
            continue
        labels += _strings(v)
    labels = labels[:n]
    labels += [f"P{i + 1}" for i in range(len(labels), n)]
    return [lab.strip() or f"P{i + 1}" for i, lab in enumerate(labels)]


def make_unique(labels: list[str]) -> tuple[list[str], list[str]]:
    """Rename repeated labels ``X`` to ``X_2``, ``X_3``, ...; returns (labels, warnings)."""
    seen: dict[str, int] = {}
    out, renamed = [], []
    taken = set(labels)
    for lab in labels:
        if lab in seen:
            k = seen[lab] + 1
            while f"{lab}_{k}" in taken:
                k += 1
            seen[lab] = k
            new = f"{lab}_{k}"
            taken.add(new)
            renamed.append(f"{lab} -> {new}")
            out.append(new)
        else:
            seen[lab] = 1
            out.append(lab)
    warns = [f"duplicate marker labels made unique: {', '.join(renamed)}"] if renamed else []
    return out, warns


_SIDED = ("LegLength", "KneeWidth", "AnkleWidth", "ElbowWidth", "WristWidth", "ShoulderOffset",
          "HandThickness", "AsisTrocanterDistance")
#: PROCESSING parameter (upper case, as Vicon writes it) -> our name; lengths are in mm there.
SUBJECT_PARAMETERS = {"BODYMASS": "Bodymass", "HEIGHT": "Height",
                      "MARKERDIAMETER": "MarkerDiameter", "INTERASISDISTANCE": "InterAsisDistance",
                      "PELVISLENGTH": "PelvisLength"}
for _name in _SIDED:
    for _short, _long in (("L", "Left"), ("R", "Right")):
        SUBJECT_PARAMETERS[(_short + _name).upper()] = _long + _name
        SUBJECT_PARAMETERS[(_long + _name).upper()] = _long + _name


def _subject(raw: RawC3D) -> dict:
    """Anthropometric PROCESSING parameters (Vicon names) in SI units: kg and m."""
    subject: dict = {}
    for name, value in raw.params.get("PROCESSING", {}).items():
        key = SUBJECT_PARAMETERS.get(name.upper())
        if key is None or isinstance(value, str | list):
            continue
        arr = np.asarray(value, dtype=float).ravel()
        if arr.size != 1 or not np.isfinite(arr[0]):
            continue
        v = float(arr[0])
        subject.setdefault(key, v if key == "Bodymass" else v * 1e-3)
    return subject


def _num(raw: RawC3D, key: str, default: float) -> float:
    """A numeric scalar parameter, or ``default`` when absent, empty or not numeric."""
    v = raw.get(key)
    if v is None or isinstance(v, str | list):
        return default
    arr = np.asarray(v, dtype=float).ravel()
    return float(arr[0]) if arr.size and np.isfinite(arr[0]) else default


def load_c3d(path: str | Path, vertical: str = "auto") -> Trial:
    """Load a C3D file as a :class:`Trial` (SI units, Z-up lab); see :func:`_load_c3d`.

    A corrupt file whose values make no sense (negative sizes, parameters of the wrong shape)
    raises :class:`InputError`, never another exception.
    """
    try:
        return _load_c3d(path, vertical)
    except InputError:
        raise
    except (ValueError, IndexError, KeyError, TypeError, OverflowError, MemoryError,
            ZeroDivisionError) as exc:
        raise InputError(path, f"corrupt C3D file ({type(exc).__name__}: {exc})") from exc


def _load_c3d(path: str | Path, vertical: str = "auto") -> Trial:
    """Load a C3D file as a :class:`Trial` (SI units, Z-up lab).

    Parameters
    ----------
    path : path of the C3D file.
    vertical : "auto", "z" or "y"
        The file's vertical axis; "auto" reads POINT:Y_SCREEN, else looks at the markers.
    """
    path = Path(path)
    raw = read_raw_c3d(path)
    warns = list(raw.notes)
    n_frames, n_points = raw.points.shape[:2]
    if n_frames == 0:
        raise InputError(path, "the C3D file holds zero frames")
    if not (raw.point_rate > 0 and np.isfinite(raw.point_rate)):
        raise InputError(path, f"invalid point rate {raw.point_rate}")
    unit = raw.get("POINT:UNITS", "")
    blank = not [v for v in _strings(unit) if v.strip(" \x00")] if unit is not None else True
    if blank:
        warns.append("POINT:UNITS is empty; millimetres assumed (the C3D default)")
        scale = 1e-3
        unit_name = "mm"
    elif (scale := length_unit_scale(unit)) is not None:
        unit_name = {1e-3: "mm", 1e-2: "cm", 1.0: "m"}[scale]
    else:
        raise InputError(path, f"unknown POINT:UNITS {unit!r} (expected mm, cm or m)")

    labels_all = _labels(raw, n_points)
    xyz = raw.points[..., :3].astype(np.float64)
    missing = (raw.points[..., 3] < 0) | ~np.isfinite(xyz).all(axis=-1)
    zeros = ~missing & (xyz == 0.0).all(axis=-1)
    missing |= zeros
    xyz = np.where(missing[..., None], np.nan, xyz)

    outputs = set()
    for grp in MODEL_OUTPUT_GROUPS:
        outputs.update(s.strip() for s in _strings(raw.get(f"POINT:{grp}")) if s.strip())
    is_marker = np.array([lab not in outputs for lab in labels_all], dtype=bool)
    model_outputs = {lab: xyz[:, i] for i, lab in enumerate(labels_all) if not is_marker[i]}
    labels = [lab for lab, m in zip(labels_all, is_marker, strict=True) if m]
    markers = xyz[:, is_marker] * scale
    n_zero = int(zeros[:, is_marker].sum())
    if n_zero:
        warns.append(zero_warning(n_zero, int(zeros[:, is_marker].any(axis=0).sum())))
    labels, dup = make_unique(labels)
    warns += dup

    # Analog channels
    n_an = raw.analog.shape[1]
    analog_rate = _num(raw, "ANALOG:RATE", 0.0) if n_an else 0.0
    analog = raw.analog.astype(np.float64)
    an_labels: list[str] = []
    an_units: list[str] = []
    if n_an:
        an_labels = (_strings(raw.get("ANALOG:LABELS")) + [f"A{i + 1}" for i in range(n_an)])
        an_labels = [a or f"A{i + 1}" for i, a in enumerate(an_labels[:n_an])]
        an_units = (_strings(raw.get("ANALOG:UNITS")) + [""] * n_an)[:n_an]
        gen = _num(raw, "ANALOG:GEN_SCALE", 1.0)
        sc = _per_channel(raw.get("ANALOG:SCALE"), n_an, 1.0)
        off = _per_channel(raw.get("ANALOG:OFFSET"), n_an, 0.0)
        if str(raw.get("ANALOG:FORMAT", "") or "").upper().startswith("UNSIGNED"):
            off = np.where(off < 0, off + 65536, off)
        if not raw.analog_scaled:
            analog = (analog - off[None, :]) * gen * sc[None, :]
        if analog_rate <= 0:
            analog_rate = raw.point_rate * (analog.shape[0] // n_frames)
    ratio = analog.shape[0] // n_frames if n_an else 0

    plates = []
    try:
        plates = _plates(raw, analog, an_units, scale, analog_rate, ratio, raw.first_frame,
                         warns)
    except InputError:
        raise
    except Exception as exc:  # a malformed FORCE_PLATFORM group should not hide the markers
        warns.append(f"force plates not read: {type(exc).__name__}: {exc}")

    trial = Trial(labels=labels, rate=float(raw.point_rate), markers=markers,
                  first_frame=int(raw.first_frame), source=path, analog_labels=an_labels,
                  analog_units=an_units, analog_rate=analog_rate, analog=analog,
                  force_plates=plates, subject=_subject(raw), units_stored=unit_name,
                  model_outputs=model_outputs, warnings=warns,
                  events=_events(raw, warns))
    y_screen = str(raw.get("POINT:Y_SCREEN", "") or "").strip().upper()
    return to_z_up(trial, vertical, y_screen_hint=y_screen)


def _events(raw: RawC3D, warns: list[str]) -> list[Event]:
    """The C3D ``EVENT`` group as :class:`Event` s in trial time.

    ``EVENT:TIMES`` holds (minutes, seconds) per event from the start of the capture, whose
    frame 1 is at 0 s; the trial starts at frame ``first_frame``, so trial time is
    60 m + s - (first_frame - 1) / rate. ``CONTEXTS`` gives the side ("Left", "Right") or, in
    some files (c3d.org's Sample_Jump2), the event itself ("Take-Off", "Landing"); ``LABELS``
    the kind ("Foot Strike", "Foot Off"). An event outside the trial, or a group whose arrays
    disagree in size, gives a warning that names it; what is consistent is kept.
    """
    ev = raw.params.get("EVENT")
    if not ev:
        return []
    used = int(_num(raw, "EVENT:USED", 0))
    if used <= 0:
        return []
    times = np.asarray(ev.get("TIMES", []), dtype=float).ravel()
    contexts = [str(c).strip() for c in _strings(ev.get("CONTEXTS", []))]
    labels = [str(c).strip() for c in _strings(ev.get("LABELS", []))]
    n = min([used, times.size // 2] + [len(x) for x in (contexts, labels) if x])
    sizes = {"USED": used, "TIMES": times.size // 2, "CONTEXTS": len(contexts),
             "LABELS": len(labels)}
    if len(set(sizes.values()) - {0}) > 1 or not (sizes["CONTEXTS"] or sizes["LABELS"]):
        warns.append("EVENT group: its arrays disagree in size ("
                     + ", ".join(f"{k} {v}" for k, v in sizes.items())
                     + f"): the first {n} events are read")
    times = times[: 2 * n].reshape(n, 2) if n else np.zeros((0, 2))
    offset = (raw.first_frame - 1) / raw.point_rate
    duration = (raw.points.shape[0] - 1) / raw.point_rate
    out = []
    for k in range(n):
        ctx = contexts[k] if k < len(contexts) else ""
        lab = labels[k] if k < len(labels) else ""
        side = {"left": "left", "right": "right"}.get(ctx.lower(), "general")
        kind = _event_kind(lab) or _event_kind(ctx) or lab or ctx
        t = float(60.0 * times[k, 0] + times[k, 1] - offset)
        if not (-0.5 / raw.point_rate <= t <= duration + 0.5 / raw.point_rate):
            warns.append(f"EVENT {k + 1} ({ctx} {lab}".rstrip() + f") at {t + offset:.3f} s of "
                         f"the capture lies outside the trial ({offset:.3f}-"
                         f"{offset + duration:.3f} s): not kept")
            continue
        out.append(Event(time=min(max(t, 0.0), duration), side=side, kind=kind, source="file"))
    return sorted(out, key=lambda e: (e.time, e.side, e.kind))


def _event_kind(name: str) -> str | None:
    key = name.lower().replace("-", " ").replace("_", " ").strip()
    return {"foot strike": "Foot Strike", "foot off": "Foot Off", "take off": "Take-Off",
            "takeoff": "Take-Off", "landing": "Landing"}.get(key)


def _per_channel(value, n: int, default: float) -> np.ndarray:
    arr = np.full(n, default, dtype=np.float64)
    if value is None:
        return arr
    v = np.asarray(value, dtype=np.float64).ravel()
    arr[: min(n, v.size)] = v[:n]
    return arr


def _plates(raw: RawC3D, analog, units, length_scale, analog_rate, ratio, first_frame,
            warns: list[str]):
    fp = raw.params.get("FORCE_PLATFORM", {})
    used = int(_num(raw, "FORCE_PLATFORM:USED", 0))
    if used <= 0 or analog.shape[1] == 0:
        return []
    types = np.asarray(fp.get("TYPE"), dtype=int).ravel()
    corners = np.asarray(fp.get("CORNERS"), dtype=float).reshape(-1, 4, 3) * length_scale
    origins = np.asarray(fp.get("ORIGIN"), dtype=float).reshape(-1, 3)
    chan = np.asarray(fp.get("CHANNEL"), dtype=int)
    chan = chan.reshape(used, -1) if chan.ndim < 2 else chan
    cal = fp.get("CAL_MATRIX")
    zero = fp.get("ZERO")
    # FORCE_PLATFORM:ZERO (c3d.org): the range of 3D frames (first, last) whose mean of each
    # plate channel is the baseline to subtract; (0, 0) means no correction and (0, 10) reads
    # as (1, 10). Applied only where the plate is unloaded in that range (checked below).
    zero_rng = None
    if zero is not None and np.asarray(zero).size >= 2:
        z0, z1 = (int(v) for v in np.asarray(zero).ravel()[:2])
        z0 = max(z0, 1)
        if z1 >= z0:
            zero_rng = (z0 - first_frame, z1 - first_frame + 1)
    plates = []
    for k in range(used):
        ptype = int(types[k])
        nch = 6 if ptype in (1, 2, 4) else 8
        idx = chan[k][:nch] - 1
        if ptype not in (1, 2, 3, 4) or (idx < 0).any() or (idx >= analog.shape[1]).any():
            continue
        ch = analog[:, idx]
        ms = np.ones(nch)
        if ptype in (2, 4):
            ms[3:6] = [moment_unit_scale(units[i], length_scale) for i in idx[3:6]]
        elif ptype == 1:
            ms[3:5] = length_scale
            ms[5] = moment_unit_scale(units[idx[5]], length_scale)
        origin = origins[k] * length_scale
        if ptype == 4:
            # CAL_MATRIX(6, 6, plates), first index fastest: [plate, col, row] here. Without it
            # the channels are not forces: a type-4 plate cannot be read
            size = 0 if cal is None else np.asarray(cal).size
            if size < 36 * (k + 1):
                raise InputError(raw.path, f"FORCE_PLATFORM:CAL_MATRIX: plate {k + 1} is type 4 "
                                           f"(calibrated by a 6 x 6 matrix) but CAL_MATRIX holds "
                                           f"{size} values, not the {36 * (k + 1)} needed")
            c = np.asarray(cal, dtype=float).ravel()[36 * k:36 * (k + 1)].reshape(6, 6)
            ch = ch @ c  # (ch @ C.T) with C[row, col] = c[col, row]
        with _warnings.catch_warnings():
            _warnings.simplefilter("ignore")
            plate = compute_plate(k + 1, ptype, corners[k], origin, ch, ms, analog_rate, ratio)
            window = _zero_window(zero_rng, plate.force_pt.shape[0])
            if window is not None:
                fz = plate.force_pt[window[0]:window[1], 2]
                if abs(float(fz.mean())) > ZERO_LOADED_N or float(fz.std()) > ZERO_NOISE_N:
                    warns.append(f"FORCE_PLATFORM:ZERO frames {zero[0]}-{zero[1]}: plate {k + 1}"
                                 f" is loaded there (Fz {fz.mean():.0f} ± {fz.std():.0f} N): "
                                 f"no baseline subtracted")
                else:
                    plate = compute_plate(k + 1, ptype, corners[k], origin, ch, ms,
                                          analog_rate, ratio, window)
            plates.append(plate)
    return plates


# a ZERO range is taken as unloaded when the plate's vertical force there stays within these
ZERO_LOADED_N = 50.0  # |mean|, N (offsets of unloaded plates seen: up to 25 N)
ZERO_NOISE_N = 10.0  # standard deviation, N


def _zero_window(zero_rng: tuple[int, int] | None, n_frames: int) -> tuple[int, int] | None:
    """The ZERO range as 0-based point frames [a, b) inside the trial, or None."""
    if zero_rng is None:
        return None
    a, b = max(zero_rng[0], 0), min(zero_rng[1], n_frames)
    return (a, b) if b > a else None
