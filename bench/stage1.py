"""Benchmark (not a test): stage 1 on a 10,000-frame 14-segment trial, frames per second.

Run by ``make bench``. Reports the independent fit (the before state and baseline), the paper's
Algo_p with its iteration counts (15 self iterations x 10 weighting iterations, stopping early
where a frame has converged) and the exact stage 1, each on one core: the compiled kernels
(loaded once, before any timing, as a batch does) and their numpy reference.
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
from mocap_fit.fit.independent import independent_fit  # noqa: E402
from mocap_fit.fit.kinematics import com  # noqa: E402
from mocap_fit.fit.problem import build_problem  # noqa: E402
from mocap_fit.fit.stage1 import algo_p  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--algo-p-frames", type=int, default=2_000,
                    help="Algo_p is timed on this many frames (its cost is linear in frames)")
    args = ap.parse_args(argv)
    body, trial, R, r = long_trial(args.frames)
    warm = jit.warm_up(force=True)
    prob = build_problem(body.model, trial)
    ref = com(prob, r)
    valid = np.ones(trial.n_frames, dtype=bool)
    ind, t_ind = timed(independent_fit, prob)
    _, t_ind_np = timed(independent_fit, prob, backend="numpy")
    _, t_ex = timed(exact_stage1, prob, ref, valid, init=ind)
    _, t_ex_np = timed(exact_stage1, prob, ref, valid, init=ind, backend="numpy")
    _, t_free = timed(exact_stage1, prob, None, None, init=ind)
    n = min(args.algo_p_frames, args.frames)
    sub_body, sub_trial, _, sub_r = long_trial(n)
    sub = build_problem(sub_body.model, sub_trial)
    res, t_p = timed(algo_p, sub, com(sub, sub_r), np.ones(n, dtype=bool))
    print(f"machine: {machine()}")
    print(f"14 segments, {args.frames} frames, 1.5 mm marker noise; kernels: {jit.backend()} "
          f"(loaded in {warm:.2f} s before timing)")
    print(f"independent fit (q-method):          {args.frames / t_ind:10.0f} frames/s "
          f"(numpy reference {args.frames / t_ind_np:,.0f})")
    print(f"stage 1 exact (Newton, chain, P=0):  {args.frames / t_ex:10.0f} frames/s "
          f"(numpy reference {args.frames / t_ex_np:,.0f})")
    print(f"stage 1 exact, root free (pre-fit):  {args.frames / t_free:10.0f} frames/s")
    print(f"stage 1 Algo_p (paper, 15x10):       {n / t_p:10.0f} frames/s "
          f"(on {n} frames; self iterations per weighting step {res.iterations})")


if __name__ == "__main__":
    main()
