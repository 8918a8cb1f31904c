"""mocap-fit against OpenSim IK and biorbd (least-squares IK, Kalman filter): ``make bench-peers``.

Never imported by the package; needs the ``[bench]`` extra (opensim, biorbd). Every method gets the
same true model (the simulator's ``model.json``), so the comparison is of the estimators, not of
calibration. The OpenSim model and the .bioMod are built from that model.json:

- OpenSim: one body per segment (origin at its CM, its mass and inertia), a FreeJoint from ground to
  the trunk, BallJoints at the joint centres (``in_parent``/``in_child``), with the joint frames'
  orientation offsets set to the standing pose's relative rotations so that zero coordinates mean
  standing; the markers at their body coordinates. InverseKinematicsTool on a TRC (mm), all marker
  weights 1.
- biorbd: segments with their origin at their proximal joint (the trunk at its CM, 6 DOF), 3
  rotations (xyz) per joint, the same relative rotations at q = 0, CMs, inertias and markers.
  ``biorbd.InverseKinematics(...).solve("lm")`` and ``KalmanReconsMarkers`` at the trial's rate.
- mocap-fit: ``fit_trial`` with the exact method (flight phases given where the trial has them).

Metrics against the simulator's ground truth: orientation error (mean/max, deg), CM error (mm),
marker error against the true marker positions (RMS mm), angular-velocity RMSE (deg/s; central
differences of the orientations for the IK tools, as they give no velocities), whole-body angular
momentum error (max |H − H_true|, with central-difference velocities for the IK tools), max joint
gap (mm), and speed (frames/s of the solve, and of the whole run including model building and file
I/O).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from mocap_fit.fit.kinematics import angular_momentum  # noqa: E402
from mocap_fit.fit.problem import build_problem  # noqa: E402
from mocap_fit.geometry.quaternion import matrix_to_quat, quat_to_matrix  # noqa: E402
from mocap_fit.io.tables import write_trc  # noqa: E402
from mocap_fit.model.body import BodyModel  # noqa: E402
from mocap_fit.pipeline import fit_trial  # noqa: E402
from mocap_fit.simulate import _measure, body14, physics  # noqa: E402
from mocap_fit.trial import Trial  # noqa: E402

# ---------------------------------------------------------------------------------------------
# Trials


def trials(long_frames: int = 3000):
    """(name, trial, truth, model, flight) for the flight sample, a long trial, a noise-free one."""
    out = []
    sample = ROOT / "sample_trials"
    from mocap_fit.io import load_trial

    truth = physics.Truth14.load(sample / "flight_truth.npz")
    model = BodyModel.from_json(sample / "flight_model.json")
    out.append(("flight sample (0.8 s, 200 Hz)", load_trial(sample / "flight.c3d"), truth, model,
                [(0.0, float(truth.time[-1]))]))
    body = body14.make_body()
    R, r = body14.random_motion(body, long_frames, rate=100.0, seed=21)
    labels, x = body14.markers_from_poses(body.model, R, r)
    lt = _state_truth(body.model, R, r, 100.0, labels, x)
    rng = np.random.default_rng(21)
    xm = _measure(labels, x, rng, noise=0.0015, drift=0.005)
    out.append((f"long ({long_frames} frames, 100 Hz, 1.5 mm noise, 5 mm drift, gaps)",
                Trial(labels=labels, rate=100.0, markers=xm), lt, body.model, None))
    # the harness check: every segment carries enough markers, so every method can be exact
    full = body14.make_body(extra=True)
    n0 = 300
    R0, r0 = body14.random_motion(full, n0, rate=100.0, seed=22)
    labels0, x0 = body14.markers_from_poses(full.model, R0, r0)
    out.append(("noise-free (300 frames, every segment with three markers or more)",
                Trial(labels=labels0, rate=100.0, markers=x0),
                _state_truth(full.model, R0, r0, 100.0, labels0, x0), full.model, None))
    return out


def _state_truth(model, R, r, rate, labels, x):
    """Truth of a kinematic (not physics-driven) motion: velocities by central differences of the
    exact poses at 100x the rate would be ideal; here the motion is smooth and analytic, so we
    differentiate the exact poses with a 5-point stencil."""
    dt = 1.0 / rate
    q = matrix_to_quat(R)
    w = _omega(R, dt)
    v = np.gradient(r, dt, axis=0, edge_order=2)
    prob = build_problem(model, Trial(labels=labels, rate=rate, markers=x))
    H = angular_momentum(prob, R, r, w, v)
    m = model.masses
    com = np.einsum("n,tna->ta", m, r) / m.sum()
    return physics.Truth14(time=np.arange(len(r)) * dt, q=q, r=r, w=w, v=v, com=com,
                           com_vel=np.einsum("n,tna->ta", m, v) / m.sum(),
                           com_acc=np.zeros_like(com), H=H, phase=np.zeros(len(r)),
                           grf=np.zeros((len(r), 0, 3)), cop=np.zeros((len(r), 0, 3)),
                           free=np.zeros((len(r), 0)))


def _omega(R, dt):
    """Lab-frame angular velocity from orientations by central differences of Ṙ Rᵀ."""
    Rd = np.gradient(R, dt, axis=0, edge_order=2)
    W = np.einsum("tsab,tscb->tsac", Rd, R)
    W = 0.5 * (W - np.swapaxes(W, -1, -2))
    return np.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], axis=-1)


def rest_relative(model, truth) -> dict:
    """Parent -> child relative rotation of every joint in the truth's first frame."""
    names = model.names
    R = quat_to_matrix(truth.q[0])
    return {j.name: R[names.index(j.parent)].T @ R[names.index(j.child)] for j in model.joints}


# ---------------------------------------------------------------------------------------------
# OpenSim


def opensim_model(model: BodyModel, rel: dict):
    import opensim as osim

    m = osim.Model()
    m.setName("mocapfit_body")
    m.setGravity(osim.Vec3(0, 0, -9.80665))
    bodies = {}
    for s in model.segments:
        j = s.inertia
        b = osim.Body(s.name, s.mass, osim.Vec3(0, 0, 0),
                      osim.Inertia(j[0, 0], j[1, 1], j[2, 2], j[0, 1], j[0, 2], j[1, 2]))
        m.addBody(b)
        bodies[s.name] = b
    root = model.root
    m.addJoint(osim.FreeJoint("root", m.getGround(), osim.Vec3(0, 0, 0), osim.Vec3(0, 0, 0),
                              bodies[root], osim.Vec3(0, 0, 0), osim.Vec3(0, 0, 0)))
    for jt in model.joints:
        o_child = Rotation.from_matrix(rel[jt.name].T).as_euler("XYZ")
        m.addJoint(osim.BallJoint(jt.name, bodies[jt.parent], osim.Vec3(*jt.in_parent),
                                  osim.Vec3(0, 0, 0), bodies[jt.child], osim.Vec3(*jt.in_child),
                                  osim.Vec3(*o_child)))
    for s in model.segments:
        for lab, a in s.markers.items():
            m.addMarker(osim.Marker(lab, bodies[s.name], osim.Vec3(*a)))
    m.finalizeConnections()
    return m, bodies


def run_opensim(model, trial, rel, workdir: Path):
    import opensim as osim

    t0 = time.perf_counter()
    m, bodies = opensim_model(model, rel)
    labels = [lab for s in model.segments for lab in s.markers]
    idx = trial.index()
    x = np.stack([trial.markers[:, idx[lab]] for lab in labels], axis=1)
    trc = workdir / "markers.trc"
    write_trc(trc, labels, x, trial.rate)
    ik = osim.InverseKinematicsTool()
    ik.setModel(m)
    ik.setMarkerDataFileName(str(trc))
    ik.setStartTime(0.0)
    ik.setEndTime((trial.n_frames - 1) / trial.rate)
    ik.setOutputMotionFileName(str(workdir / "ik.mot"))
    ik.set_report_errors(False)
    tasks = osim.IKTaskSet()
    for lab in labels:
        task = osim.IKMarkerTask()
        task.setName(lab)
        task.setApply(True)
        task.setWeight(1.0)
        tasks.cloneAndAppend(task)
    ik.set_IKTaskSet(tasks)
    ik.setResultsDir(str(workdir))
    t1 = time.perf_counter()
    ik.run()
    t_solve = time.perf_counter() - t1
    table = osim.TimeSeriesTable(str(workdir / "ik.mot"))
    cols = list(table.getColumnLabels())
    data = np.array([[table.getDependentColumn(c)[i] for c in cols]
                     for i in range(table.getNumRows())])
    state = m.initSystem()
    cs = m.getCoordinateSet()
    coords = [cs.get(c) for c in cols]
    rot = [c.getMotionType() == 1 for c in coords]
    n = data.shape[0]
    names = model.names
    R = np.zeros((n, len(names), 3, 3))
    r = np.zeros((n, len(names), 3))
    for i in range(n):
        for c, val, is_rot in zip(coords, data[i], rot, strict=True):
            c.setValue(state, np.radians(val) if is_rot else val, False)
        m.realizePosition(state)
        for k, name in enumerate(names):
            tr = bodies[name].getTransformInGround(state)
            rr, pp = tr.R(), tr.p()
            R[i, k] = [[rr.get(a, b) for b in range(3)] for a in range(3)]
            r[i, k] = [pp.get(a) for a in range(3)]
    return R, r, t_solve, time.perf_counter() - t0


# ---------------------------------------------------------------------------------------------
# biorbd


def biomod_text(model: BodyModel, rel: dict) -> str:
    names = model.names
    parent_joint = {j.child: j for j in model.joints}
    lines = ["version 4", ""]
    for s in model.segments:
        lines.append(f"segment {s.name}")
        jt = parent_joint.get(s.name)
        if jt is None:
            rt = np.eye(4)
            lines += ["    translations xyz", "    rotations xyz"]
            origin = np.zeros(3)
        else:
            parent_origin = (np.zeros(3) if jt.parent == model.root
                             else parent_joint[jt.parent].in_child)
            rt = np.eye(4)
            rt[:3, :3] = rel[jt.name]
            rt[:3, 3] = jt.in_parent - parent_origin
            lines += [f"    parent {jt.parent}", "    rotations xyz"]
            origin = -jt.in_child  # the CM seen from the joint, in the segment frame
        lines += ["    RTinMatrix 1", "    RT"]
        lines += ["        " + " ".join(f"{v:.12g}" for v in row) for row in rt]
        lines += [f"    mass {s.mass:.12g}",
                  "    com " + " ".join(f"{v:.12g}" for v in origin), "    inertia"]
        lines += ["        " + " ".join(f"{v:.12g}" for v in row) for row in s.inertia]
        lines += ["endsegment", ""]
        for lab, a in s.markers.items():
            pos = a + origin
            lines += [f"marker {lab}", f"    parent {s.name}",
                      "    position " + " ".join(f"{v:.12g}" for v in pos), "endmarker", ""]
    del names
    return "\n".join(lines)


def _biorbd_poses(bmodel, model, qs):
    names = model.names
    n = qs.shape[1]
    R = np.zeros((n, len(names), 3, 3))
    r = np.zeros((n, len(names), 3))
    seg_names = [bmodel.segment(i).name().to_string() for i in range(bmodel.nbSegment())]
    for i in range(n):
        q = qs[:, i]
        jcs = bmodel.allGlobalJCS(q)
        coms = bmodel.CoMbySegmentInMatrix(q).to_array()
        for k, name in enumerate(names):
            si = seg_names.index(name)
            mat = jcs[si].to_array()
            R[i, k] = mat[:3, :3]
            r[i, k] = coms[:, si]
    return R, r


def run_biorbd(model, trial, rel, workdir: Path, kalman: bool):
    import biorbd

    t0 = time.perf_counter()
    path = workdir / "body.bioMod"
    path.write_text(biomod_text(model, rel))
    bmodel = biorbd.Model(str(path))
    labels = [bmodel.markerNames()[i].to_string() for i in range(bmodel.nbMarkers())]
    idx = trial.index()
    x = np.stack([trial.markers[:, idx[lab]] for lab in labels], axis=1)  # (F, M, 3)
    t1 = time.perf_counter()
    if kalman:
        params = biorbd.KalmanParam(trial.rate)
        kf = biorbd.KalmanReconsMarkers(bmodel, params)
        Q = biorbd.GeneralizedCoordinates(bmodel)
        Qd = biorbd.GeneralizedVelocity(bmodel)
        Qdd = biorbd.GeneralizedAcceleration(bmodel)
        qs = np.zeros((bmodel.nbQ(), trial.n_frames))
        for i in range(trial.n_frames):
            nodes = [biorbd.NodeSegment(np.nan_to_num(p, nan=0.0)) for p in x[i]]
            kf.reconstructFrame(bmodel, nodes, Q, Qd, Qdd)
            qs[:, i] = Q.to_array()
    else:
        ik = biorbd.InverseKinematics(bmodel, np.transpose(x, (2, 1, 0)))
        qs = ik.solve("lm")
    t_solve = time.perf_counter() - t1
    R, r = _biorbd_poses(bmodel, model, qs)
    return R, r, t_solve, time.perf_counter() - t0


# ---------------------------------------------------------------------------------------------
# Metrics


def metrics(model, trial, truth, R, r, w=None, v=None) -> dict:
    prob = build_problem(model, trial)
    qt = truth.q
    q = matrix_to_quat(R)
    d = np.abs(np.einsum("fsi,fsi->fs", q, qt)).clip(0, 1)
    ang = np.degrees(2 * np.arccos(d))
    dt = 1.0 / trial.rate
    if w is None:
        w = _omega(R, dt)
        v = np.gradient(r, dt, axis=0, edge_order=2)
    H = angular_momentum(prob, R, r, w, v)
    labels, truth_markers = body14.markers_from_poses(model, quat_to_matrix(qt), truth.r)
    _, fitted = body14.markers_from_poses(model, R, r)
    gaps = np.linalg.norm(
        (r[:, prob.parent] + np.einsum("fjab,jb->fja", R[:, prob.parent], prob.l_parent))
        - (r[:, prob.child] + np.einsum("fjab,jb->fja", R[:, prob.child], prob.l_child)), axis=-1)
    return {"orient_mean_deg": float(ang.mean()), "orient_max_deg": float(ang.max()),
            "cm_mm": float(np.linalg.norm(r - truth.r, axis=-1).mean() * 1e3),
            "marker_rms_mm": float(np.sqrt(np.mean(np.sum((fitted - truth_markers) ** 2, -1)))
                                   * 1e3),
            "omega_rmse_deg_s": float(np.degrees(np.sqrt(np.mean((w - truth.w) ** 2)))),
            "H_err_max": float(np.linalg.norm(H - truth.H, axis=-1).max()),
            "gap_max_mm": float(gaps.max() * 1e3)}


def run_all(long_frames: int, methods: list[str]) -> str:
    from mocap_fit import jit

    # compiled kernels loaded (or compiled) once per process, as a batch does, before any timing
    warm = jit.warm_up(force=True)
    print(f"mocap-fit kernels ({jit.backend()}): loaded in {warm:.2f} s")
    rows = []
    for name, trial, truth, model, flight in trials(long_frames):
        rel = rest_relative(model, truth)
        results = {}
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            t0 = time.perf_counter()
            res = fit_trial(trial, model=model, method="exact", flight=flight,
                            phases="auto" if flight else "none", smooth="none")
            t_all = time.perf_counter() - t0
            results["mocap-fit exact"] = (metrics(model, trial, truth, res.after.R, res.after.r,
                                                  res.after.w, res.after.v),
                                          trial.n_frames / res.runtime_s, trial.n_frames / t_all)
            steps = {"per frame": res.step_s}
            t0 = time.perf_counter()
            res = fit_trial(trial, model=model, method="exact", flight=flight,
                            phases="auto" if flight else "none", smooth="auto")
            t_all = time.perf_counter() - t0
            results["mocap-fit exact --smooth auto"] = (
                metrics(model, trial, truth, res.after.R, res.after.r, res.after.w, res.after.v),
                trial.n_frames / res.runtime_s, trial.n_frames / t_all)
            steps["smoothed"] = res.step_s
            peers = (("OpenSim IK", run_opensim, ()), ("biorbd IK (LM)", run_biorbd, (False,)),
                     ("biorbd Kalman", run_biorbd, (True,)))
            for label, fn, extra in peers:
                if label not in methods:
                    continue
                try:
                    R, r, t_solve, t_run = fn(model, trial, rel, tmp, *extra)
                    results[label] = (metrics(model, trial, truth, R, r),
                                      trial.n_frames / t_solve, trial.n_frames / t_run)
                except Exception as exc:  # a peer that fails is reported, not hidden
                    results[label] = (None, f"{type(exc).__name__}: {exc}"[:120], None)
        rows.append((name, results, steps))
    return format_results(rows)


def format_results(rows) -> str:
    out = [f"Machine: {platform.machine()}, {os.cpu_count()} cores, Python "
           f"{platform.python_version()}; `make bench-peers`.", ""]
    head = ("| method | orientation mean / max (deg) | CM (mm) | marker RMS vs true (mm) | "
            "ω RMSE (deg/s) | max \\|H − H_true\\| (kg m²/s) | max joint gap (mm) | "
            "solve (frames/s) | whole run (frames/s) |")
    for name, results, steps in rows:
        out += [f"### {name}", "", head, "|" + "---|" * 9]
        ours = results.get("mocap-fit exact")
        for label, (m, solve, run) in results.items():
            if m is None:
                out.append(f"| {label} | failed: {solve} | | | | | | | |")
                continue
            out.append(f"| {label} | {m['orient_mean_deg']:.2f} / {m['orient_max_deg']:.1f} | "
                       f"{m['cm_mm']:.2f} | {m['marker_rms_mm']:.2f} | "
                       f"{m['omega_rmse_deg_s']:.1f} | {m['H_err_max']:.3f} | "
                       f"{m['gap_max_mm']:.2e} | {solve:.0f} | {run:.0f} |")
        if ours and ours[0] is not None:
            ratios = []
            mine = ours[0]
            for label, (m, solve, _run) in results.items():
                if not label.startswith("mocap-fit") and m is not None:
                    w_ratio = m["omega_rmse_deg_s"] / max(mine["omega_rmse_deg_s"], 1e-12)
                    h_ratio = m["H_err_max"] / max(mine["H_err_max"], 1e-12)
                    ratios.append(f"{label}: speed {ours[1] / solve:.1f}x (solve), "
                                  f"ω RMSE {w_ratio:.1f}x, H error {h_ratio:.1f}x")
            out += ["", "Ours over theirs: " + "; ".join(ratios) + "."]
            sm = results.get("mocap-fit exact --smooth auto")
            kal = results.get("biorbd Kalman")
            if sm and sm[0] is not None and kal and kal[0] is not None:
                a, k = sm[0], kal[0]
                out += ["", "Smoother (issue 17) against the Kalman filter: orientation mean "
                        f"{a['orient_mean_deg']:.2f}° vs {k['orient_mean_deg']:.2f}°, marker RMS "
                        f"{a['marker_rms_mm']:.2f} vs {k['marker_rms_mm']:.2f} mm, ω RMSE "
                        f"{a['omega_rmse_deg_s'] / k['omega_rmse_deg_s']:.2f}x its (target "
                        f"≤ 0.5x), H error {a['H_err_max'] / k['H_err_max']:.2f}x its (target "
                        f"≤ 0.33x); whole fit {ours[1] / sm[1]:.1f}x the per-frame exact "
                        "fit's time."]
                one, smo = steps["per frame"], steps["smoothed"]
                if "smoother" in smo:
                    t1 = one["stage1"]
                    out += ["", f"Steps (s): exact stage 1 {t1:.3f} (per-frame run); in the "
                            f"smoothed run stage 1 {smo['stage1']:.3f} + smoother "
                            f"{smo['smoother']:.3f}, {smo['smoother'] / t1:.1f}x stage 1 alone "
                            f"and {(smo['stage1'] + smo['smoother']) / t1:.1f}x with its start "
                            "(target ≤ 2x)."]
        out.append("")
    return "\n".join(out)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--long-frames", type=int, default=3000)
    ap.add_argument("--methods", default="OpenSim IK,biorbd IK (LM),biorbd Kalman")
    ap.add_argument("--out", default=str(Path(__file__).with_name("RESULTS.md")))
    args = ap.parse_args(argv)
    text = run_all(args.long_frames, args.methods.split(","))
    header = ("# mocap-fit against OpenSim IK and biorbd\n\nSame true model for every method "
              "(the simulator's model.json); metrics against the simulator's ground truth.\n\n")
    Path(args.out).write_text(header + text + "\n", encoding="utf-8")
    print(header + text)


if __name__ == "__main__":
    main()
