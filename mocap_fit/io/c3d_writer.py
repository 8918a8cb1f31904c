"""Writing C3D files (Intel byte order, float storage, points in mm).

Used by the simulators to produce trials that look like a lab's: markers (missing samples with
residual −1), analog channels, force plates as a type-2 FORCE_PLATFORM group, and subject
parameters in PROCESSING (Vicon names and units: mm, kg). The file is written atomically.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from mocap_fit.io.tables import atomic_write_bytes
from mocap_fit.trial import Trial


class _Params:
    def __init__(self):
        self.groups: list[tuple[str, str, list]] = []

    def group(self, name: str, desc: str = "") -> list:
        params: list = []
        self.groups.append((name, desc, params))
        return params

    @staticmethod
    def add(params: list, name: str, value, desc: str = ""):
        params.append((name, value, desc))

    def encode(self) -> bytes:
        out = bytearray()
        entries = []
        for gid, (gname, gdesc, params) in enumerate(self.groups, start=1):
            entries.append(_entry(gname, -gid, None, gdesc))
            for pname, value, pdesc in params:
                entries.append(_entry(pname, gid, value, pdesc))
        for k, e in enumerate(entries):
            name, gid, body = e
            nb = name.encode("latin-1")
            last = k == len(entries) - 1
            offset = 0 if last else 2 + len(body)
            out += struct.pack("<bb", len(nb), gid) + nb + struct.pack("<h", offset) + body
        return bytes(out)


def _entry(name: str, gid: int, value, desc: str):
    d = desc.encode("latin-1")[:255]
    if value is None:  # a group
        return name.upper(), gid, struct.pack("<B", len(d)) + d
    if isinstance(value, str):
        raw = value.encode("latin-1")
        body = struct.pack("<bB", -1, 1) + struct.pack("<B", len(raw)) + raw
    elif isinstance(value, list) and all(isinstance(v, str) for v in value):
        width = max([len(v) for v in value] + [1])
        raw = b"".join(v.encode("latin-1").ljust(width) for v in value)
        body = struct.pack("<bB", -1, 2) + struct.pack("<BB", width, len(value)) + raw
    else:
        arr = np.asarray(value)
        if arr.dtype.kind == "f":
            t, data = 4, arr.astype("<f4")
        else:
            t, data = 2, arr.astype("<i2")
        dims = arr.shape[::-1]
        raw = np.ascontiguousarray(data).tobytes()  # C order of reversed dims = Fortran of dims
        body = struct.pack("<bB", t, len(dims)) + bytes(dims) + raw
    return name.upper(), gid, body + struct.pack("<B", len(d)) + d


def write_c3d(path: str | Path, trial: Trial, plates: list[dict] | None = None,
              point_units: str | list[str] = "mm") -> None:
    """Write a trial as C3D.

    Parameters
    ----------
    trial : Trial
        Markers in metres (NaN: missing), rate, ``subject`` (SI; written to PROCESSING in
        Vicon's units), analog channels (``analog``, ``analog_labels``, ``analog_units``,
        ``analog_rate``; an integer multiple of the point rate) and ``events`` (the C3D
        ``EVENT`` group, as Vicon Nexus writes it, so that Nexus, Mokka and ezc3d show them).
    plates : list of dicts with ``corners`` (4, 3) m, ``origin`` (3,) m and ``channels`` (six
        1-based analog channel numbers Fx, Fy, Fz, Mx, My, Mz), written as type-2 plates.
    point_units : POINT:UNITS as written (any spelling :func:`length_unit_scale` reads, or a
        list of one string); the points are stored in that unit.
    """
    from mocap_fit.io.c3d_reader import length_unit_scale

    unit_scale = length_unit_scale(point_units)
    if unit_scale is None:
        raise ValueError(f"unknown point unit {point_units!r}")
    path = Path(path)
    n_frames, n_points = trial.markers.shape[:2]
    n_an = trial.analog.shape[1] if trial.analog.size else 0
    ratio = int(round(trial.analog_rate / trial.rate)) if n_an else 0
    p = _Params()
    point = p.group("POINT", "3-D point parameters")
    p.add(point, "USED", np.int16(n_points))
    p.add(point, "SCALE", np.float32(-0.1))
    p.add(point, "RATE", np.float32(trial.rate))
    p.add(point, "FRAMES", np.int16(min(n_frames, 32767)))
    p.add(point, "DATA_START", np.int16(0))  # set below, once the parameter size is known
    p.add(point, "UNITS", point_units)
    p.add(point, "LABELS", list(trial.labels) or [""])
    p.add(point, "DESCRIPTIONS", [""] * max(n_points, 1))
    p.add(point, "X_SCREEN", "+X")
    p.add(point, "Y_SCREEN", "+Z")
    analog = p.group("ANALOG", "Analog data parameters")
    p.add(analog, "USED", np.int16(n_an))
    p.add(analog, "RATE", np.float32(trial.analog_rate if n_an else trial.rate))
    p.add(analog, "GEN_SCALE", np.float32(1.0))
    if n_an:
        p.add(analog, "LABELS", list(trial.analog_labels))
        p.add(analog, "UNITS", list(trial.analog_units))
        p.add(analog, "SCALE", np.ones(n_an, dtype=np.float32))
        p.add(analog, "OFFSET", np.zeros(n_an, dtype=np.int16))
    fp = p.group("FORCE_PLATFORM", "Force platform parameters")
    plates = plates or []
    p.add(fp, "USED", np.int16(len(plates)))
    if plates:
        p.add(fp, "TYPE", np.full(len(plates), 2, dtype=np.int16))
        p.add(fp, "ZERO", np.array([1, 0], dtype=np.int16))
        p.add(fp, "CORNERS", np.stack([np.asarray(pl["corners"]) * 1000.0 for pl in plates])
              .astype(np.float32))
        p.add(fp, "ORIGIN", np.stack([np.asarray(pl["origin"]) * 1000.0 for pl in plates])
              .astype(np.float32))
        p.add(fp, "CHANNEL", np.stack([np.asarray(pl["channels"]) for pl in plates])
              .astype(np.int16))
    proc = p.group("PROCESSING", "Subject parameters")
    for key, val in trial.subject.items():
        p.add(proc, key.upper(), np.float32(val if key == "Bodymass" else val * 1000.0))
    if trial.events:
        # EVENT as Vicon Nexus writes it: TIMES (minutes, seconds) from the capture's start,
        # whose frame 1 is at 0 s (trial time + (first_frame - 1) / rate), CONTEXTS the side
        evs = sorted(trial.events, key=lambda e: e.time)
        start = (trial.first_frame - 1) / trial.rate
        secs = np.array([e.time + start for e in evs])
        ev = p.group("EVENT", "Events")
        p.add(ev, "USED", np.int16(len(evs)))
        p.add(ev, "CONTEXTS", [{"left": "Left", "right": "Right"}.get(e.side, "General")
                               for e in evs])
        p.add(ev, "LABELS", [e.kind for e in evs])
        p.add(ev, "DESCRIPTIONS", [f"detected from the {e.source}" if e.source != "file"
                                   else "" for e in evs])
        p.add(ev, "SUBJECTS", [""] * len(evs))
        p.add(ev, "TIMES", np.stack([np.floor(secs / 60.0), secs % 60.0], axis=1)
              .astype(np.float32))
        p.add(ev, "ICON_IDS", np.zeros(len(evs), dtype=np.int16))
        p.add(ev, "GENERIC_FLAGS", np.zeros(len(evs), dtype=np.int16))
    trial_g = p.group("TRIAL", "Trial parameters")
    p.add(trial_g, "ACTUAL_START_FIELD", np.array([1, 0], dtype=np.int16))
    end = n_frames
    p.add(trial_g, "ACTUAL_END_FIELD",
          np.array([end & 0xFFFF, end >> 16], dtype=np.uint16).view(np.int16))

    nblocks = (4 + len(p.encode()) + 511) // 512
    data_start = 2 + nblocks  # header in block 1, parameters from block 2
    point[[n for n, _, _ in point].index("DATA_START")] = ("DATA_START", np.int16(data_start), "")
    params = bytearray(struct.pack("<BBBB", 1, 0x50, nblocks, 84) + p.encode())
    params += b"\0" * (nblocks * 512 - len(params))

    header = bytearray(512)
    struct.pack_into("<BB", header, 0, 2, 0x50)
    struct.pack_into("<hhHHhf", header, 2, n_points, n_an * ratio, 1, min(n_frames, 65535), 10,
                     -0.1)
    struct.pack_into("<hhf", header, 16, data_start, ratio, trial.rate)

    xyz = trial.markers / unit_scale
    missing = ~np.isfinite(xyz).all(axis=-1)
    pts = np.zeros((n_frames, n_points, 4), dtype="<f4")
    pts[..., :3] = np.where(missing[..., None], 0.0, xyz)
    pts[..., 3] = np.where(missing, -1.0, 0.0)
    frames = [pts.reshape(n_frames, -1)]
    if n_an:
        an = trial.analog[: n_frames * ratio].astype("<f4").reshape(n_frames, ratio * n_an)
        frames.append(an)
    data = np.concatenate(frames, axis=1).astype("<f4").tobytes()

    body = bytes(header) + bytes(params) + data
    atomic_write_bytes(path, body + b"\0" * ((-len(body)) % 512))
