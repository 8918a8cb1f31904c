"""Marker tables: mocap-fit's wide CSV, Vicon Nexus "Trajectories" CSV and OpenSim TRC.

Wide CSV (mocap-fit's own, also what ``markers_fit.csv`` is)::

    # units: m            <- optional comment lines; units m (default), cm or mm
    # rate_hz: 100        <- optional; otherwise from the time column
    frame,time,LASI_x,LASI_y,LASI_z,RASI_x,...
    1,0.00,0.123,...

Missing samples are empty fields (or NaN). TRC is OpenSim's tab-separated marker file, written in
mm by default; its vertical axis is read from the ``vertical`` option (auto-detected otherwise) and
written Z-up unless ``up="y"`` is asked for (OpenSim's own models are Y-up).
"""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path

import numpy as np

from mocap_fit.errors import InputError
from mocap_fit.io.c3d_reader import LENGTH_UNITS, length_unit_scale, make_unique, zero_warning
from mocap_fit.io.vertical import Y_UP_TO_Z_UP, to_z_up
from mocap_fit.trial import Trial
from mocap_fit.validate import number


def _unit_scale(path, unit: str) -> float:
    scale = length_unit_scale(unit)
    if scale is None:
        raise InputError(path, f"unknown length unit {unit!r} (expected mm, cm or m)")
    return scale


def _float_table(path, rows: list[list[str]], ncol: int) -> np.ndarray:
    out = np.full((len(rows), ncol), np.nan)
    for i, row in enumerate(rows):
        for j, cell in enumerate(row[:ncol]):
            c = cell.strip()
            if c and c.lower() not in ("nan", "na"):
                try:
                    out[i, j] = float(c)
                except ValueError:
                    raise InputError(path, f"data line {i + 1}: {c!r} is not a number") from None
    return out


def _rate_from_time(path, time: np.ndarray) -> float:
    dt = np.diff(time[np.isfinite(time)])
    if dt.size == 0 or not (np.median(dt) > 0):
        raise InputError(path, "cannot tell the sampling rate (give a '# rate_hz:' line)")
    return number(float(1.0 / np.median(dt)), path, "rate from the time column", "rate_hz")


def _first_frame(path, data: np.ndarray) -> int:
    """The first frame number (column 0 of the first data line; 1 when empty)."""
    if not len(data) or np.isnan(data[0, 0]):
        return 1
    return int(number(data[0, 0], path, "first frame number", "frame", lo_inclusive=True))


def _make_trial(path, labels, xyz_m, rate, first_frame, stored, vertical, warns) -> Trial:
    if xyz_m.shape[0] == 0:
        raise InputError(path, "the file holds zero frames")
    labels, dup = make_unique([lab.strip() for lab in labels])
    zeros = (xyz_m == 0.0).all(axis=-1)
    if zeros.any():
        xyz_m = np.where(zeros[..., None], np.nan, xyz_m)
        dup = dup + [zero_warning(int(zeros.sum()), int(zeros.any(axis=0).sum()))]
    trial = Trial(labels=labels, rate=float(rate), markers=xyz_m, first_frame=int(first_frame),
                  source=Path(path), units_stored=stored, warnings=list(warns) + dup)
    return to_z_up(trial, vertical)


def read_wide_csv(path: str | Path, text: str | None = None, vertical: str = "auto") -> Trial:
    """Read mocap-fit's wide CSV (see the module docstring)."""
    path = Path(path)
    text = path.read_text(encoding="utf-8-sig") if text is None else text
    meta: dict[str, str] = {}
    lines = text.splitlines()
    k = 0
    while k < len(lines) and (lines[k].startswith("#") or not lines[k].strip()):
        key, _, val = lines[k].lstrip("#").partition(":")
        if val:
            meta[key.strip().lower()] = val.strip()
        k += 1
    if k >= len(lines):
        raise InputError(path, "no header row (frame,time,<label>_x,...)")
    header = [h.strip() for h in lines[k].split(",")]
    if len(header) < 2 or header[0].lower() != "frame" or header[1].lower() != "time":
        raise InputError(path, "the header must start with 'frame,time'")
    cols = header[2:]
    if len(cols) % 3:
        raise InputError(path, "marker columns must come in threes (<label>_x,_y,_z)")
    labels = []
    for j in range(0, len(cols), 3):
        trio = cols[j : j + 3]
        base = trio[0][:-2]
        suffixes = [c[-2:].lower() for c in trio]
        if suffixes != ["_x", "_y", "_z"] or any(c[:-2] != base for c in trio):
            raise InputError(path, f"columns {trio} are not <label>_x,<label>_y,<label>_z")
        labels.append(base)
    rows = [ln.split(",") for ln in lines[k + 1 :] if ln.strip()]
    if not rows:
        raise InputError(path, "the file holds zero frames")
    data = _float_table(path, rows, len(header))
    unit = meta.get("units", "m")
    scale = _unit_scale(path, unit)
    xyz = data[:, 2:].reshape(len(rows), len(labels), 3) * scale
    xyz[~np.isfinite(xyz).all(axis=-1)] = np.nan
    rate = (number(meta["rate_hz"], path, "rate_hz", "rate_hz") if "rate_hz" in meta
            else _rate_from_time(path, data[:, 1]))
    first = _first_frame(path, data)
    stored = {1e-3: "mm", 1e-2: "cm", 1.0: "m"}[scale]
    return _make_trial(path, labels, xyz, rate, first, stored, vertical, [])


def read_vicon_csv(path: str | Path, text: str | None = None, vertical: str = "auto") -> Trial:
    """Read the "Trajectories" block of a Vicon Nexus CSV export (mm, ``Subject:Marker``)."""
    path = Path(path)
    text = path.read_text(encoding="utf-8-sig") if text is None else text
    lines = text.splitlines()
    try:
        k = next(i for i, ln in enumerate(lines) if ln.split(",")[0].strip() == "Trajectories")
    except StopIteration:
        raise InputError(path, "no 'Trajectories' section in this Vicon CSV") from None
    try:
        rate_cell = lines[k + 1].split(",")[0]
        names = lines[k + 2].split(",")
        units = lines[k + 4].split(",")
    except IndexError:
        raise InputError(path, "the Vicon CSV 'Trajectories' header is incomplete") from None
    rate = number(rate_cell.strip(), path, "Trajectories rate", "rate_hz")
    labels: list[str] = []
    starts: list[int] = []
    for j, nm in enumerate(names):
        if nm.strip():
            labels.append(nm.strip().split(":")[-1])
            starts.append(j)
    unit = next((u for u in units[2:] if u.strip()), "mm")
    scale = _unit_scale(path, unit)
    rows = []
    for ln in lines[k + 5 :]:
        if not ln.strip() or not ln.split(",")[0].strip():
            break
        rows.append(ln.split(","))
    width = max(starts) + 3 if starts else 2
    data = _float_table(path, rows, width)
    xyz = np.stack([data[:, s : s + 3] for s in starts], axis=1) * scale if starts else \
        np.zeros((len(rows), 0, 3))
    xyz[~np.isfinite(xyz).all(axis=-1)] = np.nan
    first = _first_frame(path, data)
    stored = {1e-3: "mm", 1e-2: "cm", 1.0: "m"}[scale]
    return _make_trial(path, labels, xyz, rate, first, stored, vertical, [])


def read_trc(path: str | Path, text: str | None = None, vertical: str = "auto") -> Trial:
    """Read an OpenSim TRC marker file."""
    path = Path(path)
    text = path.read_text(encoding="utf-8-sig") if text is None else text
    lines = text.splitlines()
    if len(lines) < 5:
        raise InputError(path, "a TRC file needs at least 5 header lines")
    keys = lines[1].split("\t")
    vals = lines[2].split("\t")
    meta = {k.strip(): v.strip() for k, v in zip(keys, vals, strict=False)}
    try:
        rate_text = meta.get("DataRate") or meta.get("CameraRate")
        n_markers = int(meta["NumMarkers"])
        if rate_text is None or not 0 <= n_markers <= 100000:
            raise ValueError
    except (TypeError, ValueError, KeyError):
        raise InputError(path, "the TRC header lacks DataRate or NumMarkers") from None
    rate = number(rate_text, path, "DataRate", "rate_hz")
    scale = _unit_scale(path, meta.get("Units", "mm"))
    names = [c.strip() for c in lines[3].split("\t")[2:]]
    labels = [n for n in names if n][:n_markers]
    if len(labels) != n_markers:
        raise InputError(path, f"the TRC header names {len(labels)} markers, NumMarkers is "
                               f"{n_markers}")
    rows = [ln.split("\t") for ln in lines[5:] if ln.strip()]
    data = _float_table(path, rows, 2 + 3 * n_markers)
    xyz = data[:, 2:].reshape(len(rows), n_markers, 3) * scale
    xyz[~np.isfinite(xyz).all(axis=-1)] = np.nan
    first = _first_frame(path, data)
    stored = {1e-3: "mm", 1e-2: "cm", 1.0: "m"}[scale]
    return _make_trial(path, labels, xyz, rate, first, stored, vertical, [])


# ---------------------------------------------------------------------------------------------
# Writers (atomic: a temporary file in the target folder, renamed into place)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: a temporary file in the same folder, renamed into
    place when complete (no partial file on failure), with the usual permissions (umask)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write text (UTF-8, LF line ends) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def arrow_array(values):
    """A pyarrow array of a numpy column, NaN as null. Numbers are wrapped from their buffers:
    ``pa.array`` would import pandas (0.15 s) to inspect a numpy array."""
    import pyarrow as pa

    v = np.asarray(values)
    types = {"f": pa.float64(), "i": pa.int64(), "u": pa.uint64(), "b": pa.bool_()}
    if v.dtype.kind in "fiu" and v.ndim == 1:
        v = np.ascontiguousarray(v, dtype={"f": np.float64, "i": np.int64,
                                           "u": np.uint64}[v.dtype.kind])
        valid = None
        n_null = 0
        if v.dtype.kind == "f":
            nan = np.isnan(v)
            n_null = int(nan.sum())
            if n_null:
                valid = pa.py_buffer(np.packbits(~nan, bitorder="little"))
        return pa.Array.from_buffers(types[v.dtype.kind], len(v), [valid, pa.py_buffer(v)],
                                     null_count=n_null)
    if v.dtype.kind == "b":
        return pa.array(v.tolist(), type=pa.bool_())
    return string_array([None if x is None else str(x) for x in v.tolist()])


def repeated_strings(names: list[str], codes: np.ndarray) -> object:
    """The pyarrow string array ``names[codes]``, built from its buffers with numpy (no Python
    loop over the rows)."""
    import pyarrow as pa

    enc = [n.encode("utf-8") for n in names]
    lens = np.array([len(e) for e in enc], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
    pool = np.frombuffer(b"".join(enc), dtype=np.uint8)
    row_len = lens[codes]
    offsets = np.zeros(len(codes) + 1, dtype=np.int32)
    np.cumsum(row_len, out=offsets[1:])
    # each row's characters: its name's start in the pool plus 0 .. len − 1
    first = np.repeat(starts[codes] - offsets[:-1], row_len)
    data = pool[first + np.arange(offsets[-1])] if offsets[-1] else np.zeros(0, np.uint8)
    return pa.Array.from_buffers(pa.string(), len(codes), [None, pa.py_buffer(offsets),
                                                            pa.py_buffer(data)])


def string_array(texts: list) -> object:
    """A pyarrow string array of ``texts`` (None as null), built from its buffers."""
    import pyarrow as pa

    enc = [b"" if t is None else t.encode("utf-8") for t in texts]
    offsets = np.zeros(len(enc) + 1, dtype=np.int32)
    np.cumsum([len(e) for e in enc], out=offsets[1:])
    null = np.array([t is None for t in texts], dtype=bool)
    valid = pa.py_buffer(np.packbits(~null, bitorder="little")) if null.any() else None
    return pa.Array.from_buffers(pa.string(), len(enc), [valid, pa.py_buffer(offsets),
                                                          pa.py_buffer(b"".join(enc))],
                                 null_count=int(null.sum()))


def delimited_text(columns: dict[str, np.ndarray], delimiter: str = ",",
                   header: bool = True) -> str:
    """Columns as delimited text, floats in their shortest exact (round-trip) form and NaN as an
    empty field, written by pyarrow's CSV writer (far faster than formatting in Python)."""
    import pyarrow as pa

    arrays = [arrow_array(v) for v in columns.values()]
    table = pa.Table.from_arrays(arrays, names=list(columns))
    return table_text(table, delimiter, header)


def table_text(table, delimiter: str = ",", header: bool = True) -> str:
    """A pyarrow table as delimited text: a plain header row, values unquoted unless a value
    needs quotes, null as an empty field."""
    return table_bytes(table, delimiter, header).decode("utf-8")


def table_bytes(table, delimiter: str = ",", header: bool = True) -> bytes:
    """:func:`table_text` as UTF-8 bytes (no decoding and encoding again on the way to a
    file)."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    buf = io.BytesIO()
    if header:
        buf.write((delimiter.join(table.column_names) + "\n").encode("utf-8"))
    start = buf.tell()
    try:
        pacsv.write_csv(table, buf, write_options=pacsv.WriteOptions(
            include_header=False, delimiter=delimiter, quoting_style="none"))
    except pa.ArrowInvalid:  # a text value holding the delimiter, a quote or a line end
        buf.seek(start)
        buf.truncate()
        pacsv.write_csv(table, buf, write_options=pacsv.WriteOptions(
            include_header=False, delimiter=delimiter, quoting_style="needed"))
    return buf.getvalue()


def _frame_columns(markers: np.ndarray, rate: float, first_frame: int, scale: float,
                   names: list[str]) -> dict[str, np.ndarray]:
    n = markers.shape[0]
    cols = {"frame": first_frame + np.arange(n, dtype=np.int64),
            "time": np.arange(n) / rate}
    flat = markers.reshape(n, -1) * scale
    cols.update({name: flat[:, k] for k, name in enumerate(names)})
    return cols


def wide_csv_text(labels: list[str], markers: np.ndarray, rate: float, first_frame: int = 1,
                  units: str = "m", header_comments: bool = False) -> str:
    """Wide CSV text for (frames, markers, 3) positions in metres."""
    scale = 1.0 / LENGTH_UNITS[units]
    head = f"# units: {units}\n# rate_hz: {rate!r}\n" if header_comments or units != "m" else ""
    names = [f"{lab}_{a}" for lab in labels for a in "xyz"]
    return head + delimited_text(_frame_columns(markers, rate, first_frame, scale, names))


def write_wide_csv(path, labels, markers, rate, first_frame=1, units="m") -> None:
    """Write the wide CSV (SI metres unless ``units`` says otherwise)."""
    atomic_write_text(path, wide_csv_text(labels, markers, rate, first_frame, units))


def trc_text(labels: list[str], markers: np.ndarray, rate: float, first_frame: int = 1,
             units: str = "mm", up: str = "z", name: str = "trial.trc") -> str:
    """OpenSim TRC text for (frames, markers, 3) positions in metres (Z-up lab)."""
    pos = markers
    if up == "y":
        pos = markers @ Y_UP_TO_Z_UP  # inverse rotation: Z-up -> Y-up
    scale = 1.0 / LENGTH_UNITS[units]
    n, m = markers.shape[:2]
    buf = io.StringIO()
    buf.write(f"PathFileType\t4\t(X/Y/Z)\t{name}\n")
    buf.write("DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
              "OrigDataStartFrame\tOrigNumFrames\n")
    buf.write(f"{rate!r}\t{rate!r}\t{n}\t{m}\t{units}\t{rate!r}\t{first_frame}\t{n}\n")
    buf.write("Frame#\tTime\t" + "\t".join(f"{lab}\t\t" for lab in labels) + "\n")
    buf.write("\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(m)) + "\n")
    buf.write("\n")
    names = [f"{c}{k}" for k in range(m) for c in "XYZ"]
    buf.write(delimited_text(_frame_columns(pos, rate, first_frame, scale, names),
                             delimiter="\t", header=False))
    return buf.getvalue()


def write_trc(path, labels, markers, rate, first_frame=1, units="mm", up="z") -> None:
    """Write an OpenSim TRC file (mm by default; ``up="y"`` rotates into OpenSim's Y-up)."""
    path = Path(path)
    atomic_write_text(path, trc_text(labels, markers, rate, first_frame, units, up, path.name))
