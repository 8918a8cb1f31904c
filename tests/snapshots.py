"""Pinned calibrations: what each shipped marker-set configuration makes of a shared trial.

`calibration_figures` gives every segment's length and mass and every joint centre in both of its
segments; `tests/test_model.py` holds today's figures to those stored in
`tests/data/calibration_snapshot.json` (0.5 mm, 0.1 %). A change that is meant to move them
rewrites the file with ``python bench/readme_tables.py snapshot`` and says why in its commit.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

from conftest import C3D_DIR

SNAPSHOT = Path(__file__).resolve().parent / "data" / "calibration_snapshot.json"

# (configuration, calibration trial, keyword arguments of calibrate)
CASES = [
    ("pig_fullbody", "pycgm/Static_trial.c3d", {}),
    ("pig_fullbody", "btk/PiG_Calibration-FlatFoot-Full.c3d", {}),
    ("pig_fullbody15", "pycgm/Static_trial.c3d", {}),
    ("pig_fullbody15", "btk/PiG_Calibration-FlatFoot-Full.c3d", {}),
    ("pig_lowerbody", "btk/PiG_Calibration-FlatFoot-Full.c3d", {}),
    ("helen_hayes", "c3d-org/sample00/Sample_Jump2.c3d", {"sex": "male"}),
    ("cmu41", "cmu/85_12.c3d", {"mass": 70.0}),
]


def case_key(config: str, trial: str) -> str:
    return f"{config} {trial}"


def calibration_figures(config: str, trial: str, kwargs: dict) -> dict:
    """Lengths (mm), masses (kg) and joint centres (mm, in each segment's frame about its CM)."""
    from mocap_fit.io import load_trial
    from mocap_fit.model import calibrate

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = calibrate(load_trial(C3D_DIR / trial), config, **kwargs)
    def mm(v):
        return [round(1000.0 * float(x), 4) for x in v]

    return {
        "mass_kg": round(model.mass, 6), "height_m": round(model.height, 6),
        "segments": {s.name: {"length_mm": round(1000.0 * s.length, 4),
                              "mass_kg": round(s.mass, 6)} for s in model.segments},
        "joints": {j.name: {"in_parent_mm": mm(j.in_parent), "in_child_mm": mm(j.in_child)}
                   for j in model.joints},
    }


def write_snapshot() -> None:
    figures = {case_key(c, t): calibration_figures(c, t, kw) for c, t, kw in CASES}
    SNAPSHOT.write_text(json.dumps(figures, indent=1, sort_keys=True) + "\n")


def read_snapshot() -> dict:
    return json.loads(SNAPSHOT.read_text())
