"""The result tables (a contract for lab scripts; SI units, lab frame, one header row).

Each table is written as CSV (the default; floats in their shortest exact form, so a value read
back is bitwise the one computed) or as Parquet (``fmt="parquet"``: ``kinematics.parquet`` and so
on, the same columns and values), both through pyarrow. :func:`mocap_fit.load_result` reads either.

- ``kinematics.csv``: frame,time,segment,qx,qy,qz,qw,x,y,z,wx,wy,wz,vx,vy,vz
- ``joints.csv``: frame,time,joint,x,y,z,gap_before_m,gap_after_m,gap_velocity_before_m_s,
  gap_velocity_after_m_s
- ``momentum.csv``: frame,time,com_x,com_y,com_z,com_ref_x,com_ref_y,com_ref_z,Lx,Ly,Lz,Lref_x,
  Lref_y,Lref_z,Hx,Hy,Hz,Href_x,Href_y,Href_z,P_before,P_after,L_before,L_after,H_before,H_after
- ``markers_fit.csv``: the readers' wide CSV of the fitted marker positions (m):
  frame,time,<label>_x,<label>_y,<label>_z,...
- ``<stem>_fit.trc``: fitted markers plus joint centres, mm, for OpenSim (Z-up, or Y-up)
- ``<stem>.osim`` and ``<stem>.mot``: the fitted body as an OpenSim 4 model and its coordinates
  over time, ``<stem>_grf.mot`` and ``<stem>_external_loads.xml`` the plate wrenches on the feet
  for OpenSim's inverse dynamics (:mod:`mocap_fit.report.opensim`)
- ``determination.csv``: frame,time,segment,determination_m2,roll_from_reference,determined
  (λ_min of the segment's block of the stage-1 normal equations, m²; see
  :mod:`mocap_fit.fit.determination`), and with ``--smooth`` orientation_sd_deg (the
  smoother's posterior SD of the orientation, marginal per segment: :mod:`mocap_fit.fit.smooth`)

- ``angles.csv``: frame,time,joint,flexion_deg,adduction_deg,internal_rotation_deg (ISB joint
  coordinate systems, Plug-in Gait signs; the shoulder's columns hold ISB's Y-X-Y angles: see
  :mod:`mocap_fit.fit.angles`)
- ``segment_angles.csv``: frame,time,segment,tilt_deg,obliquity_deg,rotation_deg (each segment
  relative to the direction of progression)
- ``joint_loads.csv``: frame,time,joint,fx,fy,fz,mx,my,mz,flexion_moment_n_m_kg,
  adduction_moment_n_m_kg,rotation_moment_n_m_kg,power_w_kg (the net force and moment of the
  proximal segment on the distal one at the joint centre, lab frame, N and N m; the moment per
  body mass in Plug-in Gait's axes and signs; the joint power per body mass: see
  :mod:`mocap_fit.kinetics`)
- ``events.csv``: time,frame,side,event,source (foot strikes and foot offs per side, a jump's
  take-off and landing; source plates, markers or file: the detected events and the file's own
  C3D ``EVENT`` group, see :mod:`mocap_fit.fit.events`)
- ``cycles.csv``: side,cycle,start_s,end_s,percent,joint,flexion_deg,adduction_deg,
  internal_rotation_deg,flexion_moment_n_m_kg,adduction_moment_n_m_kg,rotation_moment_n_m_kg,
  power_w_kg (each side's joints at 0-100 % of each complete gait cycle, 101 points; written
  where the trial has one; see :mod:`mocap_fit.fit.gait`)
- ``marker_events.csv``: frame,time,marker,kind,detail,n_frames (one row per run of frames of one
  marker from ``frame`` on: kind outlier, a sample dropped before the fit or kept (``detail``
  says which); swap, two labels
  exchanged and swapped back; gap_filled, missing in the file and given by the fitted markers of
  ``markers_fit.csv``; see :mod:`mocap_fit.fit.outliers`)
- ``residuals.csv``: frame,time,Fx_before,Fy_before,Fz_before,Mx_before,My_before,Mz_before,
  Fx_after,...,Mz_after (the residual wrench, N and N m about the whole-body CM, lab frame; empty
  where not every contact is measured)

Empty cells are NaN (a quantity that does not exist in that frame).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mocap_fit.fit.kinematics import angular_momentum, com, linear_momentum
from mocap_fit.io.tables import arrow_array, repeated_strings, trc_text

KINEMATICS_COLUMNS = ["frame", "time", "segment", "qx", "qy", "qz", "qw", "x", "y", "z", "wx",
                      "wy", "wz", "vx", "vy", "vz"]
JOINT_COLUMNS = ["frame", "time", "joint", "x", "y", "z", "gap_before_m", "gap_after_m",
                 "gap_velocity_before_m_s", "gap_velocity_after_m_s"]
MOMENTUM_COLUMNS = ["frame", "time", "com_x", "com_y", "com_z", "com_ref_x", "com_ref_y",
                    "com_ref_z", "Lx", "Ly", "Lz", "Lref_x", "Lref_y", "Lref_z", "Hx", "Hy", "Hz",
                    "Href_x", "Href_y", "Href_z", "P_before", "P_after", "L_before", "L_after",
                    "H_before", "H_after"]


Columns = dict  # column name -> (rows,) array, in the table's column order; a Names is text


class Names:
    """A text column that repeats a few names: ``names[codes]`` (written without building the
    strings in Python)."""

    def __init__(self, names: list[str], codes: np.ndarray):
        self.names, self.codes = list(names), np.asarray(codes, dtype=np.int32)


def _long(frames, time, names, name_col, arrays: dict, order: list[str]) -> Columns:
    n_f, n_s = len(frames), len(names)
    data = {"frame": np.repeat(frames, n_s), "time": np.repeat(time, n_s),
            name_col: Names(names, np.tile(np.arange(n_s), n_f))}
    for k, v in arrays.items():
        data[k] = np.asarray(v).reshape(n_f * n_s)
    return {c: data[c] for c in order}


def kinematics_frame(res) -> Columns:
    a = res.after
    cols = {}
    for i, c in enumerate("xyzw"):
        cols[f"q{c}"] = a.q[..., i]
    for i, c in enumerate("xyz"):
        cols[c] = a.r[..., i]
    for i, c in enumerate("xyz"):
        cols[f"w{c}"] = a.w[..., i]
    for i, c in enumerate("xyz"):
        cols[f"v{c}"] = a.v[..., i]
    return _long(res.frames, res.time, res.problem.names, "segment", cols, KINEMATICS_COLUMNS)


def joints_frame(res, before_res=None, after_res=None) -> Columns:
    before_res = before_res or res.residuals(res.before)
    after_res = after_res or res.residuals(res.after)
    jc = res.joint_centres(res.after)
    cols = {"x": jc[..., 0], "y": jc[..., 1], "z": jc[..., 2],
            "gap_before_m": before_res["gap"], "gap_after_m": after_res["gap"],
            "gap_velocity_before_m_s": before_res["gap_velocity"],
            "gap_velocity_after_m_s": after_res["gap_velocity"]}
    return _long(res.frames, res.time, res.problem.joint_names, "joint", cols, JOINT_COLUMNS)


def momentum_frame(res, before_res=None, after_res=None) -> Columns:
    before_res = before_res or res.residuals(res.before)
    after_res = after_res or res.residuals(res.after)
    prob, a = res.problem, res.after
    c = com(prob, a.r)
    lin = linear_momentum(prob, a.v)
    ang = angular_momentum(prob, a.R, a.r, a.w, a.v)
    data = {"frame": res.frames, "time": res.time}
    for i, ax in enumerate("xyz"):
        data[f"com_{ax}"] = c[:, i]
    for i, ax in enumerate("xyz"):
        data[f"com_ref_{ax}"] = res.ref_com[:, i]
    for i, ax in enumerate("xyz"):
        data[f"L{ax}"] = lin[:, i]
    for i, ax in enumerate("xyz"):
        data[f"Lref_{ax}"] = np.where(res.ref_valid, res.ref_L[:, i], np.nan)
    for i, ax in enumerate("xyz"):
        data[f"H{ax}"] = ang[:, i]
    for i, ax in enumerate("xyz"):
        data[f"Href_{ax}"] = np.where(res.mom_valid, res.ref_H[:, i], np.nan)
    for key in ("P", "L", "H"):
        data[f"{key}_before"] = before_res[key]
        data[f"{key}_after"] = after_res[key]
    return {c: data[c] for c in MOMENTUM_COLUMNS}


DETERMINATION_COLUMNS = ["frame", "time", "segment", "determination_m2", "roll_from_reference",
                         "determined"]


def determination_frame(res) -> Columns:
    cols = {"determination_m2": res.determination,
            "roll_from_reference": res.roll_prior.astype(int),
            "determined": res.determined().astype(int)}
    order = list(DETERMINATION_COLUMNS)
    if getattr(res, "orientation_sd", None) is not None:  # --smooth: the posterior SD
        cols["orientation_sd_deg"] = np.degrees(res.orientation_sd)
        order.append("orientation_sd_deg")
    return _long(res.frames, res.time, res.problem.names, "segment", cols, order)


FORMATS = ("csv", "parquet")


ANGLE_COLUMNS = ["frame", "time", "joint", "flexion_deg", "adduction_deg",
                 "internal_rotation_deg"]
SEGMENT_ANGLE_COLUMNS = ["frame", "time", "segment", "tilt_deg", "obliquity_deg", "rotation_deg"]


def angles_frame(frames, time, names, angles) -> Columns:
    """The long table of ``angles``: (F, J, 3) degrees."""
    cols = {c: angles[..., i] for i, c in enumerate(ANGLE_COLUMNS[3:])}
    return _long(frames, time, names, "joint", cols, ANGLE_COLUMNS)


def segment_angles_frame(frames, time, names, angles) -> Columns:
    """The long table of ``segment_angles``: (F, S, 3) degrees."""
    cols = {c: angles[..., i] for i, c in enumerate(SEGMENT_ANGLE_COLUMNS[3:])}
    return _long(frames, time, names, "segment", cols, SEGMENT_ANGLE_COLUMNS)


LOAD_COLUMNS = ["frame", "time", "joint", "fx", "fy", "fz", "mx", "my", "mz",
                "flexion_moment_n_m_kg", "adduction_moment_n_m_kg", "rotation_moment_n_m_kg",
                "power_w_kg"]
RESIDUAL_COLUMNS = ["frame", "time"] + [f"{q}{a}_{w}" for w in ("before", "after")
                                        for q in "FM" for a in "xyz"]


def joint_loads_frame(frames, time, kin) -> Columns:
    """The long table of ``joint_loads`` from a :class:`~mocap_fit.kinetics.Kinetics`."""
    cols = {}
    for i, a in enumerate("xyz"):
        cols[f"f{a}"] = kin.force[..., i]
    for i, a in enumerate("xyz"):
        cols[f"m{a}"] = kin.moment[..., i]
    for i, c in enumerate(LOAD_COLUMNS[9:12]):
        cols[c] = kin.normalised[..., i]
    cols["power_w_kg"] = kin.power
    return _long(frames, time, kin.joint_names, "joint", cols, LOAD_COLUMNS)


def residuals_frame(frames, time, kin) -> Columns:
    """The table of ``residuals`` (one row per frame)."""
    data = {"frame": frames, "time": time}
    for w, res in (("before", kin.before), ("after", kin.after)):
        for q, arr in (("F", res.force), ("M", res.moment)):
            for i, a in enumerate("xyz"):
                data[f"{q}{a}_{w}"] = arr[:, i]
    return {c: data[c] for c in RESIDUAL_COLUMNS}


EVENT_COLUMNS = ["time", "frame", "side", "event", "source"]
CYCLE_COLUMNS = ["side", "cycle", "start_s", "end_s", "percent", "joint", "flexion_deg",
                 "adduction_deg", "internal_rotation_deg", "flexion_moment_n_m_kg",
                 "adduction_moment_n_m_kg", "rotation_moment_n_m_kg", "power_w_kg"]


def _names(values: list[str]) -> Names:
    names = sorted(set(values))
    return Names(names, np.array([names.index(v) for v in values], dtype=np.int32))


def events_frame(events, rate: float, first_frame: int) -> Columns:
    """The table of ``events``: the detected events and the file's own, in time order."""
    events = sorted(events, key=lambda e: (e.time, e.source, e.side, e.kind))
    return {"time": np.array([e.time for e in events], dtype=float),
            "frame": np.array([first_frame + e.frame(rate) for e in events], dtype=np.int64),
            "side": _names([e.side for e in events]), "event": _names([e.kind for e in events]),
            "source": _names([e.source for e in events])}


def marker_events_frame(res) -> Columns:
    """The table of the marker events (:meth:`mocap_fit.pipeline.FitResult.marker_events`)."""
    ev = res.marker_events()
    start = np.array([e.start for e in ev], dtype=np.int64)
    return {"frame": res.trial.first_frame + start, "time": start / res.trial.rate,
            "marker": _names([e.marker for e in ev]), "kind": _names([e.kind for e in ev]),
            "detail": _names([e.detail for e in ev]),
            "n_frames": np.array([e.n for e in ev], dtype=np.int64)}


def cycles_frame(res) -> Columns | None:
    """The table of ``cycles``: joint angles and (where measured) moments and powers of each
    side's joints at 0-100 % of each of its complete gait cycles (101 rows per joint and cycle);
    None without a complete cycle."""
    from mocap_fit.fit.gait import N_POINTS, cycles, normalise_cycles

    if not res.events:
        return None
    names, ang = res.joint_angles()
    kin = res.kinetics()
    loads = np.concatenate([kin.normalised, kin.power[..., None]], axis=-1)  # (F, J, 4)
    rate = res.trial.rate
    pct = np.arange(N_POINTS, dtype=float)
    cols: dict[str, list] = {c: [] for c in CYCLE_COLUMNS}
    for side, suffix in (("left", "_l"), ("right", "_r")):
        spans = [(c["start"], c["end"]) for c in cycles(res.events, side)]
        joints = [j for j, n in enumerate(names) if n.endswith(suffix)]
        if not spans or not joints:
            continue
        a = normalise_cycles(ang[:, joints], rate, spans)  # (C, N, J', 3)
        m = normalise_cycles(loads[:, joints], rate, spans, partial=True)
        for c, (t0, t1) in enumerate(spans):
            for k, j in enumerate(joints):
                cols["side"] += [side] * N_POINTS
                cols["cycle"].append(np.full(N_POINTS, c + 1))
                cols["start_s"].append(np.full(N_POINTS, t0))
                cols["end_s"].append(np.full(N_POINTS, t1))
                cols["percent"].append(pct)
                cols["joint"] += [names[j]] * N_POINTS
                for i, col in enumerate(CYCLE_COLUMNS[6:9]):
                    cols[col].append(a[c, :, k, i])
                for i, col in enumerate(CYCLE_COLUMNS[9:]):
                    cols[col].append(m[c, :, k, i])
    if not cols["side"]:
        return None
    out: Columns = {}
    for c in CYCLE_COLUMNS:
        if c in ("side", "joint"):
            out[c] = _names(cols[c])
        else:
            out[c] = np.concatenate(cols[c])
    out["cycle"] = out["cycle"].astype(np.int64)
    return out


def arrow_table(columns: Columns):
    """The pyarrow table of ``columns`` (NaN as null: an empty CSV field)."""
    import pyarrow as pa

    arrays = []
    for v in columns.values():
        if isinstance(v, Names):
            arrays.append(repeated_strings(v.names, v.codes))
        else:
            arrays.append(arrow_array(v))
    return pa.Table.from_arrays(arrays, names=list(columns))


def write_table(columns: Columns, out: Path, name: str, fmt: str = "csv") -> Path:
    """Write one table as ``out/name.csv`` or ``out/name.parquet``; returns the path."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, not {fmt!r}")
    table = arrow_table(columns)
    path = Path(out) / f"{name}.{fmt}"
    if fmt == "csv":
        from mocap_fit.io.tables import table_bytes

        path.write_bytes(table_bytes(table))
    else:
        import pyarrow.parquet as pq

        pq.write_table(table, path)
    return path


def markers_frame(res) -> Columns:
    """The fitted markers as the wide table of ``markers_fit``."""
    labels, pos = res.fitted_markers()
    n = pos.shape[0]
    data = {"frame": res.frames, "time": np.arange(n) / res.trial.rate}
    flat = pos.reshape(n, -1)
    names = [f"{lab}_{a}" for lab in labels for a in "xyz"]
    data.update({c: flat[:, k] for k, c in enumerate(names)})
    return data


def write_tables(res, out: Path, stem: str, fmt: str = "csv", residuals=None,
                 up: str = "z") -> None:
    """Write the tables (CSV or Parquet), the TRC (``up``: its vertical axis, "z" as the lab or
    "y" as OpenSim's models) and the OpenSim model and motion into ``out`` (a fresh temporary
    folder). ``residuals``: the (before, after) residual dicts when the caller has them."""
    from concurrent.futures import ThreadPoolExecutor

    from mocap_fit.report.opensim import external_loads_text, grf_mot_text, mot_text, osim_text

    rb, ra = residuals or (res.residuals(res.before), res.residuals(res.after))
    tr = res.trial
    # the columns are computed here, the files written by two threads (pyarrow's writers run
    # without the GIL); a writer's error is raised by .result()
    with ThreadPoolExecutor(max_workers=2) as pool:
        jobs = [pool.submit(write_table, kinematics_frame(res), out, "kinematics", fmt),
                pool.submit(write_table, joints_frame(res, rb, ra), out, "joints", fmt),
                pool.submit(write_table, momentum_frame(res, rb, ra), out, "momentum", fmt)]
        if res.determination is not None:
            jobs.append(pool.submit(write_table, determination_frame(res), out, "determination",
                                    fmt))
        jobs.append(pool.submit(write_table, markers_frame(res), out, "markers_fit", fmt))
        jobs.append(pool.submit(write_table, angles_frame(res.frames, res.time,
                                                          *res.joint_angles()), out, "angles",
                                fmt))
        jobs.append(pool.submit(write_table, segment_angles_frame(res.frames, res.time,
                                                                  *res.segment_angles()),
                                out, "segment_angles", fmt))
        kin = res.kinetics()
        jobs.append(pool.submit(write_table, joint_loads_frame(res.frames, res.time, kin), out,
                                "joint_loads", fmt))
        jobs.append(pool.submit(write_table, residuals_frame(res.frames, res.time, kin), out,
                                "residuals", fmt))
        jobs.append(pool.submit(write_table, events_frame(
            list(res.events) + list(tr.events), tr.rate, tr.first_frame), out, "events", fmt))
        jobs.append(pool.submit(write_table, marker_events_frame(res), out, "marker_events",
                                fmt))
        cyc = cycles_frame(res)
        if cyc is not None:
            jobs.append(pool.submit(write_table, cyc, out, "cycles", fmt))
        labels, pos = res.fitted_markers()
        jc = res.joint_centres(res.after)
        trc_labels = labels + [f"{j}_centre" for j in res.problem.joint_names]
        trc_pos = np.concatenate([pos, jc], axis=1)
        jobs.append(pool.submit(_write_bytes, out / f"{stem}_fit.trc", lambda: trc_text(
            trc_labels, trc_pos, tr.rate, tr.first_frame, units="mm", up=up,
            name=f"{stem}_fit.trc")))
        (out / f"{stem}.osim").write_text(osim_text(res.model, name=stem, up=up,
                                                    gravity=res.gravity))
        jobs.append(pool.submit(_write_bytes, out / f"{stem}.mot", lambda: mot_text(
            res.model, res.time, res.after.R, res.after.r, name=stem)))
        jobs.append(pool.submit(_write_bytes, out / f"{stem}_grf.mot", lambda: grf_mot_text(
            res.model, res.time, kin, up=up, name=stem)))
        (out / f"{stem}_external_loads.xml").write_text(external_loads_text(
            res.model, f"{stem}_grf.mot"))
        for job in jobs:
            job.result()


def _write_bytes(path: Path, make_text) -> None:
    path.write_bytes(make_text().encode("utf-8"))
