"""The fitting problem as arrays: a body model matched to a trial's markers.

Conventions: segment order is the model's; arrays are (frames, segments, ...). Markers are padded
per segment to the largest marker count: ``body`` (S, K, 3) body coordinates relative to the CM,
``meas`` (F, S, K, 3) lab positions (NaN where missing or padding) and ``weight`` (F, S, K), 0
where missing or padding. Joints: ``parent``/``child`` indices (J,), ``l_parent``/``l_child``
(J, 3) the paper's L_ij and L_ji. ``joint_meas`` (F, J, 3), where the model's configuration can
place them, holds the joint centres given by its rules in every frame (Plug-in Gait's way of
locating a segment whose markers alone cannot); NaN where a rule's inputs are absent.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mocap_fit.errors import InputError
from mocap_fit.model.body import BodyModel
from mocap_fit.trial import Trial


@dataclass
class Problem:
    model: BodyModel
    names: list[str]
    masses: np.ndarray  # (S,)
    inertia: np.ndarray  # (S, 3, 3)
    body: np.ndarray  # (S, K, 3)
    meas: np.ndarray  # (F, S, K, 3)
    weight: np.ndarray  # (F, S, K)
    labels: list[list[str]]  # per segment
    parent: np.ndarray  # (J,)
    child: np.ndarray  # (J,)
    l_parent: np.ndarray  # (J, 3)
    l_child: np.ndarray  # (J, 3)
    joint_names: list[str]
    roll_ref: np.ndarray  # (S,) index of the roll-reference segment, -1 if none
    rate: float
    colours: list[np.ndarray]  # segment index sets of a two-colouring of the tree
    unused_markers: list[str]
    missing_markers: list[str]  # model markers the trial does not have
    joint_meas: np.ndarray | None = None  # (F, J, 3) rule-based joint centres, NaN if unknown
    # set-up derived from the arrays above and reused by the solvers (never the results)
    cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_frames(self) -> int:
        return self.meas.shape[0]

    @property
    def n_segments(self) -> int:
        return len(self.names)

    @property
    def total_mass(self) -> float:
        return float(self.masses.sum())


def incidence(prob: Problem, n_cols: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(J, n_cols) one-hot rows of each joint's parent and child segment (n_cols >= S)."""
    n_j = len(prob.parent)
    n_cols = prob.n_segments if n_cols is None else n_cols
    ip = np.zeros((n_j, n_cols))
    ic = np.zeros((n_j, n_cols))
    ip[np.arange(n_j), prob.parent] = 1.0
    ic[np.arange(n_j), prob.child] = 1.0
    return ip, ic


def segment_joint_points(prob: Problem, s: int) -> np.ndarray:
    """(n, 3) body coordinates of segment s's joint centres (as parent, then as child)."""
    ip, ic = incidence(prob)
    return np.array([prob.l_parent[j] for j in np.flatnonzero(ip[:, s])]
                    + [prob.l_child[j] for j in np.flatnonzero(ic[:, s])]).reshape(-1, 3)


def marker_patterns(prob: Problem) -> np.ndarray:
    """(F, S) int: each frame's pattern of valid markers per segment, as a bit mask (bit m set
    where marker m is valid), so that per-pattern work is done once, not per frame."""
    k = prob.weight.shape[-1]
    return (prob.weight > 0).astype(np.int64) @ (1 << np.arange(k, dtype=np.int64))


def pattern_mask(pat: int, k: int) -> np.ndarray:
    """(k,) bool: the valid markers of a pattern from :func:`marker_patterns`."""
    return ((int(pat) >> np.arange(k)) & 1).astype(bool)


def build_problem(model: BodyModel, trial: Trial, joint_meas: np.ndarray | None = None
                  ) -> Problem:
    """Match a model's markers to a trial (by label, or bare name of ``Subject:Marker``).

    ``joint_meas``: optional (F, J, 3) joint centres from the configuration's rules."""
    index = trial.index()
    names = model.names
    kmax = max(max((len(s.markers) for s in model.segments), default=1), 1)
    n_frames = trial.n_frames
    body = np.zeros((len(names), kmax, 3))
    meas = np.full((n_frames, len(names), kmax, 3), np.nan)
    labels = []
    missing = []
    for k, seg in enumerate(model.segments):
        labs = []
        for m, (lab, a) in enumerate(seg.markers.items()):
            body[k, m] = a
            if lab in index:
                meas[:, k, m] = trial.markers[:, index[lab]]
            else:
                missing.append(f"{lab} ({seg.name})")
            labs.append(lab)
        labels.append(labs)
    if missing and len(missing) == sum(len(s.markers) for s in model.segments):
        raise InputError(trial.source, "none of the model's markers is in the trial "
                                       f"(the model names e.g. {missing[0]})")
    weight = np.isfinite(meas).all(axis=-1).astype(float)
    if not weight.any():
        raise InputError(trial.source, "every sample of the model's markers is missing: "
                                       "nothing to fit")
    used = {index[lab] for labs in labels for lab in labs if lab in index}
    unused = [lab for i, lab in enumerate(trial.labels) if i not in used]
    pos = {n: i for i, n in enumerate(names)}
    parent = np.array([pos[j.parent] for j in model.joints], dtype=int)
    child = np.array([pos[j.child] for j in model.joints], dtype=int)
    roll = np.array([pos[s.roll_reference] if s.roll_reference else -1 for s in model.segments])
    # two-colouring of the tree by depth parity (neighbours always differ in colour)
    depth = {model.root: 0}
    pending = list(model.joints)
    while pending:
        for j in list(pending):
            if j.parent in depth:
                depth[j.child] = depth[j.parent] + 1
                pending.remove(j)
    colours = [np.array([i for i, n in enumerate(names) if depth[n] % 2 == c], dtype=int)
               for c in (0, 1)]
    prob = Problem(model=model, names=names, masses=model.masses, inertia=model.inertias,
                   body=body, meas=meas, weight=weight, labels=labels, parent=parent,
                   child=child, l_parent=np.stack([j.in_parent for j in model.joints]),
                   l_child=np.stack([j.in_child for j in model.joints]),
                   joint_names=[j.name for j in model.joints], roll_ref=roll, rate=trial.rate,
                   colours=colours, unused_markers=unused, missing_markers=missing,
                   joint_meas=joint_meas)
    return prob
