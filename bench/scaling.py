"""Benchmark (not a test): cost against trial length, and the compiled kernels' start-up cost.

Run by ``make bench``. Each size runs in its own process (one BLAS thread), so that its peak
memory is its own: the exact stage 1 alone and the whole ``fit_trial`` (a given model, no files),
frames per second, the whole fit's CPU time in user space and in the system (the kernel
providing fresh memory) per frame, and peak resident memory. Then the first-call cost of the
compiled kernels: compiling them into an empty numba cache, and loading them from that cache in
a new process (what every later process, and every batch worker, pays).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(__file__))
from common import each_size, machine, run_json  # noqa: E402

CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, {bench!r})
from common import long_trial
import numpy as np
from mocap_fit import jit
jit.warm_up()
from mocap_fit.fit.exact1 import exact_stage1
from mocap_fit.fit.independent import independent_fit
from mocap_fit.fit.kinematics import com
from mocap_fit.fit.problem import build_problem
from mocap_fit.pipeline import fit_trial
n = {frames}
body, trial, R, r = long_trial(n)
prob = build_problem(body.model, trial)
ref = com(prob, r)
valid = np.ones(n, dtype=bool)
ind = independent_fit(prob)
t0 = time.perf_counter(); exact_stage1(prob, ref, valid, init=ind); t1 = time.perf_counter()
u0 = resource.getrusage(resource.RUSAGE_SELF)
fit_trial(trial, model=body.model, method="exact", phases="none"); t2 = time.perf_counter()
u1 = resource.getrusage(resource.RUSAGE_SELF)
peak = u1.ru_maxrss / 1024.0
print(json.dumps({{"frames": n, "stage1_s": t1 - t0, "fit_s": t2 - t1, "peak_mb": peak,
                  "user_s": u1.ru_utime - u0.ru_utime, "sys_s": u1.ru_stime - u0.ru_stime}}))
"""

JIT = r"""
import json, time
t0 = time.perf_counter()
from mocap_fit import jit
t1 = time.perf_counter()
w = jit.warm_up(force=True)
print(json.dumps({"import_s": t1 - t0, "warm_s": w}))
"""


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", default="1000,10000,30000,100000")
    args = ap.parse_args(argv)
    print(f"machine: {machine()}")
    print("frames    stage 1 exact (frames/s)   whole fit_trial (frames/s)   its CPU time per "
          "frame, user + system (µs)   peak memory (MB)")
    for n, row in each_size(CHILD, args.sizes):
        print(f"{n:7d}   {n / row['stage1_s']:12,.0f} ({row['stage1_s']:6.2f} s)   "
              f"{n / row['fit_s']:12,.0f} ({row['fit_s']:6.2f} s)   "
              f"{1e6 * row['user_s'] / n:8.0f} + {1e6 * row['sys_s'] / n:4.0f}"
              f"                        {row['peak_mb']:10.0f}")
    with tempfile.TemporaryDirectory() as cache:
        cold = run_json(JIT, {"NUMBA_CACHE_DIR": cache})
        warm = run_json(JIT, {"NUMBA_CACHE_DIR": cache})
    print(f"compiled kernels: compiled into an empty cache {cold['warm_s']:.2f} s; loaded from "
          f"the cache by a new process {warm['warm_s']:.2f} s (numba imported on first use)")


if __name__ == "__main__":
    main()
