"""Low-level C3D access: header, parameters and data section as numpy arrays.

Two back ends fill the same :class:`RawC3D`:

- :func:`read_with_c3d_package` goes through the `c3d` package (the primary path);
- :func:`read_raw` is our own vectorised parser of the C3D format (the fallback for real files the
  `c3d` package 0.6 rejects: repeated parameters, a header point count that disagrees with
  POINT:USED, parameters stored with an unexpected type, files without points).

Conventions: C3D parameter arrays are stored first-index-fastest (Fortran order); here they are
returned as numpy arrays with the C3D dimensions reversed into C order, e.g. FORCE_PLATFORM:CORNERS
(3, 4, plates) becomes shape (plates, 4, 3). Strings are returned as lists of str, space-stripped.
Point values are in the file's units with the POINT:SCALE applied; the 4th column is the residual
(negative: missing sample, whatever the x, y, z hold). Analog values are raw (no scale or offset)
from our parser; the `c3d` package applies ANALOG:SCALE, OFFSET and GEN_SCALE itself (whatever
``analog_transform`` says), which ``RawC3D.analog_scaled`` records.
"""

from __future__ import annotations

import warnings as _warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mocap_fit.errors import InputError

INTEL, DEC, MIPS = 84, 85, 86
PROCESSOR_NAMES = {INTEL: "Intel", DEC: "DEC", MIPS: "MIPS"}


@dataclass
class RawC3D:
    """What a C3D file holds, before any interpretation (units, missing samples, plates)."""

    path: Path
    processor: int
    params: dict[str, dict[str, object]]
    point_rate: float
    first_frame: int
    points: np.ndarray  # (frames, points, 4): x, y, z (scaled, file units), residual
    analog: np.ndarray  # (samples, channels), raw values
    integer_storage: bool
    reader: str
    notes: list[str] = field(default_factory=list)
    analog_scaled: bool = False  # True when scale and offset are already applied

    def get(self, key: str, default=None):
        """Parameter ``GROUP:NAME`` (case-insensitive) or ``default``."""
        group, _, name = key.upper().partition(":")
        return self.params.get(group, {}).get(name, default)


# ---------------------------------------------------------------------------------------------
# Our own parser


def _dec_to_float(b: np.ndarray) -> np.ndarray:
    """DEC (VAX F) single floats, given as a (n, 4) uint8 array, to float32.

    A VAX F float read with its two 16-bit words swapped has the IEEE bit pattern of 4x its value.
    """
    swapped = b[:, [2, 3, 0, 1]].copy().view("<f4").ravel()
    return (swapped / 4.0).astype(np.float32)


def _i8(b: int) -> int:
    """An unsigned byte read as a signed 8-bit integer."""
    return b - 256 if b > 127 else b


class _Decoder:
    def __init__(self, processor: int):
        self.processor = processor
        self.i16 = np.dtype(">i2" if processor == MIPS else "<i2")
        self.u16 = np.dtype(">u2" if processor == MIPS else "<u2")

    def floats(self, buf: bytes | np.ndarray) -> np.ndarray:
        arr = np.frombuffer(buf, dtype=np.uint8)
        if self.processor == DEC:
            return _dec_to_float(arr.reshape(-1, 4))
        return arr.view(">f4" if self.processor == MIPS else "<f4").astype(np.float32)

    def int16(self, buf) -> np.ndarray:
        return np.frombuffer(buf, dtype=self.i16)


def _parse_parameters(data: bytes, start: int, dec: _Decoder, path: Path, notes: list[str]):
    groups: dict[int, str] = {}
    pending: list[tuple[int, str, object]] = []
    p = start + 4
    n = len(data)
    section_end = min(start + max(data[start + 2], 1) * 512, n)
    for _ in range(100000):
        if p + 2 > n:
            break
        nlen = _i8(data[p])
        gid = _i8(data[p + 1])
        if nlen == 0 or gid == 0:
            break
        alen = abs(nlen)
        if p + 2 + alen + 2 > n:
            raise InputError(path, "C3D parameter section is truncated")
        name = data[p + 2 : p + 2 + alen].decode("latin-1").strip("\x00 ").upper()
        q = p + 2 + alen
        off = int(dec.int16(data[q : q + 2])[0])
        nxt = q + off if off != 0 else None
        if off < 0:
            raise InputError(path, f"C3D parameter section is corrupt (bad offset after {name!r})")
        q += 2
        if gid < 0:
            if q + 1 > n:
                raise InputError(path, "C3D parameter section is truncated")
            end = q + 1 + data[q]
            groups[-gid] = name
        else:
            if q + 2 > n:
                raise InputError(path, "C3D parameter section is truncated")
            ptype = _i8(data[q])
            ndim = int(data[q + 1])
            q += 2
            if ptype not in (-1, 1, 2, 4) or q + ndim > n:
                raise InputError(path, f"C3D parameter {name!r} is corrupt (type {ptype})")
            dims = [int(d) for d in data[q : q + ndim]]
            q += ndim
            count = int(np.prod(dims)) if dims else 1
            size = abs(ptype) * count
            if q + size + 1 > n:
                raise InputError(path, f"C3D parameter {name!r} runs past the end of the file")
            raw = data[q : q + size]
            end = q + size + 1 + data[q + size]
            pending.append((gid, name, _decode_value(raw, ptype, dims, dec)))
        if nxt is not None and nxt < end:
            raise InputError(path, f"C3D parameter section is corrupt: the offset after {name!r} "
                                   "points inside its own content")
        if nxt is not None and nxt > section_end:
            # Some writers leave garbage in the last parameter's offset: go on from its end.
            nxt = end
        if nxt is None:
            break
        p = nxt
    params: dict[str, dict[str, object]] = {g: {} for g in groups.values()}
    repeated = []
    for gid, name, value in pending:
        group = groups.get(gid)
        if group is None:
            continue
        if name in params[group]:
            repeated.append(f"{group}:{name}")
            continue
        params[group][name] = value
    if repeated:
        shown = ", ".join(repeated[:3]) + (f" and {len(repeated) - 3} more" if len(repeated) > 3
                                           else "")
        notes.append(f"{len(repeated)} repeated parameters ({shown}); the first values are used")
    return params


def _decode_value(raw: bytes, ptype: int, dims: list[int], dec: _Decoder):
    if ptype == -1:
        text = raw.decode("latin-1")
        if len(dims) <= 1:
            return text.strip("\x00 ")
        width = dims[0]
        if width == 0:
            return [""] * int(np.prod(dims[1:]))
        items = [text[i : i + width].strip("\x00 ") for i in range(0, len(text), width)]
        return items
    if ptype == 1:
        arr = np.frombuffer(raw, dtype=np.int8)
    elif ptype == 2:
        arr = dec.int16(raw)
    else:
        arr = dec.floats(raw)
    if not dims:
        return arr[0] if arr.size else arr
    return arr.reshape(dims[::-1]).copy()


def _scalar(value, default):
    if value is None:
        return default
    arr = np.asarray(value).ravel()
    if arr.size == 0:
        return default
    return arr[0].item() if hasattr(arr[0], "item") else arr[0]


def read_raw(path: Path, data: bytes | None = None) -> RawC3D:
    """Parse a C3D file with mocap-fit's own reader (all processor types, int or float)."""
    path = Path(path)
    if data is None:
        data = path.read_bytes()
    if len(data) < 512:
        raise InputError(path, f"not a C3D file (only {len(data)} bytes; a C3D header is 512)")
    if data[1] != 0x50:
        raise InputError(path, "not a C3D file (byte 2 of the header is not 0x50)")
    pblock = data[0]
    pstart = (pblock - 1) * 512
    if pblock < 1 or pstart + 4 > len(data):
        raise InputError(path, "C3D header points to a parameter section outside the file")
    processor = data[pstart + 3]
    if processor not in PROCESSOR_NAMES:
        raise InputError(path, f"C3D parameter section has an unknown processor type {processor}")
    dec = _Decoder(processor)
    notes: list[str] = []
    hdr16 = dec.int16(data[:512]).astype(np.int64)
    hdr_u16 = np.frombuffer(data[:512], dtype=dec.u16).astype(np.int64)
    params = _parse_parameters(data, pstart, dec, path, notes)

    def get(key, default=None):
        g, _, k = key.partition(":")
        return params.get(g, {}).get(k, default)

    n_points = int(_scalar(get("POINT:USED"), hdr16[1]))
    if n_points < 0:
        n_points = int(np.uint16(n_points))
    if n_points != int(hdr16[1]):
        notes.append(f"header point count {hdr16[1]} differs from POINT:USED {n_points}; "
                     "POINT:USED is used")
    scale = float(_scalar(get("POINT:SCALE"), dec.floats(data[12:16])[0]))
    rate = float(_scalar(get("POINT:RATE"), dec.floats(data[20:24])[0]))
    first = int(hdr_u16[3])
    last = int(hdr_u16[4])
    n_frames = last - first + 1
    actual = get("TRIAL:ACTUAL_END_FIELD")
    if actual is not None and np.asarray(actual).size >= 2:
        a = np.asarray(actual).astype(np.int64) & 0xFFFF
        end = int(a.ravel()[0] + (a.ravel()[1] << 16))
        start = get("TRIAL:ACTUAL_START_FIELD")
        if start is not None and np.asarray(start).size >= 2:
            s = np.asarray(start).astype(np.int64) & 0xFFFF
            first = int(s.ravel()[0] + (s.ravel()[1] << 16))
        if end - first + 1 > n_frames:
            n_frames = end - first + 1
    pf = get("POINT:FRAMES")
    if pf is not None and n_frames <= 0:
        n_frames = int(_scalar(pf, 0)) & 0xFFFF
    n_frames = max(n_frames, 0)

    n_analog = int(_scalar(get("ANALOG:USED"), 0))
    analog_rate = float(_scalar(get("ANALOG:RATE"), 0.0))
    per_frame_hdr = int(hdr16[2])
    if n_analog > 0 and analog_rate > 0 and rate > 0:
        ratio = int(round(analog_rate / rate))
    elif n_analog > 0:
        ratio = max(per_frame_hdr // n_analog, 1)
    else:
        ratio = 0
    n_analog_frame = n_analog * ratio

    integer = scale >= 0
    word = 2 if integer else 4
    frame_words = 4 * n_points + n_analog_frame
    dstart_block = int(_scalar(get("POINT:DATA_START"), hdr16[8])) & 0xFFFF
    if dstart_block < 1:
        dstart_block = int(hdr_u16[8])
    dstart = (dstart_block - 1) * 512
    need = n_frames * frame_words * word
    if n_frames and frame_words and dstart + need > len(data):
        have = max(len(data) - dstart, 0) // max(frame_words * word, 1)
        if n_points != int(hdr16[1]) and have > 0:
            # An inconsistent header (as in some Kyowa Dengyo files): keep the whole frames that
            # the data section holds at POINT:USED points per frame, as ezc3d does.
            notes.append(f"{n_frames} frames declared but the data section holds {have} at "
                         f"{n_points} points per frame; {have} frames read")
            n_frames = have
            need = n_frames * frame_words * word
        else:
            raise InputError(path, f"C3D data section is truncated: {n_frames} frames declared, "
                                   f"the file holds {have}")
    block = data[dstart : dstart + need]
    if integer:
        words = dec.int16(block).astype(np.float64)
    else:
        words = dec.floats(block).astype(np.float64)
    words = words.reshape(n_frames, frame_words) if n_frames else np.zeros((0, frame_words))
    pts = words[:, : 4 * n_points].reshape(n_frames, n_points, 4).copy()
    if integer:
        resid = pts[..., 3]
        pts[..., :3] *= scale
        valid = resid >= 0
        pts[..., 3] = np.where(valid, (resid.astype(np.int64) & 0xFF) * abs(scale), -1.0)
    else:
        resid = pts[..., 3]
        valid = resid >= 0
        word = np.nan_to_num(np.abs(resid), nan=0.0, posinf=0.0).clip(0, 2**31)
        pts[..., 3] = np.where(valid, (word.astype(np.int64) & 0xFF) * abs(scale), -1.0)
    analog = words[:, 4 * n_points :]
    if n_analog:
        analog = analog.reshape(n_frames * ratio, n_analog)
        fmt = get("ANALOG:FORMAT")
        if integer and isinstance(fmt, str) and fmt.upper().startswith("UNSIGNED"):
            analog = np.where(analog < 0, analog + 65536, analog)
    else:
        analog = np.zeros((n_frames * ratio, 0))
    return RawC3D(path=path, processor=processor, params=params, point_rate=rate,
                  first_frame=first, points=pts, analog=analog, integer_storage=integer,
                  reader="mocap-fit", notes=notes)


# ---------------------------------------------------------------------------------------------
# The c3d package


def read_with_c3d_package(path: Path) -> RawC3D:
    """Read a C3D file's data section through the `c3d` package.

    Raises whatever the package raises. The parameters are left empty: mocap-fit takes them from
    its own parser, which has already validated the parameter section (see
    :func:`mocap_fit.io.c3d_reader.read_raw_c3d`).
    """
    import c3d

    with open(path, "rb") as fh, _warnings.catch_warnings():
        _warnings.simplefilter("ignore")
        reader = c3d.Reader(fh)
        n_points = int(reader.point_used)
        n_analog = int(reader.analog_used)
        frames_pts, frames_an = [], []
        for _, pts, an in reader.read_frames(copy=True, analog_transform=True, check_nan=False):
            frames_pts.append(np.asarray(pts[:, :4], dtype=np.float64))
            frames_an.append(np.asarray(an, dtype=np.float64))
        if frames_pts:
            points = np.stack(frames_pts)
            analog = (np.concatenate([a.T for a in frames_an]) if n_analog
                      else np.zeros((len(frames_pts) * 0, 0)))
        else:
            points = np.zeros((0, n_points, 4))
            analog = np.zeros((0, n_analog))
        if not n_analog:
            analog = np.zeros((0, 0))
        scale = float(reader.point_scale)
        return RawC3D(path=Path(path), processor=0, params={},
                      point_rate=float(reader.point_rate), first_frame=int(reader.first_frame),
                      points=points, analog=analog, integer_storage=scale >= 0,
                      reader="c3d", analog_scaled=True)
