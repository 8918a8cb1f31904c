"""Functional joint centres and axes from a range-of-motion trial (or the trial itself).

- SCoRE (Ehrig et al. 2006): the point fixed in both segments. With each segment's pose from its
  markers, R_p(t), t_p(t) and R_c(t), t_c(t), minimise Σ_t |R_p c_p + t_p − (R_c c_c + t_c)|² over
  c_p and c_c, linear least squares in six unknowns.
- Where the child segment carries fewer than three markers (Plug-in Gait's thigh: THI and KNE;
  upper arm: ELB), its pose is unknown; the point fixed in the parent that keeps a constant
  distance to each child marker is found instead (a sphere fit, Gamage & Lasenby 2002, linear in
  the centre and one constant per marker): the same point when the child is rigid.
- SARA (Ehrig et al. 2007): for a hinge, the same system has a one-dimensional null space: its
  direction is the joint axis (in each segment), its minimum-norm solution a point on it. The
  knee centre is then the point of the axis nearest the configuration's rule-based centre. It
  needs three markers on each segment.
- A knee whose thigh or shank carries fewer (Plug-in Gait's and CMU's THI, KNE; TIB or SHN,
  ANK): the thigh's cluster takes the hip centre as a third point, and the knee is the point
  of the thigh that keeps a constant distance to each shank marker (the geometric sphere fit),
  moved along its least determined direction (the knee's axis) to the rule's centre. It
  replaces the rule only within 40 mm of it and where the shank's markers keep their distances
  to it clearly better than to the rule's centre: a knee marker placed off the knee's axis
  moves the chord rule's centre by centimetres.

The result is one ``functional`` rule per joint (its parent markers' template and the centre in
that template's frame), tried before the configuration's own rules: a joint centre moves with the
parent's markers in every trial (static, dynamic) as a regression rule does.
"""

from __future__ import annotations

import numpy as np

from mocap_fit.errors import InputError
from mocap_fit.geometry.quaternion import quat_to_matrix
from mocap_fit.geometry.rigid import register

MIN_FRAMES = 20
#: a functional centre is kept only where its standard error along the worst-determined direction
#: is below this (m): a walk's hip, flexing in one plane, leaves the centre undetermined along the
#: flexion axis
MAX_SIGMA_M = 0.005
#: ... and within this of the configuration's rule-based centre (m): functional and predictive
#: hip centres differ by 10-30 mm in the literature; more means soft tissue or scapular motion
#: (the standard error above assumes independent noise, which soft tissue is not)
MAX_RULE_DISTANCE_M = 0.04


def _lstsq_sigma(A: np.ndarray, b: np.ndarray, block: slice) -> tuple[np.ndarray, float]:
    """Least-squares solution and the largest standard error (sqrt of the covariance's largest
    eigenvalue, s² (AᵀA)⁻¹ with s² = RSS / (N − p)) of the unknowns in ``block``."""
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    n, p = A.shape
    s2 = float(np.sum((A @ x - b) ** 2)) / max(n - p, 1)
    try:
        cov = s2 * np.linalg.inv(A.T @ A)[block, block]
        sigma = float(np.sqrt(max(np.linalg.eigvalsh(cov).max(), 0.0)))
    except np.linalg.LinAlgError:
        sigma = float("inf")
    return x, sigma


def segment_poses(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rigid poses (R (F, 3, 3), t (F, 3)) of a marker cluster (F, K, 3) relative to its own
    template: the points of the first complete frame, centred. NaN where fewer than three points
    or collinear. Returns R, t and the template (K, 3)."""
    complete = np.flatnonzero(np.isfinite(points).all(axis=(1, 2)))
    if complete.size == 0:
        raise ValueError("no frame has every marker of the cluster")
    template = points[complete[0]] - points[complete[0]].mean(axis=0)
    q, t, ok = register(template, points)
    R = quat_to_matrix(np.where(ok[:, None], q, [0.0, 0.0, 0.0, 1.0]))
    R[~ok] = np.nan
    return R, t, template


def score(Rp, tp, Rc, tc) -> tuple[np.ndarray, np.ndarray, float, float]:
    """SCoRE: the centre in the parent's and the child's local frames (3,), (3,), the RMS of
    the two estimates' distance (m) and the centre's largest standard error (m)."""
    ok = np.isfinite(Rp).all(axis=(1, 2)) & np.isfinite(Rc).all(axis=(1, 2))
    if ok.sum() < MIN_FRAMES:
        raise ValueError("too few frames with both segments' poses")
    A = np.concatenate([Rp[ok], -Rc[ok]], axis=2).reshape(-1, 6)
    b = (tc[ok] - tp[ok]).reshape(-1)
    x, sigma = _lstsq_sigma(A, b, slice(0, 3))
    res = (A @ x - b).reshape(-1, 3)
    return x[:3], x[3:], float(np.sqrt(np.mean(np.sum(res**2, axis=1)))), sigma


def sphere_centre(Rp, tp, points) -> tuple[np.ndarray, float, float]:
    """The point fixed in the parent (local frame, (3,)) that keeps a constant distance to each
    child marker (F, K, 3), the RMS of the distances' departures (m) and the centre's largest
    standard error (m)."""
    ok = np.isfinite(Rp).all(axis=(1, 2))
    local = np.einsum("fji,fkj->fki", Rp, points - tp[:, None])  # parent frame
    rows, rhs = [], []
    K = points.shape[1]
    for k in range(K):
        good = ok & np.isfinite(local[:, k]).all(axis=1)
        if good.sum() < MIN_FRAMES:
            continue
        x = local[good, k]
        e = np.zeros((good.sum(), K))
        e[:, k] = 1.0
        rows.append(np.concatenate([2.0 * x, e], axis=1))
        rhs.append(np.sum(x * x, axis=1))
    if not rows:
        raise ValueError("too few frames with the parent's pose and a child marker")
    A, b = np.concatenate(rows), np.concatenate(rhs)
    sol, sigma = _lstsq_sigma(A, b, slice(0, 3))
    c = sol[:3]
    dist = np.linalg.norm(local - c, axis=-1)
    dev = dist - np.nanmean(dist, axis=0)
    return c, float(np.sqrt(np.nanmean(dev**2))), sigma


def sara(Rp, tp, Rc, tc) -> tuple[np.ndarray, np.ndarray, float]:
    """SARA: a point on the hinge axis and its direction, in the parent's local frame, and the
    ratio of the two smallest singular values (small: a well-defined axis)."""
    ok = np.isfinite(Rp).all(axis=(1, 2)) & np.isfinite(Rc).all(axis=(1, 2))
    if ok.sum() < MIN_FRAMES:
        raise ValueError("too few frames with both segments' poses")
    A = np.concatenate([Rp[ok], -Rc[ok]], axis=2).reshape(-1, 6)
    b = (tc[ok] - tp[ok]).reshape(-1)
    U, S, Vt = np.linalg.svd(A, full_matrices=False)
    axis = Vt[-1, :3] / np.linalg.norm(Vt[-1, :3])
    inv = np.where(np.arange(6) < 5, 1.0 / S, 0.0)  # drop the axis direction: minimum norm
    x = Vt.T @ (inv * (U.T @ b))
    return x[:3], axis, float(S[-1] / S[-2])


def _cluster(trial, labels: list[str]) -> np.ndarray:
    return np.stack([trial.marker(lab) for lab in labels], axis=1)


def functional_rule(labels: list[str], template: np.ndarray, centre: np.ndarray, method: str,
                    rms: float) -> dict:
    """A ``functional`` joint rule: the centre in the frame of the parent markers' template."""
    return {"rule": "functional", "markers": list(labels), "template": template.tolist(),
            "centre": [float(v) for v in centre], "method": method, "rms_m": rms}


def functional_joints(trial, config, seg_markers: dict[str, list[str]],
                      joints=("hip_l", "hip_r", "shoulder_l", "shoulder_r"),
                      knees=("knee_l", "knee_r"), rule_centre=None) -> tuple[dict, list[str]]:
    """Functional rules for ``joints`` (SCoRE, or the sphere fit for a child with fewer than
    three markers) and ``knees`` (SARA, where both segments have three points), from a trial.

    ``seg_markers``: segment -> its marker labels in the trial; ``rule_centre(joint)``: the
    configuration's centre of a joint in that trial (F, 3), for placing a knee on its axis.
    Returns (joint -> rule, notes)."""
    rules, notes = {}, []
    src = trial.source
    for j in joints:
        if j not in config.topology:
            continue
        p, c = config.topology[j]
        pl, cl = seg_markers.get(p, []), seg_markers.get(c, [])
        if len(pl) < 3:
            notes.append(f"{j}: {p} has fewer than three markers: no functional centre")
            continue
        try:
            Rp, tp, tmpl = segment_poses(_cluster(trial, pl))
            if len(cl) >= 3:
                Rc, tc, _ = segment_poses(_cluster(trial, cl))
                cp, _, rms, sigma = score(Rp, tp, Rc, tc)
                method = "SCoRE"
            else:
                cp, rms, sigma = sphere_centre(Rp, tp, _cluster(trial, cl))
                method = "sphere fit"
        except ValueError as exc:
            raise InputError(src, f"functional {j}: {exc}") from None
        if not sigma <= MAX_SIGMA_M:
            notes.append(f"{j}: not determined by this range of motion (standard error "
                         f"{sigma * 1000:.0f} mm by {method}): the configuration's rule is kept")
            continue
        rule = functional_rule(pl, tmpl, cp, method, rms)
        shift = float("nan")
        if rule_centre is not None:
            shift = float(np.nanmedian(np.linalg.norm(
                rule_points(_cluster(trial, pl), rule) - rule_centre(j), axis=1)))
            if not shift <= MAX_RULE_DISTANCE_M:
                notes.append(f"{j}: the {method} centre lies {shift * 1000:.0f} mm from the "
                             "configuration's (over "
                             f"{MAX_RULE_DISTANCE_M * 1000:.0f} mm): implausible, the rule is kept")
                continue
        rules[j] = rule
        notes.append(f"{j}: functional centre by {method} ({rms * 1000:.1f} mm RMS, standard "
                     f"error {sigma * 1000:.1f} mm, {shift * 1000:.0f} mm from the rule's)")
    for j in knees:
        if j not in config.topology:
            continue
        p, c = config.topology[j]
        pl, cl = seg_markers.get(p, []), seg_markers.get(c, [])
        if len(pl) >= 3 and len(cl) >= 3:
            try:
                Rp, tp, tmpl = segment_poses(_cluster(trial, pl))
                Rc, tc, _ = segment_poses(_cluster(trial, cl))
                point, axis, ratio = sara(Rp, tp, Rc, tc)
            except ValueError as exc:
                raise InputError(src, f"functional {j}: {exc}") from None
            if rule_centre is not None:  # the point of the axis nearest the rule-based centre
                target = _in_parent(Rp, tp, rule_centre(j))
                if np.isfinite(target).all():
                    point = point + np.dot(target - point, axis) * axis
            rules[j] = functional_rule(pl, tmpl, point, "SARA", ratio)
            notes.append(f"{j}: functional axis by SARA (singular value ratio {ratio:.3f})")
            continue
        rule, note = _two_marker_knee(trial, config, j, pl, cl, rules, rule_centre)
        if rule is not None:
            rules[j] = rule
        notes.append(note)
    return rules, notes


def _in_parent(Rp: np.ndarray, tp: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(3,) the median over frames of a lab point (F, 3) in the parent's local frame."""
    return np.nanmedian(np.einsum("fji,fj->fi", Rp, centre - tp), axis=0)


def _proximal_joint(config, segment: str) -> str | None:
    """The joint whose child is ``segment`` (the hip, for a thigh), None for the root."""
    return next((j for j, (_, c) in config.topology.items() if c == segment), None)


def distance_spread(Rp: np.ndarray, tp: np.ndarray, centre: np.ndarray,
                    points: np.ndarray) -> float:
    """The RMS over markers of the standard deviation (m) of each child marker's distance to
    ``centre``, a point fixed in the parent (local frame (3,)); points (F, K, 3), lab."""
    lab = tp + np.einsum("fij,j->fi", Rp, centre)
    dist = np.linalg.norm(points - lab[:, None], axis=-1)
    return float(np.sqrt(np.nanmean(np.nanvar(dist, axis=0))))


def sphere_refined(Rp, tp, points, centre: np.ndarray, iterations: int = 20
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The geometric sphere fit: the point fixed in the parent (local frame (3,)) minimising
    Σ_t Σ_k (|y_k(t) − c| − ρ_k)² over c and the radii ρ_k, y_k the child markers in the parent's
    frame; Gauss-Newton from ``centre`` (the algebraic fit of :func:`sphere_centre`, whose
    squared residuals weigh the far markers more). Returns the centre and the direction along
    which it is least determined (the smallest eigenvector of the centre's normal matrix with
    the radii eliminated): a hinge's axis, along which every point keeps the distances."""
    ok = np.isfinite(Rp).all(axis=(1, 2))
    local = np.einsum("fji,fkj->fki", Rp, points - tp[:, None])
    ys = [local[ok & np.isfinite(local[:, k]).all(axis=1), k] for k in range(points.shape[1])]
    ys = [y for y in ys if len(y) >= MIN_FRAMES]
    c = np.asarray(centre, dtype=float).copy()
    rho = np.array([np.mean(np.linalg.norm(y - c, axis=1)) for y in ys])
    for _ in range(iterations):
        rows, res = [], []
        for k, y in enumerate(ys):
            d = y - c
            dist = np.linalg.norm(d, axis=1)
            e = np.zeros((len(y), len(ys)))
            e[:, k] = -1.0
            rows.append(np.concatenate([-d / dist[:, None], e], axis=1))
            res.append(dist - rho[k])
        A, b = np.concatenate(rows), np.concatenate(res)
        step = np.linalg.lstsq(A, -b, rcond=None)[0]
        c += step[:3]
        rho += step[3:]
        if np.linalg.norm(step[:3]) < 1e-9:
            break
    N = A.T @ A
    schur = N[:3, :3] - N[:3, 3:] @ np.linalg.solve(N[3:, 3:], N[3:, :3])
    return c, np.linalg.eigh(schur)[1][:, 0]


#: a knee found by the sphere fit replaces the rule's where the shank's markers keep their
#: distances to it at least this much better (the spread of :func:`distance_spread` about the
#: rule's centre over that about the functional one): a knee marker placed off the knee's axis
#: moves the chord rule's centre by centimetres (85_12's left knee: 22.7 mm about the rule's
#: centre, 10.5 mm about the sphere fit's, 37 mm apart)
KNEE_SPREAD_GAIN = 2.0


def _two_marker_knee(trial, config, j: str, pl: list[str], cl: list[str], rules: dict,
                     rule_centre) -> tuple[dict | None, str]:
    """A knee whose thigh or shank has fewer than three markers (Plug-in Gait's and CMU's THI,
    KNE; TIB or SHN, ANK): the thigh's cluster takes its proximal joint centre (the hip: the
    functional one where it was found, else the configuration's) as a third point, and the
    knee is the point of the thigh that keeps a constant distance to each shank marker (the
    geometric sphere fit), moved along its least determined direction (the knee's axis) to the
    rule's centre. It replaces the rule's where it lies within :data:`MAX_RULE_DISTANCE_M` of
    it and the shank's markers keep their distances to it :data:`KNEE_SPREAD_GAIN` times better.
    Returns (the rule or None, a note)."""
    prox = _proximal_joint(config, config.topology[j][0])
    if rule_centre is None or not cl or len(pl) + (prox is not None) < 3:
        return None, (f"{j}: fewer than three points on {config.topology[j][0]}: no functional "
                      "centre")
    names = list(pl)
    pts = _cluster(trial, pl)
    if len(pl) < 3:
        hip = (rule_points(_cluster(trial, rules[prox]["markers"]), rules[prox])
               if prox in rules else rule_centre(prox))
        names.append(prox)
        pts = np.concatenate([pts, hip[:, None]], axis=1)
    child = _cluster(trial, cl)
    try:
        Rp, tp, tmpl = segment_poses(pts)
    except ValueError as exc:
        raise InputError(trial.source, f"functional {j}: {exc}") from None
    target = _in_parent(Rp, tp, rule_centre(j))
    if not np.isfinite(target).all():
        return None, f"{j}: the configuration's centre is never known: no functional centre"
    try:
        centre, axis = sphere_refined(Rp, tp, child, sphere_centre(Rp, tp, child)[0])
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise InputError(trial.source, f"functional {j}: {exc}") from None
    # along the knee's axis every point keeps the distances (a walk's near-hinge, or a range of
    # motion whose soft tissue decides it): there the rule's centre (KNE and the knee width)
    # is kept, and the sphere fit corrects the other two directions
    centre = centre + np.dot(target - centre, axis) * axis
    spread, spread_rule = (distance_spread(Rp, tp, x, child) for x in (centre, target))
    shift = float(np.linalg.norm(centre - target))
    if not shift <= MAX_RULE_DISTANCE_M:
        return None, (f"{j}: the sphere fit centre lies {shift * 1000:.0f} mm from the "
                      f"configuration's (over {MAX_RULE_DISTANCE_M * 1000:.0f} mm): implausible, "
                      "the rule is kept")
    if not spread * KNEE_SPREAD_GAIN <= spread_rule:
        return None, (f"{j}: the shank's markers keep their distances to the sphere fit centre "
                      f"within {spread * 1000:.1f} mm, to the configuration's within "
                      f"{spread_rule * 1000:.1f} mm (not {KNEE_SPREAD_GAIN:g} times better): "
                      "the rule is kept")
    return (functional_rule(names, tmpl, centre, "sphere fit", spread),
            f"{j}: functional centre by sphere fit in the frame of {', '.join(names)} (the "
            f"shank's markers keep their distances within {spread * 1000:.1f} mm, "
            f"{spread_rule * 1000:.1f} mm about the configuration's centre, "
            f"{shift * 1000:.0f} mm away)")


def rule_points(pts: np.ndarray, rule: dict) -> np.ndarray:
    """(F, 3) lab positions of a ``functional`` rule's centre, from its markers (F, K, 3)."""
    q, t, ok = register(np.asarray(rule["template"], dtype=float), pts)
    R = quat_to_matrix(np.where(ok[:, None], q, [0.0, 0.0, 0.0, 1.0]))
    out = t + np.einsum("fij,j->fi", R, np.asarray(rule["centre"]))
    out[~ok] = np.nan
    return out
