"""A synthetic 14-segment body with exact ground truth (Plug-in Gait marker names).

The body is defined by a standing pose: Plug-in Gait markers (with medial knee, ankle, elbow and
wrist markers, and the subject measurements the rules need) placed on a subject of the given
height, Z-up lab, facing +X, left = +Y. The true :class:`BodyModel` is the calibration of that
standing frame with ``configs/pig_fullbody.toml``; its joint centres and frames are therefore the
configuration's own (every joint-centre rule is exact on this body). Motion comes from forward
kinematics: the trunk's pose and each joint's rotation relative to the standing pose, so joints
never open; markers are rigid on their segments.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocap_fit.geometry.quaternion import skew
from mocap_fit.model.body import BodyModel
from mocap_fit.model.calibrate import calibrate
from mocap_fit.model.config import Landmarks, load_config
from mocap_fit.trial import Trial

REF_HEIGHT = 1.78

# Trunk and head markers of the standing pose for a 1.78 m subject (m), left side and midline;
# the right side mirrors y. The limbs are built from the joint centres (see standing_markers).
_LEFT = {"LASI": (0.07, 0.125, 1.00), "LPSI": (-0.10, 0.045, 1.04), "LSHO": (-0.01, 0.19, 1.46),
         "LFHD": (0.08, 0.06, 1.68), "LBHD": (-0.08, 0.06, 1.66)}
_MID = {"C7": (-0.07, 0.0, 1.50), "T10": (-0.12, 0.0, 1.25), "CLAV": (0.05, 0.0, 1.45),
        "STRN": (0.09, 0.0, 1.28), "RBAK": (-0.10, -0.08, 1.38)}
MEDIAL = ("LMEL", "LKNM", "LMED", "RMEL", "RKNM", "RMED")

SUBJECT = {"LeftLegLength": 0.93, "RightLegLength": 0.93, "MarkerDiameter": 0.014,
           "LeftKneeWidth": 0.086, "RightKneeWidth": 0.086, "LeftAnkleWidth": 0.056,
           "RightAnkleWidth": 0.056, "LeftElbowWidth": 0.056, "RightElbowWidth": 0.056,
           "LeftShoulderOffset": 0.05, "RightShoulderOffset": 0.05}


def standing_markers(height: float = REF_HEIGHT, medial: bool = True, extra: bool = False
                     ) -> dict[str, np.ndarray]:
    """Marker positions (m) of the standing pose, scaled to ``height``.

    Hip and shoulder joint centres come from the configuration's own rules (Davis, shoulder
    offset) on the trunk markers; the limbs hang vertically below them, with lateral and medial
    markers at half the joint widths (plus the marker radius) on either side of each joint centre
    and the wands in the plane of the chord rule, so the midpoint and chord rules agree exactly.
    With ``extra``, each hand gets 2nd and 5th metacarpal markers (MH2, MH5) and each foot a
    5th-metatarsal one (MT5), so that every segment can be oriented by its own markers.
    """
    k = height / REF_HEIGHT
    out = {n: np.array(p) * k for n, p in _MID.items()}
    for n, p in _LEFT.items():
        out[n] = np.array(p) * k
        out["R" + n[1:]] = np.array([p[0], -p[1], p[2]]) * k
    sub = subject_measurements(height)
    lm = Landmarks(trial_from_markers({n: v[None] for n, v in out.items()}, 100.0, sub),
                   load_config(None), sub)
    down = np.array([0.0, 0.0, -1.0])
    fwd = np.array([1.0, 0.0, 0.0])
    rm = 0.5 * sub["MarkerDiameter"]
    for side, sgn in (("L", 1.0), ("R", -1.0)):
        lat = np.array([0.0, sgn, 0.0])
        hjc = lm.get("hip_" + side.lower())[0]
        sjc = lm.get("shoulder_" + side.lower())[0]
        kjc = hjc + down * (hjc[2] - 0.50 * k)
        ajc = kjc + down * (kjc[2] - 0.085 * k)
        ejc = sjc + down * 0.30 * k
        wjc = ejc + down * 0.26 * k
        pre = "Left" if side == "L" else "Right"
        knee = 0.5 * sub[pre + "KneeWidth"] + rm
        ankle = 0.5 * sub[pre + "AnkleWidth"] + rm
        elbow = 0.5 * sub[pre + "ElbowWidth"] + rm
        m = {
            "KNE": kjc + knee * lat, "KNM": kjc - knee * lat,
            "ANK": ajc + ankle * lat, "MED": ajc - ankle * lat,
            "ELB": ejc + elbow * lat, "MEL": ejc - elbow * lat,
            "WRA": wjc + 0.025 * k * lat, "WRB": wjc - 0.025 * k * lat,
            "FIN": wjc + down * 0.09 * k + 0.01 * k * fwd,
            "HEE": ajc + (-0.05 * fwd + 0.045 * down) * k,
            "TOE": ajc + (0.14 * fwd + 0.045 * down + 0.01 * lat) * k,
            "FRM": ejc + down * 0.12 * k + 0.03 * k * lat + 0.02 * k * fwd,
        }
        m["THI"] = m["KNE"] + 0.55 * (hjc - m["KNE"]) + 0.04 * k * lat
        m["TIB"] = m["ANK"] + 0.55 * (kjc - m["ANK"]) + 0.04 * k * lat
        m["UPA"] = m["ELB"] + 0.5 * (sjc - m["ELB"]) + 0.03 * k * lat
        if extra:
            m["MH5"] = wjc + down * 0.07 * k - 0.03 * k * lat - 0.01 * k * fwd
            m["MH2"] = wjc + down * 0.075 * k + 0.025 * k * lat + 0.015 * k * fwd
            m["MT5"] = ajc + (0.08 * fwd + 0.06 * down + 0.035 * lat) * k
        for n, v in m.items():
            if medial or side + n not in MEDIAL:
                out[side + n] = v
    return out


def subject_measurements(height: float = REF_HEIGHT) -> dict[str, float]:
    k = height / REF_HEIGHT
    return {n: v * (1.0 if n == "MarkerDiameter" else k) for n, v in SUBJECT.items()}


def trial_from_markers(markers: dict[str, np.ndarray], rate: float, subject: dict | None = None,
                       name: str = "synthetic") -> Trial:
    labels = list(markers)
    arr = np.stack([np.atleast_2d(markers[n]) for n in labels], axis=1)
    return Trial(labels=labels, rate=rate, markers=arr, subject=dict(subject or {}),
                 units_stored="m")


@dataclass
class Body:
    """The synthetic body: its true model and standing (rest) poses."""

    model: BodyModel
    rest_R: np.ndarray  # (segments, 3, 3)
    rest_r: np.ndarray  # (segments, 3)
    subject: dict


def make_body(height: float = REF_HEIGHT, mass: float = 75.0, sex: str = "male",
              medial: bool = True, extra: bool = False) -> Body:
    """The true model of the synthetic body (calibrated on its exact standing pose)."""
    sub = subject_measurements(height)
    trial = trial_from_markers(standing_markers(height, medial, extra), 100.0, sub)
    model, poses = calibrate(trial, load_config(None), mass=mass, height=height, sex=sex,
                             subject=sub, return_poses=True)
    rest_R = np.stack([poses[s.name][0][0] for s in model.segments])
    rest_r = np.stack([poses[s.name][1][0] for s in model.segments])
    return Body(model=model, rest_R=rest_R, rest_r=rest_r, subject=sub)


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3) (Rodrigues)."""
    th = np.linalg.norm(v, axis=-1)[..., None, None]
    safe = np.where(th > 1e-12, th, 1.0)
    k = v / safe[..., 0]
    kx = np.zeros(v.shape[:-1] + (3, 3))
    kx[..., 0, 1], kx[..., 0, 2] = -k[..., 2], k[..., 1]
    kx[..., 1, 0], kx[..., 1, 2] = k[..., 2], -k[..., 0]
    kx[..., 2, 0], kx[..., 2, 1] = -k[..., 1], k[..., 0]
    eye = np.broadcast_to(np.eye(3), kx.shape)
    r = eye + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx
    return np.where(th > 1e-12, r, eye + skew(v))


def joint_order(model: BodyModel) -> list:
    """Joints in an order where each parent is placed before its child."""
    placed = {model.root}
    order = []
    pending = list(model.joints)
    while pending:
        for j in list(pending):
            if j.parent in placed:
                order.append(j)
                placed.add(j.child)
                pending.remove(j)
    return order


def forward_kinematics(body: Body, root_R: np.ndarray, root_r: np.ndarray,
                       joint_rot: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Segment poses from the root pose and joint rotations relative to the standing pose.

    Parameters
    ----------
    root_R : (frames, 3, 3) root orientation; root_r : (frames, 3) root CM
    joint_rot : joint name -> (frames, 3, 3) rotation of the child relative to its standing
        orientation, expressed in the parent's frame (identity: standing)

    Returns
    -------
    R (frames, segments, 3, 3), r (frames, segments, 3)
    """
    model = body.model
    names = model.names
    idx = {n: i for i, n in enumerate(names)}
    n_frames = root_R.shape[0]
    R = np.zeros((n_frames, len(names), 3, 3))
    r = np.zeros((n_frames, len(names), 3))
    k = idx[model.root]
    R[:, k], r[:, k] = root_R, root_r
    for j in joint_order(model):
        p, c = idx[j.parent], idx[j.child]
        rel = body.rest_R[p].T @ body.rest_R[c]
        d = joint_rot.get(j.name)
        d = np.broadcast_to(np.eye(3), (n_frames, 3, 3)) if d is None else d
        R[:, c] = R[:, p] @ d @ rel
        centre = r[:, p] + np.einsum("fij,j->fi", R[:, p], j.in_parent)
        r[:, c] = centre - np.einsum("fij,j->fi", R[:, c], j.in_child)
    return R, r


def markers_from_poses(model: BodyModel, R: np.ndarray, r: np.ndarray
                       ) -> tuple[list[str], np.ndarray]:
    """Marker labels and positions (frames, markers, 3) of segment poses."""
    labels, cols = [], []
    for k, seg in enumerate(model.segments):
        for lab, a in seg.markers.items():
            labels.append(lab)
            cols.append(r[:, k] + np.einsum("fij,j->fi", R[:, k], a))
    return labels, np.stack(cols, axis=1)


#: joint -> amplitude (rad) of its rotation about the parent's x, y, z axes in the test motion
JOINT_AMPLITUDE = {
    "neck": (0.15, 0.25, 0.3), "shoulder": (0.6, 0.8, 0.4), "elbow": (0.05, 0.9, 0.3),
    "wrist": (0.3, 0.5, 0.1), "hip": (0.25, 0.7, 0.2), "knee": (0.05, 0.9, 0.1),
    "ankle": (0.2, 0.4, 0.1),
}


def joint_motion(model: BodyModel, t: np.ndarray, seed: int = 0, scale: float = 1.0
                 ) -> dict[str, np.ndarray]:
    """Smooth joint rotations (sums of two sinusoids per axis), reproducible from ``seed``."""
    rng = np.random.default_rng(seed)
    out = {}
    for j in model.joints:
        amp = np.array(JOINT_AMPLITUDE.get(j.name.split("_")[0], (0.2, 0.2, 0.2))) * scale
        f = rng.uniform(0.3, 1.2, size=(2, 3))
        ph = rng.uniform(0, 2 * np.pi, size=(2, 3))
        v = amp * (0.7 * np.sin(2 * np.pi * f[0] * t[:, None] + ph[0])
                   + 0.3 * np.sin(2 * np.pi * f[1] * t[:, None] + ph[1]))
        v = v - amp * (0.7 * np.sin(ph[0]) + 0.3 * np.sin(ph[1]))  # standing at t = 0
        out[j.name] = rotvec_to_matrix(v)
    return out


def random_motion(body: Body, n_frames: int, rate: float = 100.0, seed: int = 0,
                  scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth whole-body movement with exact joints: poses R (F, S, 3, 3), r (F, S, 3)."""
    t = np.arange(n_frames) / rate
    rng = np.random.default_rng(seed + 1000)
    k = body.model.names.index(body.model.root)
    f = rng.uniform(0.2, 0.6, size=3)
    rv = 0.4 * scale * np.sin(2 * np.pi * f * t[:, None])
    root_R = rotvec_to_matrix(rv) @ body.rest_R[k]
    root_r = body.rest_r[k] + np.column_stack([0.8 * t, 0.1 * np.sin(2 * np.pi * 0.5 * t),
                                               0.05 * np.sin(2 * np.pi * 0.9 * t)])
    return forward_kinematics(body, root_R, root_r, joint_motion(body.model, t, seed, scale))
