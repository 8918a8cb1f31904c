"""The body model that the fit uses: segments, joints, markers; and its ``model.json`` format.

Conventions: every body coordinate is in metres in the segment's own frame, relative to the
segment's centre of mass (CM). A segment frame maps to the lab by ``x_lab = r_c + R x``. The
inertia tensor is about the segment CM, in the segment frame (kg m²).

``model.json``::

    {"format": "mocap-fit-model", "version": 1, "sex": "male", "mass_kg": 75.0,
     "height_m": 1.78,
     "segments": [{"name": "trunk", "parent": null, "mass_kg": 32.6,
                   "inertia_kg_m2": [[...], [...], [...]], "length_m": 0.53,
                   "markers": {"C7": [x, y, z], ...}}, ...],
     "joints": [{"name": "hip_l", "parent": "trunk", "child": "thigh_l",
                 "in_parent": [x, y, z], "in_child": [x, y, z]}, ...]}

Optional per-segment keys: ``"roll_reference"`` (a segment whose orientation fixes this segment's
roll about its long axis when its markers cannot, e.g. a hand with one marker) and
``"isb_axes"`` (the signed body axes that are the ISB anterior, superior and right axes, e.g.
``["-z", "x", "-y"]`` for the Plug-in Gait foot; default ``["x", "z", "-y"]``: see
:mod:`mocap_fit.fit.angles`). Optional top-level
keys: ``"config"`` (the marker-set configuration the model was calibrated with, a shipped name or a
path) and ``"measurements"`` (the subject measurements used, SI units): with them the fit can place
the configuration's joint centres in every frame of a trial, as Plug-in Gait does;
``"functional_joints"`` (joint -> the ``functional`` rule found from a range of motion, tried
before the configuration's own).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mocap_fit import validate
from mocap_fit.errors import InputError

FORMAT = "mocap-fit-model"
VERSION = 1


@dataclass
class Segment:
    name: str
    parent: str | None
    mass: float
    inertia: np.ndarray  # (3, 3) kg m^2, about the CM, segment frame
    length: float
    markers: dict[str, np.ndarray]  # label -> (3,) body coordinates, m, relative to the CM
    roll_reference: str | None = None
    isb_axes: tuple[str, str, str] | None = None  # body axes that are ISB X, Y, Z; None: default


@dataclass
class Joint:
    name: str
    parent: str
    child: str
    in_parent: np.ndarray  # (3,) L_ij: joint centre in the parent frame, relative to its CM
    in_child: np.ndarray  # (3,) L_ji


@dataclass(frozen=True)
class Note:
    """One note of how a model was made (``BodyModel.notes``): ``kind`` is "warning" (logged
    by the calibration and repeated in a fit's warnings), "functional" (a functional joint's
    centre or axis) or "info"; ``text`` says it."""

    kind: str
    text: str

    def __str__(self) -> str:
        return self.text


@dataclass
class BodyModel:
    """A multibody model: segments in a tree (one root), joints between them.

    Attributes
    ----------
    sex : "male" or "female"
    mass : float, kg
    height : float, m
    segments : list of Segment (root first is not required)
    joints : list of Joint
    notes : list of :class:`Note` (how the model was made; not part of the JSON contract)
    """

    sex: str
    mass: float
    height: float
    segments: list[Segment]
    joints: list[Joint]
    notes: list[Note] = field(default_factory=list)
    config: str | None = None  # the marker-set configuration of the calibration
    measurements: dict[str, float] = field(default_factory=dict)  # subject measurements, SI
    functional: dict[str, dict] = field(default_factory=dict)  # joint -> functional rule

    # -- lookups ------------------------------------------------------------------------------
    @property
    def names(self) -> list[str]:
        return [s.name for s in self.segments]

    def segment(self, name: str) -> Segment:
        for s in self.segments:
            if s.name == name:
                return s
        raise KeyError(name)

    @property
    def masses(self) -> np.ndarray:
        return np.array([s.mass for s in self.segments])

    @property
    def inertias(self) -> np.ndarray:
        return np.stack([s.inertia for s in self.segments])

    def marker_labels(self) -> list[str]:
        return [lab for s in self.segments for lab in s.markers]

    # -- JSON ---------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "format": FORMAT, "version": VERSION, "sex": self.sex, "mass_kg": self.mass,
            "height_m": self.height,
            "segments": [{
                "name": s.name, "parent": s.parent, "mass_kg": s.mass,
                "inertia_kg_m2": np.asarray(s.inertia).tolist(), "length_m": s.length,
                "markers": {k: np.asarray(v).tolist() for k, v in s.markers.items()},
                **({"roll_reference": s.roll_reference} if s.roll_reference else {}),
                **({"isb_axes": list(s.isb_axes)} if s.isb_axes else {}),
            } for s in self.segments],
            "joints": [{"name": j.name, "parent": j.parent, "child": j.child,
                        "in_parent": np.asarray(j.in_parent).tolist(),
                        "in_child": np.asarray(j.in_child).tolist()} for j in self.joints],
            **({"config": self.config} if self.config else {}),
            **({"measurements": {k: float(v) for k, v in self.measurements.items()}}
               if self.measurements else {}),
            **({"functional_joints": self.functional} if self.functional else {}),
        }

    def to_json(self, path: str | Path | None = None) -> str:
        """The model as JSON text; written atomically to ``path`` if given."""
        text = json.dumps(self.to_dict(), indent=2) + "\n"
        if path is not None:
            from mocap_fit.io.tables import atomic_write_text

            atomic_write_text(path, text)
        return text

    @classmethod
    def from_json(cls, source: str | Path) -> BodyModel:
        """Read a model from a ``model.json`` path (or JSON text); validates it."""
        label = source
        if isinstance(source, Path) or (isinstance(source, str) and not source.lstrip()
                                        .startswith("{")):
            path = Path(source)
            if not path.is_file():
                raise InputError(path, "no such model file")
            try:
                text = path.read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError) as exc:
                raise InputError(path, f"cannot be read ({exc})") from None
        else:
            text, label = source, "model.json"
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(label, f"not valid JSON ({exc.msg} at line {exc.lineno})") from None
        return cls.from_dict(d, label)

    @classmethod
    def from_dict(cls, d: dict, label="model.json") -> BodyModel:
        def need(obj, key, where):
            if not isinstance(obj, dict) or key not in obj:
                raise InputError(label, f"{where} lacks {key!r}")
            return obj[key]

        def vec(v, where, shape=(3,)):
            if isinstance(v, str | bytes | dict) or (isinstance(v, list) and any(
                    isinstance(x, bool | str) for x in np.ravel(np.array(v, dtype=object)))):
                raise InputError(label, f"{where} is not numeric")
            try:
                a = np.asarray(v, dtype=float)
            except (TypeError, ValueError):
                raise InputError(label, f"{where} is not numeric") from None
            if a.shape != shape or not np.isfinite(a).all():
                raise InputError(label, f"{where} must be a finite array of shape {shape}")
            if shape == (3,):
                lo, hi = validate.LIMITS["offset_m"][0]
                if not ((a >= lo) & (a <= hi)).all():
                    raise InputError(label, f"{where}: {a.tolist()} is beyond ±{hi:g} m")
            return a

        def name(v, where):
            if not isinstance(v, str) or not v.strip():
                raise InputError(label, f"{where} must be a non-empty name, not {v!r}")
            return v

        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise InputError(label, f"not a mocap-fit model (format must be {FORMAT!r})")
        if d.get("version") != VERSION:
            raise InputError(label, f"unsupported model version {d.get('version')!r}")
        sex = need(d, "sex", "the model")
        if sex not in ("male", "female"):
            raise InputError(label, f"sex must be 'male' or 'female', not {sex!r}")
        mass = validate.number(need(d, "mass_kg", "the model"), label, "mass_kg", "mass_kg")
        height = validate.number(need(d, "height_m", "the model"), label, "height_m",
                                 "height_m")
        segs_raw = need(d, "segments", "the model")
        if not isinstance(segs_raw, list) or not segs_raw:
            raise InputError(label, "segments must be a non-empty list of segments")
        segments = []
        for s in segs_raw:
            sname = name(need(s, "name", "a segment"), "a segment's name")
            m = validate.number(need(s, "mass_kg", f"segment {sname}"), label,
                                f"segment {sname} mass_kg", "segment_mass_kg")
            inertia = validate.inertia(vec(need(s, "inertia_kg_m2", f"segment {sname}"),
                                           f"segment {sname} inertia", (3, 3)), label,
                                       f"segment {sname} inertia_kg_m2")
            markers_raw = need(s, "markers", f"segment {sname}")
            if not isinstance(markers_raw, dict):
                raise InputError(label, f"segment {sname}: markers must be an object of "
                                        "label: [x, y, z]")
            markers = {name(k, f"segment {sname}: a marker label"):
                       vec(v, f"segment {sname} marker {k}") for k, v in markers_raw.items()}
            isb = s.get("isb_axes")
            if isb is not None:
                from mocap_fit.geometry.axes import axes_matrix

                try:
                    axes_matrix(isb)
                except (ValueError, TypeError) as exc:
                    raise InputError(label, f"segment {name}: isb_axes: {exc}") from None
                isb = tuple(isb)
            length = s.get("length_m", 0.0)
            length = 0.0 if length == 0 else validate.number(
                length, label, f"segment {sname} length_m", "length_m")
            segments.append(Segment(name=sname, parent=s.get("parent"), mass=m, inertia=inertia,
                                    length=length, markers=markers,
                                    roll_reference=s.get("roll_reference"), isb_axes=isb))
        if not any(sg.markers for sg in segments):
            raise InputError(label, "the model has no markers: nothing to fit it to")
        joints_raw = need(d, "joints", "the model")
        if not isinstance(joints_raw, list):
            raise InputError(label, "joints must be a list of joints")
        joints = [Joint(name=name(need(j, "name", "a joint"), "a joint's name"),
                        parent=name(need(j, "parent", "a joint"), f"joint {j.get('name')} parent"),
                        child=name(need(j, "child", "a joint"), f"joint {j.get('name')} child"),
                        in_parent=vec(need(j, "in_parent", "a joint"), f"joint {j.get('name')}"),
                        in_child=vec(need(j, "in_child", "a joint"), f"joint {j.get('name')}"))
                  for j in joints_raw]
        config = d.get("config")
        if config is not None and not isinstance(config, str):
            raise InputError(label, "config must be a configuration name or path")
        meas_raw = d.get("measurements", {})
        if not isinstance(meas_raw, dict):
            raise InputError(label, "measurements must be an object of name: value")
        measurements = {}
        for k, v in meas_raw.items():
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
                raise InputError(label, f"measurement {k} must be a finite number, not {v!r}")
            measurements[str(k)] = float(v)
        functional = d.get("functional_joints", {})
        if not isinstance(functional, dict) or not all(
                isinstance(r, dict) and r.get("rule") == "functional"
                and {"markers", "template", "centre"} <= set(r) for r in functional.values()):
            raise InputError(label, "functional_joints must map joints to functional rules")
        model = cls(sex=sex, mass=mass, height=height, segments=segments, joints=joints,
                    config=config, measurements=measurements, functional=functional)
        model.validate(label)
        return model

    def validate(self, label="model") -> None:
        """Check the tree: unique names, joints between known segments, one root, no cycle,
        each marker on one segment, and every segment reachable."""
        names = self.names
        if len(set(names)) != len(names):
            raise InputError(label, "segment names are not unique")
        known = set(names)
        children: dict[str, str] = {}
        for j in self.joints:
            for end in (j.parent, j.child):
                if end not in known:
                    raise InputError(label, f"joint {j.name} names an unknown segment {end!r}")
            if j.child in children:
                raise InputError(label, f"segment {j.child} has two parent joints")
            children[j.child] = j.parent
        roots = [n for n in names if n not in children]
        if len(roots) != 1:
            raise InputError(label, f"the joints must form one tree (roots: {roots})")
        for n in names:  # no cycles
            seen, cur = set(), n
            while cur in children:
                if cur in seen:
                    raise InputError(label, f"the joints form a cycle through {cur}")
                seen.add(cur)
                cur = children[cur]
        labels = self.marker_labels()
        if len(set(labels)) != len(labels):
            raise InputError(label, "a marker is declared on two segments")
        for s in self.segments:
            if s.roll_reference is not None and s.roll_reference not in known:
                raise InputError(label, f"segment {s.name}: unknown roll_reference")

    @property
    def root(self) -> str:
        children = {j.child for j in self.joints}
        return next(n for n in self.names if n not in children)
