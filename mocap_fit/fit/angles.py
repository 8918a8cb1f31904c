"""Joint angles (ISB joint coordinate systems) and segment angles in the lab, batched over frames.

Conventions (stated once, here)
-------------------------------
Segment frames. Each segment's body frame is mapped to its ISB frame by one fixed signed-axes
matrix A (``Segment.isb_axes``, from the configuration's ``isb_axes``): R_isb = R A, with ISB X
anterior, Y superior (along the segment, towards proximal), Z to the subject's right. The default
``["x", "z", "-y"]`` suits every Plug-in Gait frame (x anterior, y left, z superior); the PiG foot
(z from toe to heel, x up) uses ``["-z", "x", "-y"]``. Both sides use Z to the right; the left
side is mirrored (below) so that left and right angles share one sign convention, as in Plug-in
Gait.

Joint angles. For a joint between proximal P and distal D, R_rel = R_isb,Pᵀ R_isb,D, mirrored for
a left joint (R_rel → M R_rel M, M = diag(1, 1, −1), which keeps the rotation about Z and negates
those about X and Y). R_rel is decomposed as a Cardan sequence:

- hip, knee, ankle, neck, lumbar/spine (Wu et al. 2002; Grood & Suntay 1983 for the knee) and
  elbow, wrist (Wu et al. 2005): Z-X-Y, R_rel = R_z(α) R_x(β) R_y(γ): α about the proximal Z
  (flexion axis), β about the floating axis, γ about the distal Y (long axis). Columns:
  ``flexion_deg`` = s α with s = +1 for hip, ankle, elbow, wrist and s = −1 for knee, neck and
  lumbar/spine (so that hip and knee flexion, ankle dorsiflexion, elbow and wrist flexion and
  forward bending of the neck or trunk are positive); ``adduction_deg`` = β (hip and knee
  adduction/varus, ankle inversion, elbow and wrist adduction = ulnar deviation; for the neck and
  spine, bending to the right); ``internal_rotation_deg`` = γ (internal rotation; for the
  forearm, pronation; for the neck and spine, rotation to the left).
- shoulder (Wu et al. 2005, humerus in the trunk): Y-X-Y, R_rel = R_y(α) R_x(β) R_y(γ), in ISB's
  own terms: ``flexion_deg`` = α, the plane of elevation (0 = abduction, 90 = forward flexion);
  ``adduction_deg`` = β, the elevation, negative when the arm is raised (ISB's sign, β ≤ 0);
  ``internal_rotation_deg`` = γ, axial rotation, internal positive. The plane of elevation is
  undefined with the arm hanging (β → 0), where only α + γ is determined.
- Any other joint: Z-X-Y with s = +1 (the raw Cardan angles).

Joint kind and side come from the joint's name: ``<kind>_l`` / ``<kind>_r`` (left / right),
anything else is a midline joint (the right side's convention).

Segment angles. Relative to the progression frame (X along the direction of progression, Y up, Z
to its right), Z-X-Y as above, mirrored for left segments: ``tilt_deg`` = −α (anterior tilt:
the segment's superior axis tilted forward), ``obliquity_deg`` = −β (that side up), ``rotation_deg``
= γ (that side forward; for a foot, toe-in: Plug-in Gait's foot progression). Midline segments
(trunk, head, pelvis) use the right side's convention, as Plug-in Gait's ``R…Angles``; the
left-side values are (tilt, −obliquity, −rotation). The direction of progression is the lab
horizontal axis (±X or ±Y) closest to the root segment's net displacement over the trial, or to
its mean anterior axis if it moved less than 0.5 m (Plug-in Gait's rule).

All angles are returned in degrees (the only place where the project uses degrees), NaN where a
segment's orientation is missing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocap_fit.geometry.axes import axes_matrix
from mocap_fit.model.body import BodyModel

DEFAULT_ISB_AXES = ("x", "z", "-y")
MIRROR = np.diag([1.0, 1.0, -1.0])
#: kind -> (Cardan sequence, sign of the flexion column)
KINDS = {"hip": ("ZXY", 1.0), "knee": ("ZXY", -1.0), "ankle": ("ZXY", 1.0),
         "neck": ("ZXY", -1.0), "lumbar": ("ZXY", -1.0), "spine": ("ZXY", -1.0),
         "shoulder": ("YXY", 1.0), "elbow": ("ZXY", 1.0), "wrist": ("ZXY", 1.0)}
JOINT_COLUMNS = ("flexion_deg", "adduction_deg", "internal_rotation_deg")
SEGMENT_COLUMNS = ("tilt_deg", "obliquity_deg", "rotation_deg")
PROGRESSION_MIN_M = 0.5


@dataclass(frozen=True)
class JointAngleSpec:
    name: str
    parent: int  # segment index
    child: int
    kind: str
    side: int  # +1 right, -1 left, 0 midline
    sequence: str  # "ZXY" or "YXY"
    flexion_sign: float


def side_of(name: str) -> int:
    """+1 for ``*_r``, −1 for ``*_l``, 0 otherwise."""
    low = name.lower()
    return 1 if low.endswith("_r") else -1 if low.endswith("_l") else 0


def joint_specs(model: BodyModel) -> list[JointAngleSpec]:
    """How each of the model's joints is decomposed (see the module docstring)."""
    names = model.names
    out = []
    for j in model.joints:
        kind = j.name.lower().rsplit("_", 1)[0] if side_of(j.name) else j.name.lower()
        seq, sign = KINDS.get(kind, ("ZXY", 1.0))
        out.append(JointAngleSpec(j.name, names.index(j.parent), names.index(j.child), kind,
                                  side_of(j.name), seq, sign))
    return out


def isb_frames(model: BodyModel, R: np.ndarray) -> np.ndarray:
    """(F, S, 3, 3) segment frames on their ISB axes: R_isb = R A (module docstring)."""
    a = np.stack([axes_matrix(s.isb_axes or DEFAULT_ISB_AXES) for s in model.segments])
    return np.einsum("fsij,sjk->fsik", R, a)


def cardan(R: np.ndarray, sequence: str) -> np.ndarray:
    """Intrinsic Cardan/Euler angles (..., 3) in radians of rotation matrices (..., 3, 3).

    ``"ZXY"``: R = R_z(α) R_x(β) R_y(γ), β in [−90°, 90°]. ``"YXY"``: R = R_y(α) R_x(β) R_y(γ)
    with β in [−180°, 0] (ISB's negative elevation). α and γ in (−180°, 180°]. The same angles as
    scipy's ``Rotation.as_euler`` with the upper-case (intrinsic) sequence, on the other branch
    for YXY; NaN in, NaN out.
    """
    if sequence == "ZXY":
        b = np.arcsin(np.clip(R[..., 2, 1], -1.0, 1.0))
        a = np.arctan2(-R[..., 0, 1], R[..., 1, 1])
        c = np.arctan2(-R[..., 2, 0], R[..., 2, 2])
    elif sequence == "YXY":
        b = -np.arccos(np.clip(R[..., 1, 1], -1.0, 1.0))
        a = np.arctan2(-R[..., 0, 1], -R[..., 2, 1])
        c = np.arctan2(-R[..., 1, 0], R[..., 1, 2])
    else:
        raise ValueError(f"unknown sequence {sequence!r}")
    return np.stack([a, b, c], axis=-1)


def _mirror(R: np.ndarray) -> np.ndarray:
    return MIRROR @ R @ MIRROR


def joint_angles(model: BodyModel, R: np.ndarray) -> tuple[list[str], np.ndarray]:
    """Joint names and angles (F, J, 3) in degrees: flexion, adduction, internal rotation
    (columns :data:`JOINT_COLUMNS`, meanings in the module docstring) from segment orientations
    R (F, S, 3, 3), body -> lab."""
    Ri = isb_frames(model, R)
    specs = joint_specs(model)
    out = np.empty((R.shape[0], len(specs), 3))
    for k, s in enumerate(specs):
        rel = np.einsum("fji,fjk->fik", Ri[:, s.parent], Ri[:, s.child])
        if s.side < 0:
            rel = _mirror(rel)
        ang = cardan(rel, s.sequence)
        if s.sequence == "ZXY":
            ang = ang * np.array([s.flexion_sign, 1.0, 1.0])
        out[:, k] = ang
    return [s.name for s in specs], np.degrees(out)


def progression_frame(model: BodyModel, R: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(3, 3) the progression frame on ISB axes (columns: progression, up, right), lab frame."""
    root = model.names.index(model.root)
    ok = np.flatnonzero(np.isfinite(r[:, root]).all(axis=1))
    d = r[ok[-1], root] - r[ok[0], root] if ok.size else np.zeros(3)
    d = np.array([d[0], d[1], 0.0])
    if np.linalg.norm(d) < PROGRESSION_MIN_M:
        fwd = isb_frames(model, R)[:, root, :, 0]
        d = np.nanmean(fwd, axis=0) if np.isfinite(fwd).any() else np.array([1.0, 0.0, 0.0])
        d = np.array([d[0], d[1], 0.0])
    axis = int(np.argmax(np.abs(d[:2])))
    x = np.zeros(3)
    x[axis] = 1.0 if d[axis] >= 0 else -1.0
    y = np.array([0.0, 0.0, 1.0])
    return np.stack([x, y, np.cross(x, y)], axis=1)


def segment_angles(model: BodyModel, R: np.ndarray, r: np.ndarray
                   ) -> tuple[list[str], np.ndarray]:
    """Segment names and lab angles (F, S, 3) in degrees: tilt, obliquity, rotation relative to
    the progression frame (columns :data:`SEGMENT_COLUMNS`, meanings in the module docstring)."""
    P = progression_frame(model, R, r)
    Ri = isb_frames(model, R)
    rel = np.einsum("ji,fsjk->fsik", P, Ri)
    sides = np.array([side_of(s.name) for s in model.segments])
    rel = np.where((sides < 0)[None, :, None, None], _mirror(rel), rel)
    ang = cardan(rel, "ZXY") * np.array([-1.0, -1.0, 1.0])
    return model.names, np.degrees(ang)
