"""Benchmark (not a test): the trajectory smoother (``--smooth auto``, issue 17) against the
exact stage 1 on the real trials of ``tests/data/c3d``, inside the whole fit.

Run by ``make bench`` (skipped without the test corpus). Each trial is fitted ``--repeat`` times in
one process (one BLAS thread, set by ``common``) with ``smooth="auto"``; the table gives the
fastest stage 1 and the fastest smoother of those runs (``FitResult.step_s``) and their ratio.
Issue 17's target is a smoother at most twice the exact stage 1. Where stage 1 converges in few
iterations a frame (the btk walk) it is cheapest, and the ratio highest.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
from common import machine  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
C3D = ROOT / "tests" / "data" / "c3d"
sys.path.insert(0, str(ROOT / "tests"))
from test_real_trials import TENNIS_SUBJECT  # noqa: E402

TRIALS = {  # name: (trial, keyword arguments of fit_trial)
    "pyCGM walk": ("pycgm/Movement_trial.c3d", {"static": C3D / "pycgm/Static_trial.c3d"}),
    "btk walk": ("btk/PiG_Motion-FlatFoot-Full.c3d",
                 {"static": C3D / "btk/PiG_Calibration-FlatFoot-Full.c3d"}),
    "tennis serve": ("kineticstoolkit/kinematics_tennis_serve.c3d",
                     {"mass": 75.0, "height": 1.8, "subject": TENNIS_SUBJECT}),
    "Sample_Jump2": ("c3d-org/sample00/Sample_Jump2.c3d", {"config": "helen_hayes"}),
    # 37 s of breakdance, no plates, 49 flights found from the markers (issue 29): two runs
    "CMU 85_12": ("cmu/85_12.c3d", {"config": "cmu41", "mass": 70.0}),
}
REPEAT = {"CMU 85_12": 2}  # runs at most, for the long trials


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=8)
    args = ap.parse_args(argv)
    if not (C3D / "MANIFEST.md").exists():
        print(f"skipped: the test C3D corpus is missing at {C3D}")
        return
    from mocap_fit import jit
    from mocap_fit.pipeline import fit_trial

    jit.warm_up()
    print(f"Machine: {machine()}")
    print("| trial | frames | exact stage 1 (ms) | smoother (ms) | smoother / stage 1 | "
          "iterations | whole fit (s) |")
    print("|---|---|---|---|---|---|---|")
    for name, (trial, kw) in TRIALS.items():
        t1 = ts = tw = float("inf")
        for _ in range(min(args.repeat, REPEAT.get(name, args.repeat))):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = fit_trial(C3D / trial, sex="male", smooth="auto", **kw)
            t1 = min(t1, res.step_s["stage1"])
            ts = min(ts, res.step_s["smoother"])
            tw = min(tw, res.runtime_s)
        print(f"| {name} | {res.problem.n_frames:,} | {t1 * 1e3:.1f} | {ts * 1e3:.1f} | "
              f"{ts / t1:.2f} | {res.smoothing['iterations']} | {tw:.2f} |")


if __name__ == "__main__":
    main()
