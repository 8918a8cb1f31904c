"""De Leva (1996) segment inertia parameters and the 14-segment body of Lee et al. (2011).

Source: P. de Leva, J. Biomech. 29(9), 1223-1230 (1996), Table 4, as transcribed in
``docs/deleva.md`` (tests check every number against that file).

Conventions: lengths in mm as in the paper (``length_mm``: mean segment length of the reference
subjects, female 1735 mm / 61.9 kg, male 1741 mm / 73.0 kg); ``mass`` in % of body mass; ``cm`` in
% of the segment length from the ORIGIN (first) landmark; radii of gyration in % of the segment
length. Axis reading (documented, see deleva.md): ``r_sag`` is the radius about the
antero-posterior (segment x) axis, ``r_trans`` about the medio-lateral (segment y) axis and
``r_long`` about the longitudinal (segment z) axis, as in Zatsiorsky's usage.
"""

from __future__ import annotations

from dataclasses import dataclass

REFERENCE_HEIGHT_MM = {"female": 1735.0, "male": 1741.0}
REFERENCE_MASS_KG = {"female": 61.9, "male": 73.0}


@dataclass(frozen=True)
class DeLevaRow:
    """One row of de Leva's Table 4 for one sex."""

    segment: str
    endpoints: tuple[str, str]
    length_mm: float
    mass: float
    cm: float
    r_sag: float
    r_trans: float
    r_long: float


# (endpoints, female values, male values): L, mass %, CM %, r_sag, r_trans, r_long
_TABLE = {
    "head": (("VERT", "MIDG"), (200.2, 6.68, 58.94, 33.0, 35.9, 31.8),
             (203.3, 6.94, 59.76, 36.2, 37.6, 31.2)),
    "trunk": (("SUPR", "MIDH"), (529.3, 42.57, 41.51, 35.7, 33.9, 17.1),
              (531.9, 43.46, 44.86, 37.2, 34.7, 19.1)),
    "upper_trunk": (("SUPR", "XYPH"), (142.5, 15.45, 20.77, 74.6, 50.2, 71.8),
                    (170.7, 15.96, 29.99, 71.6, 45.4, 65.9)),
    "mid_trunk": (("XYPH", "OMPH"), (205.3, 14.65, 45.12, 43.3, 35.4, 41.5),
                  (215.5, 16.33, 45.02, 48.2, 38.3, 46.8)),
    "lower_trunk": (("OMPH", "MIDH"), (181.5, 12.47, 49.20, 43.3, 40.2, 44.4),
                    (145.7, 11.17, 61.15, 61.5, 55.1, 58.7)),
    "upperarm": (("SJC", "EJC"), (275.1, 2.55, 57.54, 27.8, 26.0, 14.8),
                 (281.7, 2.71, 57.72, 28.5, 26.9, 15.8)),
    "forearm": (("EJC", "WJC"), (264.3, 1.38, 45.59, 26.1, 25.7, 9.4),
                (268.9, 1.62, 45.74, 27.6, 26.5, 12.1)),
    "hand": (("WJC", "MET3"), (78.0, 0.56, 74.74, 53.1, 45.4, 33.5),
             (86.2, 0.61, 79.00, 62.8, 51.3, 40.1)),
    "thigh": (("HJC", "KJC"), (368.5, 14.78, 36.12, 36.9, 36.4, 16.2),
              (422.2, 14.16, 40.95, 32.9, 32.9, 14.9)),
    "shank": (("KJC", "LMAL"), (432.3, 4.81, 44.16, 27.1, 26.7, 9.3),
              (434.0, 4.33, 44.59, 25.5, 24.9, 10.3)),
    "foot": (("HEEL", "TTIP"), (228.3, 1.29, 40.14, 29.9, 27.9, 13.9),
             (258.1, 1.37, 44.15, 25.7, 24.5, 12.4)),
    # Alternative endpoints (same masses as the main rows)
    "head_cerv": (("VERT", "CERV"), (243.7, 6.68, 48.41, 27.1, 29.5, 26.1),
                  (242.9, 6.94, 50.02, 30.3, 31.5, 26.1)),
    "trunk_cerv": (("CERV", "MIDH"), (614.8, 42.57, 49.64, 30.7, 29.2, 14.7),
                   (603.3, 43.46, 51.38, 32.8, 30.6, 16.9)),
    "trunk_mids": (("MIDS", "MIDH"), (497.9, 42.57, 37.82, 37.9, 36.1, 18.2),
                   (515.5, 43.46, 43.10, 38.4, 35.8, 19.7)),
    "upper_trunk_cerv": (("CERV", "XYPH"), (228.0, 15.45, 50.50, 46.6, 31.4, 44.9),
                         (242.1, 15.96, 50.66, 50.5, 32.0, 46.5)),
    "shank_ajc": (("KJC", "AJC"), (438.6, 4.81, 43.52, 26.7, 26.3, 9.2),
                  (440.3, 4.33, 43.95, 25.1, 24.6, 10.2)),
    "shank_sphy": (("KJC", "SPHY"), (426.0, 4.81, 44.81, 27.5, 27.1, 9.4),
                   (427.7, 4.33, 45.24, 25.8, 25.3, 10.5)),
}

DELEVA: dict[str, dict[str, DeLevaRow]] = {"female": {}, "male": {}}
for _name, (_ends, _f, _m) in _TABLE.items():
    for _sex, _vals in (("female", _f), ("male", _m)):
        DELEVA[_sex][_name] = DeLevaRow(_name, _ends, *_vals)


def row(name: str | list[str] | tuple[str, ...], sex: str) -> DeLevaRow:
    """The de Leva row ``name`` (e.g. "thigh", "shank_ajc", or "hat": :func:`hat`) for "male" or
    "female"; a list of consecutive rows (e.g. ["upper_trunk", "mid_trunk"]) gives their
    :func:`combined` row."""
    if isinstance(name, list | tuple):
        return combined(list(name), sex)
    if name == "hat":
        return hat(sex)
    return DELEVA[sex][name]


def hat(sex: str) -> DeLevaRow:
    """Head, arms and trunk as one segment along the trunk's SUPR–MIDH axis, standing with the
    arms hanging at the sides: its mass is the sum of the eight rows'; its CM, on that axis, is
    their mass-weighted mean with the head's CM above CERV (CERV above SUPR by the difference of
    de Leva's CERV–MIDH and SUPR–MIDH trunk lengths) and the arms' CMs below the shoulder, taken
    at SUPR's height; its radii of gyration add the parts' own inertias and the parallel-axis
    terms along the axis. The arms' lateral offset from the axis (about 0.2 m) is left out, so
    the sagittal and longitudinal radii are lower bounds (the long-axis inertia by about
    2 m_arm (0.2 m)²)."""
    d = DELEVA[sex]
    trunk, head = d["trunk"], d["head_cerv"]
    cerv_above = d["trunk_cerv"].length_mm - trunk.length_mm
    # (row, position of its CM below SUPR in mm, count)
    ua, fa, hd = d["upperarm"], d["forearm"], d["hand"]
    parts = [(trunk, trunk.cm / 100.0 * trunk.length_mm, 1),
             (head, -(cerv_above + (1.0 - head.cm / 100.0) * head.length_mm), 1),
             (ua, ua.cm / 100.0 * ua.length_mm, 2),
             (fa, ua.length_mm + fa.cm / 100.0 * fa.length_mm, 2),
             (hd, ua.length_mm + fa.length_mm + hd.cm / 100.0 * hd.length_mm, 2)]
    m = sum(r.mass * k for r, _, k in parts)
    cm = sum(r.mass * k * z for r, z, k in parts) / m
    length = trunk.length_mm

    def radius(attr: str, parallel: bool) -> float:
        inertia = sum(r.mass * k * ((getattr(r, attr) / 100.0 * r.length_mm) ** 2
                                    + ((z - cm) ** 2 if parallel else 0.0))
                      for r, z, k in parts)
        return 100.0 * (inertia / m) ** 0.5 / length

    return DeLevaRow("hat", ("SUPR", "MIDH"), length, m, 100.0 * cm / length,
                     radius("r_sag", True), radius("r_trans", True), radius("r_long", False))


def combined(names: list[str], sex: str) -> DeLevaRow:
    """One row for consecutive de Leva segments laid end to end along one axis (each row's end
    landmark the next one's origin, e.g. SUPR-XYPH and XYPH-OMPH): length and mass add up; the CM
    is the mass-weighted mean of the parts' CMs; the radii of gyration about the CM combine the
    parts' own inertias with the parallel-axis terms m d² (transverse axes only, the parts' CMs
    lying on the long axis)."""
    rows = [DELEVA[sex][n] for n in names]
    for a, b in zip(rows, rows[1:], strict=False):
        if a.endpoints[1] != b.endpoints[0]:
            raise ValueError(f"de Leva rows {a.segment} and {b.segment} are not consecutive")
    start, mass, cms = 0.0, [], []
    for r in rows:
        cms.append(start + r.cm / 100.0 * r.length_mm)
        mass.append(r.mass)
        start += r.length_mm
    length, m = start, sum(mass)
    cm = sum(mi * c for mi, c in zip(mass, cms, strict=True)) / m

    def radius(attr: str, parallel: bool) -> float:
        inertia = sum(mi * ((getattr(r, attr) / 100.0 * r.length_mm) ** 2
                            + ((c - cm) ** 2 if parallel else 0.0))
                      for mi, r, c in zip(mass, rows, cms, strict=True))
        return 100.0 * (inertia / m) ** 0.5 / length

    return DeLevaRow("+".join(names), (rows[0].endpoints[0], rows[-1].endpoints[1]), length, m,
                     100.0 * cm / length, radius("r_sag", True), radius("r_trans", True),
                     radius("r_long", False))


# ---------------------------------------------------------------------------------------------
# The 14-segment body of the paper. The trunk is the root; joints go parent -> child.

SEGMENTS = ("head", "trunk", "upperarm_l", "forearm_l", "hand_l", "thigh_l", "shank_l", "foot_l",
            "upperarm_r", "forearm_r", "hand_r", "thigh_r", "shank_r", "foot_r")

#: joint -> (parent segment, child segment)
JOINTS = {
    "neck": ("trunk", "head"),
    "shoulder_l": ("trunk", "upperarm_l"), "elbow_l": ("upperarm_l", "forearm_l"),
    "wrist_l": ("forearm_l", "hand_l"), "hip_l": ("trunk", "thigh_l"),
    "knee_l": ("thigh_l", "shank_l"), "ankle_l": ("shank_l", "foot_l"),
    "shoulder_r": ("trunk", "upperarm_r"), "elbow_r": ("upperarm_r", "forearm_r"),
    "wrist_r": ("forearm_r", "hand_r"), "hip_r": ("trunk", "thigh_r"),
    "knee_r": ("thigh_r", "shank_r"), "ankle_r": ("shank_r", "foot_r"),
}

#: segment -> the de Leva row giving its mass fraction
MASS_ROW = {s: s.split("_")[0] if s not in ("head", "trunk") else s for s in SEGMENTS}


def mass_fractions(sex: str) -> dict[str, float]:
    """Mass fraction of each of the 14 segments, normalised to sum to exactly 1.

    De Leva's percentages sum to 100.00 % (male) and 99.99 % (female); the normalisation spreads
    the rounding so that the segment masses add up to the body mass.
    """
    raw = {s: DELEVA[sex][MASS_ROW[s]].mass for s in SEGMENTS}
    total = sum(raw.values())
    return {s: v / total for s, v in raw.items()}
