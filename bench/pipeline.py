"""Benchmark (not a test): stage 2 and the whole pipeline, frames per second, one core.

The whole pipeline is ``fit_trial`` with a given model (no calibration, no file output): the
independent fit, stage 1, the differentiator, stage 2 and the before-state velocities.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from common import long_trial, machine, timed  # noqa: E402, I001  (sets one BLAS thread first)

import numpy as np  # noqa: E402

from mocap_fit import jit  # noqa: E402
from mocap_fit.fit.exact1 import exact_stage1  # noqa: E402
from mocap_fit.fit.kinematics import com  # noqa: E402
from mocap_fit.fit.problem import build_problem  # noqa: E402
from mocap_fit.geometry.quaternion import quat_to_matrix  # noqa: E402
from mocap_fit.fit.reference import Reference  # noqa: E402
from mocap_fit.fit.stage2 import (algo_v, differentiate, exact_stage2,  # noqa: E402
                                  momentum_reference)
from mocap_fit.pipeline import fit_trial  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--paper-frames", type=int, default=500)
    args = ap.parse_args(argv)
    body, trial, R, r = long_trial(args.frames)
    jit.warm_up()  # the compiled kernels, loaded before any timing
    prob = build_problem(body.model, trial)
    ref_com = com(prob, r)
    valid = np.ones(trial.n_frames, dtype=bool)
    n = min(args.paper_frames, args.frames)
    s1 = exact_stage1(prob, ref_com, valid)
    (w, v), t_diff = timed(differentiate, s1.q, s1.r, trial.rate)
    Rm = quat_to_matrix(s1.q)
    ref = Reference(com=ref_com, vel=np.gradient(ref_com, 1 / trial.rate, axis=0), valid=valid,
                    phases=[], source="flight")
    mref = momentum_reference(prob, ref, Rm, s1.r, w, v, trial.rate)
    _, t_s2 = timed(exact_stage2, prob, Rm, s1.r, w, v, mref)
    _, t_s2_np = timed(exact_stage2, prob, Rm, s1.r, w, v, mref, backend="numpy")
    sl = slice(0, n)
    sub_ref = type(mref)(L=mref.L[sl], H=mref.H[sl], valid=mref.valid[sl], notes=[])
    _, t_v = timed(algo_v, prob, Rm[sl], s1.r[sl], w[sl], v[sl], sub_ref)
    _, t_all = timed(fit_trial, trial, model=body.model, method="exact", phases="none")
    sub_body, sub_trial, _, _ = long_trial(n)
    _, t_paper = timed(fit_trial, sub_trial, model=sub_body.model, method="paper",
                       phases="none")
    print(f"machine: {machine()}")
    print(f"14 segments, {args.frames} frames")
    print(f"differentiator (Savitzky-Golay):  {args.frames / t_diff:10.0f} frames/s")
    print(f"stage 2 exact (KKT, Schur):       {args.frames / t_s2:10.0f} frames/s "
          f"(numpy reference {args.frames / t_s2_np:,.0f})")
    print(f"stage 2 Algo_v (paper, 15x10):    {n / t_v:10.0f} frames/s (on {n} frames)")
    print(f"whole pipeline, exact:            {args.frames / t_all:10.0f} frames/s")
    print(f"whole pipeline, paper:            {n / t_paper:10.0f} frames/s (on {n} frames)")


if __name__ == "__main__":
    main()
