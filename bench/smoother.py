"""Benchmark (not a test): the trajectory smoother (``--smooth``, issue 17) against the exact
stage 1 it starts from, by trial length.

Run by ``make bench``. Each size runs in its own process (one BLAS thread), so that its peak
memory is its own. On ``bench/common.py``'s trial (1.5 mm noise, no gaps, no CM reference) it
times the exact per-frame stage 1 and then the smoother (``auto``) from its solution, each the
faster of two runs, so that the first touch of a long trial's memory is not counted. Issue 17's
target is a smoother at most twice the exact stage 1.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from common import each_size, machine  # noqa: E402

CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, {bench!r})
from common import long_trial
from mocap_fit import jit
jit.warm_up()
from mocap_fit.fit.exact1 import exact_stage1
from mocap_fit.fit.independent import independent_fit
from mocap_fit.fit.problem import build_problem
from mocap_fit.fit.smooth import smooth_stage1
body, trial, R, r = long_trial({frames})
prob = build_problem(body.model, trial)
ind = independent_fit(prob)
t1 = ts = float("inf")
for _ in range(2):
    t0 = time.perf_counter(); s1 = exact_stage1(prob, None, None, init=ind)
    t_mid = time.perf_counter(); sm = smooth_stage1(prob, s1.q, None, None, cutoff="auto")
    t1, ts = min(t1, t_mid - t0), min(ts, time.perf_counter() - t_mid)
print(json.dumps({{"stage1": t1, "smoother": ts, "iterations": sm.iterations,
                  "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", default="3000,10000,30000")
    args = ap.parse_args(argv)
    print(f"Machine: {machine()}")
    print("| frames | exact stage 1 (s) | smoother (s) | smoother / stage 1 | (stage 1 + smoother)"
          " / stage 1 | iterations | peak memory (MB) |")
    print("|---|---|---|---|---|---|---|")
    for n, m in each_size(CHILD, args.frames):
        t1, ts = m["stage1"], m["smoother"]
        print(f"| {n:,} | {t1:.3f} | {ts:.3f} | {ts / t1:.1f} | {(t1 + ts) / t1:.1f} | "
              f"{m['iterations']} | {m['peak_mb']:,.0f} |")


if __name__ == "__main__":
    main()
