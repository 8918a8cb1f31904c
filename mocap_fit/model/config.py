"""Marker-set configurations (TOML, read with the standard library) and their landmark rules.

A configuration names, for each segment, its markers (required and optional), the landmarks that
bound it (for its length and de Leva CM), how its axes are built, and the rules that place joint
centres and other virtual points. The format is documented in ``configs/pig_fullbody.toml`` and in
the README. This module evaluates the rules on a trial, batched over frames: every landmark is a
(frames, 3) array in metres, NaN where its inputs are missing.

Rules
-----
- ``marker``: the first present of ``of``.
- ``midpoint`` / ``centroid``: mean of the points in ``of``.
- ``offset``: ``marker`` + d * unit(axis[1] - axis[0]), d = ``factor`` (default 1) times
  ``distance`` (a number in m, or a subject measurement), plus the marker radius when
  ``add_marker_radius``.
- ``chord`` (Plug-in Gait, Kadaba 1990): the joint centre P lies in the plane of the joint marker
  I (``marker``), the proximal joint centre J (``proximal``) and the wand marker K (``plane``), at
  distance (width + marker diameter) / 2 from I, with (J - P) ⟂ (I - P), on the side of the line
  IJ away from K. With ``plane_normal = [A, B]`` in place of ``plane``, K is I + unit((A - I) x
  (B - I)): Plug-in Gait's elbow, whose centre lies off the plane of the shoulder centre, the
  elbow marker and the wrist (the arm's plane), along the flexion axis normal to it; NaN where
  the limb is within ``min_angle_deg`` (15) of straight, where that plane is lost.
- ``normal_offset``: ``marker`` + d * unit((a1 - a0) x (b1 - b0)) for ``normal_of = [[a0, a1],
  [b0, b1]]``, d as for ``offset``: Plug-in Gait's wrist centre, offset from the wrist bar's
  midpoint normal to the bar and to the forearm's axis by (wrist width + marker diameter) / 2.
- ``davis`` (Davis 1991, as in Plug-in Gait) and ``harrington`` (Harrington 2007; the full form
  with leg length, else the pelvis-width-only form of pyCGM2 / Sangeux 2015): hip joint centres
  from the ASISs ``asis = [left, right]`` and the PSIS midpoint ``psis`` (formulas in
  deleva.md).
- ``extend``: from ``from`` through ``toward``, at the de Leva length of row ``deleva`` scaled by
  the subject's height (used for the vertex of the head).
- ``functional``: a centre found from a range of motion (:mod:`mocap_fit.model.functional`): the
  rigid fit of ``markers`` to their ``template`` (m, a local frame) carries ``centre`` (m, same
  frame) into the trial; made by ``mocap-fit calibrate --functional``, not written by hand.
- ``normal``: ``origin`` + unit((a - p) x (b - p)) with p = ``plane_origin`` (default
  ``origin``): a point 1 m off ``origin`` along the normal of the plane (p, a, b) (the foot's
  lateral axis, from points rigid in the foot; the pelvis's superior axis through the hips).
"""

from __future__ import annotations

import functools
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mocap_fit.errors import InputError
from mocap_fit.model import deleva
from mocap_fit.trial import Trial

DEFAULT_CONFIG = "pig_fullbody"


def shipped_configs() -> dict[str, str]:
    """The shipped configurations, name -> TOML text, read as package data
    (``mocap_fit.configs``: the checkout's ``configs/``, installed with the wheel)."""
    from importlib.resources import files

    try:
        root = files("mocap_fit.configs")
    except ModuleNotFoundError:  # run from a source tree that was never installed
        root = Path(__file__).resolve().parents[2] / "configs"
    return {e.name[:-5]: e.read_text(encoding="utf-8") for e in sorted(
        root.iterdir(), key=lambda e: e.name) if e.name.endswith(".toml")}


@dataclass
class SegmentSpec:
    name: str
    markers: list  # names or alias lists
    optional: list
    origin: str | None
    end: str | None
    axes: dict
    deleva: str | tuple[str, ...] | None = None  # a row, or consecutive rows combined
    mass_kg: float | None = None
    mass_percent: float | None = None  # % of body mass (mass_percent, or 100 × mass_fraction)
    cm: float | None = None  # fraction of the length from origin
    radii: tuple[float, float, float] | None = None  # r_sag, r_trans, r_long (fractions)
    roll_reference: str | None = None
    isb_axes: tuple[str, str, str] | None = None  # body axes that are ISB X, Y, Z (see angles)


@dataclass
class Config:
    name: str
    path: Path | None
    points: dict[str, list[dict]]
    joints: dict[str, list[dict]]
    segments: dict[str, SegmentSpec]
    topology: dict[str, tuple[str, str]]
    defaults: dict[str, float] = field(default_factory=dict)
    root: str = "trunk"
    ident: str | None = None  # how to load it again: a shipped name, or the file's path
    gravity: float | None = None  # local g, m/s² (top-level ``gravity``), else the default
    # the marker-outlier thresholds (``[outliers]``; checked by mocap_fit.fit.outliers)
    outliers: dict = field(default_factory=dict)
    # top-level ``functional = "self"``: without --functional, the trial a model is calibrated
    # from (the fitted one, for a fit) is its own range of motion (a marker set recorded
    # without a static and without the subject's widths, as the CMU database's)
    functional: str | None = None


#: rule -> its required keys (a missing one is an error naming the rule's place and the key)
RULE_KEYS = {"marker": ("of",), "midpoint": ("of",), "centroid": ("of",),
             "offset": ("marker", "axis", "distance"),
             "normal_offset": ("marker", "normal_of", "distance"),
             "chord": ("marker", "proximal", "width"),
             "davis": ("side", "asis", "psis"), "harrington": ("side", "asis", "psis"),
             "extend": ("from", "toward", "deleva"), "normal": ("origin", "a", "b"),
             "functional": ("markers", "template", "centre")}


def _rules(value, where, path) -> list[dict]:
    rules = value if isinstance(value, list) else [value]
    for r in rules:
        if not isinstance(r, dict) or "rule" not in r:
            raise InputError(path, f"{where}: every rule needs a 'rule' key")
        if r["rule"] not in RULES:
            raise InputError(path, f"{where}: unknown rule {r['rule']!r} "
                                   f"(known: {', '.join(sorted(RULES))})")
        missing = [k for k in RULE_KEYS[r["rule"]] if k not in r]
        if r["rule"] == "chord" and "plane" not in r and "plane_normal" not in r:
            missing.append("plane")
        if missing:
            raise InputError(path, f"{where}: rule {r['rule']} needs "
                                   + ", ".join(map(repr, missing)))
        if r["rule"] in ("davis", "harrington"):
            if r["side"] not in ("left", "right"):
                raise InputError(path, f"{where}: side must be 'left' or 'right', "
                                       f"not {r['side']!r}")
            if not (isinstance(r["asis"], list) and len(r["asis"]) == 2):
                raise InputError(path, f"{where}: asis must be [left ASIS, right ASIS]")
    return rules


def _parse_toml(text: str) -> dict:
    """The TOML document, parsed once per text (a batch fits many trials with one
    configuration); a deep copy, so that no caller shares the cached one."""
    import copy

    return copy.deepcopy(_parse_toml_cached(text))


@functools.lru_cache(maxsize=16)
def _parse_toml_cached(text: str) -> dict:
    return tomllib.loads(text)


def load_config(name_or_path: str | Path | None = None) -> Config:
    """Read a configuration by a shipped name (``configs/NAME.toml``, see
    :func:`shipped_configs`) or by the path of a TOML file."""
    if name_or_path is None:
        name_or_path = DEFAULT_CONFIG
    path = Path(name_or_path)
    ident = str(path.resolve())
    if not path.suffix and not path.exists():
        shipped = shipped_configs()
        if str(name_or_path) not in shipped:
            raise InputError(f"--config {name_or_path}", "no such configuration (neither a "
                             f"shipped one: {', '.join(shipped)}; nor a file)")
        ident = str(name_or_path)
        path = Path(f"{name_or_path}.toml")
        text = shipped[ident]
    else:
        if not path.is_file():
            raise InputError(path, "no such configuration file")
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError as exc:
            raise InputError(path, f"not a valid TOML configuration ({exc})") from None
    try:
        data = _parse_toml(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, "not a valid TOML configuration ("
                         + " ".join(str(exc).split()) + ")") from None
    segs = {}
    for sname, s in data.get("segments", {}).items():
        if "deleva" in s:
            rows = s["deleva"] if isinstance(s["deleva"], list) else [s["deleva"]]
            bad = [r for r in rows if not isinstance(r, str)
                   or (r not in deleva.DELEVA["male"] and r != "hat")]
            if bad or not rows:
                raise InputError(path, f"segment {sname}: unknown de Leva row {bad or rows!r}")
            if len(rows) > 1:
                try:
                    deleva.combined(rows, "male")
                except ValueError as exc:
                    raise InputError(path, f"segment {sname}: deleva: {exc}") from None
        if "deleva" not in s and not {"mass_kg", "mass_fraction", "mass_percent"} & set(s):
            raise InputError(path, f"segment {sname}: needs 'deleva', 'mass_kg', "
                                   "'mass_percent' or 'mass_fraction'")
        for key in ("mass_kg", "mass_fraction", "mass_percent"):
            if key in s:
                v = s[key]
                if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0:
                    raise InputError(path, f"segment {sname}: {key} must be a positive number, "
                                           f"not {v!r}")
        if "mass_fraction" in s and not s["mass_fraction"] < 1:
            raise InputError(path, f"segment {sname}: mass_fraction must be below 1 "
                                   f"(give {s['mass_fraction']} as mass_percent)")
        given = [k for k in ("mass_fraction", "mass_percent", "mass_kg") if k in s]
        if len(given) > 1:
            raise InputError(path, f"segment {sname}: give one of {', '.join(given)}")
        if "mass_percent" in s:
            mass_percent = float(s["mass_percent"])
        elif "mass_fraction" in s:
            mass_percent = 100.0 * float(s["mass_fraction"])
        else:
            mass_percent = None
        axes = s.get("axes", {})
        if not (isinstance(axes.get("z"), list) and isinstance(axes.get("y"), list)):
            raise InputError(path, f"segment {sname}: axes need z = [from, to] and y = [from, to]")
        segs[sname] = SegmentSpec(
            name=sname, markers=list(s.get("markers", [])), optional=list(s.get("optional", [])),
            origin=s.get("origin"), end=s.get("end"), axes=axes,
            deleva=tuple(s["deleva"]) if isinstance(s.get("deleva"), list) else s.get("deleva"),
            mass_kg=s.get("mass_kg"), mass_percent=mass_percent, cm=s.get("cm"),
            radii=tuple(s["radii"]) if "radii" in s else None,
            roll_reference=s.get("roll_reference"),
            isb_axes=_isb_axes(s.get("isb_axes"), f"segment {sname}: isb_axes", path))
    topo_raw = data.get("topology", {})
    topology = ({k: tuple(v) for k, v in topo_raw.items()} if topo_raw
                else {k: v for k, v in deleva.JOINTS.items()})
    for j, (p, c) in topology.items():
        if p not in segs or c not in segs:
            raise InputError(path, f"joint {j} connects unknown segments {p!r}, {c!r}")
    joints = {k: _rules(v, f"joint {k}", path) for k, v in data.get("joints", {}).items()}
    for j in topology:
        if j not in joints:
            raise InputError(path, f"joint {j} has no rule")
    children = {c for _, c in topology.values()}
    roots = [s for s in segs if s not in children]
    if len(roots) != 1:
        raise InputError(path, f"the segments must form one tree (roots: {roots})")
    return Config(name=data.get("name", path.stem), path=path,
                  points={k: _rules(v, f"point {k}", path)
                          for k, v in data.get("points", {}).items()},
                  joints=joints, segments=segs, topology=topology,
                  defaults=_defaults(data.get("defaults", {}), path),
                  root=roots[0], ident=ident, gravity=_gravity_value(data, path),
                  outliers=_table(data, "outliers", path),
                  functional=_functional_value(data, path))


def with_joint_rules(config: Config, rules: dict[str, dict]) -> Config:
    """A copy of the configuration with ``rules`` (joint -> rule) tried first for their joints."""
    from dataclasses import replace

    joints = {j: ([rules[j]] + list(rs)) if j in rules else list(rs)
              for j, rs in config.joints.items()}
    return replace(config, joints=joints)


def missing_markers(config: Config, present: set[str]) -> list[str]:
    """The configuration's required markers (segments' ``markers``) absent from ``present``
    (an alias list counts as present when any of its names is), as "A" or "A|B"."""
    out = []
    for spec in config.segments.values():
        for m in spec.markers:
            alts = m if isinstance(m, list) else [m]
            if not any(a in present for a in alts):
                out.append("|".join(alts))
    return out


def rank_configs(present: set[str]) -> list[tuple[str, list[str]]]:
    """Every shipped configuration with the required markers a trial lacks, best first (fewest
    missing; among the complete ones, the one using most of the trial's markers)."""
    rows = []
    for name in shipped_configs():
        cfg = load_config(name)
        used = sum(1 for sp in cfg.segments.values() for m in sp.markers + sp.optional
                   if any(a in present for a in (m if isinstance(m, list) else [m])))
        rows.append((len(missing_markers(cfg, present)), -used, name,
                     missing_markers(cfg, present)))
    return [(name, miss) for _, _, name, miss in sorted(rows)]


def _defaults(values, path) -> dict[str, float]:
    """The ``[defaults]`` subject measurements, checked as the file's would be."""
    from mocap_fit import validate

    if not isinstance(values, dict):
        raise InputError(path, "[defaults] must be a table of NAME = value")
    return validate.subject(values, f"{path} [defaults]")


def _isb_axes(value, where, path) -> tuple[str, str, str] | None:
    """``isb_axes = ["x", "z", "-y"]``: the segment's body axes (signed) that are the ISB X
    (anterior), Y (superior) and Z (right) axes; None for the default."""
    if value is None:
        return None
    from mocap_fit.geometry.axes import axes_matrix

    try:
        axes_matrix(value)
    except ValueError as exc:
        raise InputError(path, f"{where}: {exc}") from None
    return tuple(value)


def _table(data: dict, key: str, path) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise InputError(path, f"[{key}] must be a table of key = value lines")
    return dict(value)


def _functional_value(data: dict, path) -> str | None:
    value = data.get("functional")
    if value is None:
        return None
    if value != "self":
        raise InputError(path, f"functional: must be \"self\" (the calibration trial is its own "
                               f"range of motion), not {value!r}")
    return value


def _gravity_value(data: dict, path) -> float | None:
    g = data.get("gravity")
    if g is None:
        return None
    from mocap_fit import validate

    return validate.number(g, path, "gravity (a local g, m/s²)", "gravity_m_s2")


# ---------------------------------------------------------------------------------------------
# Rule evaluation


class _Missing(Exception):
    """A rule cannot be applied (a marker or measurement is absent)."""


def _unit(v: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


class Landmarks:
    """Evaluates landmark names on a trial (memoised): markers, points and joint centres.

    Parameters
    ----------
    trial : Trial
    config : Config
    subject : dict
        Subject measurements in SI units (``LeftKneeWidth``, ``MarkerDiameter``, ``Height``, ...).
    sex : str
    """

    def __init__(self, trial: Trial, config: Config, subject: dict, sex: str = "male"):
        self.trial = trial
        self.config = config
        self.subject = subject
        self.sex = sex
        self.index = trial.index()
        self.cache: dict[str, np.ndarray] = {}
        self.used_rule: dict[str, str] = {}
        self._stack: list[str] = []

    def has_marker(self, name: str) -> bool:
        i = self.index.get(name)
        return i is not None and bool(np.isfinite(self.trial.markers[:, i, 0]).any())

    def resolve_name(self, name) -> str:
        """A name, or the first present of an alias list."""
        if isinstance(name, list):
            for n in name:
                if self.has_marker(n) or n in self.config.points or n in self.config.joints:
                    return n
            raise _Missing(" or ".join(name))
        return name

    def measure(self, key: str) -> float:
        if key in self.subject:
            return float(self.subject[key])
        if key in self.config.defaults:
            return float(self.config.defaults[key])
        raise _Missing(key)

    def get(self, name) -> np.ndarray:
        name = self.resolve_name(name)
        if name in self.cache:
            return self.cache[name]
        if name in self._stack:
            raise InputError(self.config.path, f"landmark {name} depends on itself")
        if name in self.config.joints or name in self.config.points:
            rules = self.config.joints.get(name) or self.config.points[name]
            self._stack.append(name)
            try:
                missing = []
                value = None
                for rule in rules:
                    try:
                        v = RULES[rule["rule"]](self, rule)
                    except _Missing as exc:
                        missing.append(str(exc))
                        continue
                    if value is None:
                        value = v
                        self.used_rule[name] = rule["rule"]
                    else:  # frames the earlier rules leave undefined
                        gap = ~np.isfinite(value).all(axis=-1)
                        value = np.where(gap[..., None], v, value)
                    if np.isfinite(value).all(axis=-1).all():
                        break
                if value is None:
                    alts = list(dict.fromkeys(missing))
                    raise _Missing(f"{name} (needs {' or '.join(alts)})")
            finally:
                self._stack.pop()
        elif self.has_marker(name):
            value = self.trial.markers[:, self.index[name]]
        else:
            raise _Missing(name)
        self.cache[name] = value
        return value


def _rule_marker(lm: Landmarks, r):
    names = r["of"]
    for n in names:
        if lm.has_marker(n):
            return lm.trial.markers[:, lm.index[n]]
    raise _Missing(" or ".join(names))


def _rule_mean(lm: Landmarks, r):
    pts = [lm.get(n) for n in r["of"]]
    return np.mean(pts, axis=0)


def _distance(lm: Landmarks, r) -> float:
    d = r["distance"]
    dist = (float(d) if isinstance(d, int | float) else lm.measure(d)) * float(r.get("factor", 1))
    if r.get("add_marker_radius"):
        dist += 0.5 * lm.measure("MarkerDiameter")
    return dist


def _rule_offset(lm: Landmarks, r):
    base = lm.get(r["marker"])
    a, b = (lm.get(n) for n in r["axis"])
    return base + _distance(lm, r) * _unit(b - a)


def _rule_normal_offset(lm: Landmarks, r):
    base = lm.get(r["marker"])
    (a0, a1), (b0, b1) = r["normal_of"]
    n = np.cross(lm.get(a1) - lm.get(a0), lm.get(b1) - lm.get(b0))
    return base + _distance(lm, r) * _unit(n)


def chord(i: np.ndarray, j: np.ndarray, k: np.ndarray, dist: float) -> np.ndarray:
    """The chord rule: P in plane (I, J, K), |P - I| = dist, (J - P) ⟂ (I - P), away from K."""
    ij = j - i
    d = np.linalg.norm(ij, axis=-1, keepdims=True)
    u = ij / d
    ik = k - i
    v = ik - np.sum(ik * u, axis=-1, keepdims=True) * u
    v = -_unit(v)
    cos_a = np.clip(dist / d, -1.0, 1.0)
    sin_a = np.sqrt(1.0 - cos_a**2)
    return i + dist * (cos_a * u + sin_a * v)


def _rule_chord(lm: Landmarks, r):
    i = lm.get(r["marker"])
    if "plane_normal" in r:
        a, b = (lm.get(n) for n in r["plane_normal"])
        n = np.cross(a - i, b - i)
        # the plane is lost as the limb straightens: no centre within 15° of straight
        sin_ab = np.linalg.norm(n, axis=-1) / (np.linalg.norm(a - i, axis=-1)
                                               * np.linalg.norm(b - i, axis=-1))
        k = i + _unit(n)
        k[~(sin_ab >= np.sin(np.radians(float(r.get("min_angle_deg", 15.0)))))] = np.nan
    else:
        k = lm.get(r["plane"])
    width = lm.measure(r["width"])
    j = lm.get(r["proximal"])
    return chord(i, j, k, 0.5 * (width + lm.measure("MarkerDiameter")))


def _pelvis(lm: Landmarks, r):
    """The rule's left and right ASIS (``asis = [L, R]``), their midpoint and the PSIS midpoint
    (``psis``), named in the configuration."""
    lasi, rasi = lm.get(r["asis"][0]), lm.get(r["asis"][1])
    mpsi = lm.get(r["psis"])
    masi = 0.5 * (lasi + rasi)
    return lasi, rasi, masi, mpsi


def _rule_davis(lm: Landmarks, r):
    side = r["side"]
    pre = "Left" if side == "left" else "Right"
    ll = lm.measure(f"{pre}LegLength") * 1000.0
    lasi, rasi, masi, mpsi = _pelvis(lm, r)
    y = _unit(lasi - rasi)
    x = masi - mpsi
    x = _unit(x - np.sum(x * y, axis=-1, keepdims=True) * y)
    z = np.cross(x, y)
    iad = np.linalg.norm(lasi - rasi, axis=-1) * 1000.0
    try:
        atd = lm.measure(f"{pre}AsisTrocanterDistance") * 1000.0
    except _Missing:
        atd = 0.1288 * ll - 48.56
    rm = 0.5 * lm.measure("MarkerDiameter") * 1000.0
    c = 0.115 * ll - 15.3
    theta, beta = 0.5, 0.314
    hx = c * np.cos(theta) * np.sin(beta) - (atd + rm) * np.cos(beta)
    hy = (1.0 if side == "left" else -1.0) * (iad / 2.0 - c * np.sin(theta))
    hz = -c * np.cos(theta) * np.cos(beta) - (atd + rm) * np.sin(beta)
    return masi + 1e-3 * (hx * x + hy[..., None] * y + hz * z)


def _rule_harrington(lm: Landmarks, r):
    side = r["side"]
    lasi, rasi, masi, mpsi = _pelvis(lm, r)
    zr = _unit(rasi - lasi)  # lateral, + right
    x = masi - mpsi
    x = _unit(x - np.sum(x * zr, axis=-1, keepdims=True) * zr)
    y = np.cross(zr, x)  # superior
    pw = np.linalg.norm(rasi - lasi, axis=-1) * 1000.0
    pd = np.linalg.norm(masi - mpsi, axis=-1) * 1000.0
    sgn = 1.0 if side == "right" else -1.0
    pre = "Left" if side == "left" else "Right"
    try:
        ll = lm.measure(f"{pre}LegLength") * 1000.0
        hx = -0.24 * pd - 9.9
        hy = -0.16 * pw - 0.04 * ll - 7.1
        hz = sgn * (0.28 * pd + 0.16 * pw + 7.9)
    except _Missing:
        hx = -0.138 * pw - 10.4
        hy = -0.305 * pw - 10.9
        hz = sgn * (0.33 * pw + 7.3)
    return masi + 1e-3 * (hx[..., None] * x + hy[..., None] * y + hz[..., None] * zr)


def _rule_normal(lm: Landmarks, r):
    o = lm.get(r["origin"])
    p = lm.get(r["plane_origin"]) if "plane_origin" in r else o
    a = lm.get(r["a"]) - p
    b = lm.get(r["b"]) - p
    return o + _unit(np.cross(a, b))


def _rule_extend(lm: Landmarks, r):
    a = lm.get(r["from"])
    b = lm.get(r["toward"])
    row = deleva.row(r["deleva"], lm.sex)
    length = row.length_mm / deleva.REFERENCE_HEIGHT_MM[lm.sex] * lm.measure("Height")
    return a + length * _unit(b - a)


def _rule_functional(lm: Landmarks, r):
    from mocap_fit.model.functional import rule_points

    pts = np.stack([lm.get(m) for m in r["markers"]], axis=1)
    return rule_points(pts, r)


RULES = {"marker": _rule_marker, "midpoint": _rule_mean, "centroid": _rule_mean,
         "offset": _rule_offset, "normal_offset": _rule_normal_offset, "chord": _rule_chord,
         "davis": _rule_davis,
         "harrington": _rule_harrington, "extend": _rule_extend, "normal": _rule_normal,
         "functional": _rule_functional}


def joint_centres(trial: Trial, config: Config, joints: list[str], subject: dict,
                  sex: str = "male") -> np.ndarray:
    """(frames, J, 3) joint centres of a trial by the configuration's rules, m; NaN for a joint
    whose rule inputs are absent (in that frame, or in the whole trial)."""
    lm = Landmarks(trial, config, subject, sex)
    out = np.full((trial.n_frames, len(joints), 3), np.nan)
    for j, name in enumerate(joints):
        if name not in config.joints:
            continue
        try:
            out[:, j] = lm.get(name)
        except _Missing:
            continue
    return out


def segment_axes(lm: Landmarks, spec: SegmentSpec) -> np.ndarray:
    """(frames, 3, 3) rotation of the segment's anatomical frame (columns x, y, z), body->lab."""
    z = _unit(lm.get(spec.axes["z"][1]) - lm.get(spec.axes["z"][0]))
    y = lm.get(spec.axes["y"][1]) - lm.get(spec.axes["y"][0])
    y = _unit(y - np.sum(y * z, axis=-1, keepdims=True) * z)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)
