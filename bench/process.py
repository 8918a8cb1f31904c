"""Benchmark (not a test): the whole `mocap-fit fit` process on a 3,001-frame Plug-in Gait trial
with a given model, writing CSV (no Rerun recording, no plots), one BLAS thread: minimum wall time
of 3 runs, frames per second, and the peak memory of a run."""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
from common import long_trial, machine  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=3001)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    from mocap_fit.io.c3d_writer import write_c3d

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        body, trial, _, _ = long_trial(args.frames)
        trial.units_stored = "mm"
        write_c3d(d / "long.c3d", trial)
        body.model.to_json(d / "model.json")
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        times = []
        for k in range(args.repeat):
            cmd = [sys.executable, "-m", "mocap_fit", str(d / "long.c3d"), "--model",
                   str(d / "model.json"), "--out", str(d / f"out{k}"), "--no-rrd", "--no-plots",
                   "--quiet"]
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, env=env)
            times.append(time.perf_counter() - t0)
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    best = min(times)
    print(f"machine: {machine()}")
    print(f"whole mocap-fit fit process, {args.frames} frames, CSV: {best:.2f} s "
          f"({args.frames / best:,.0f} frames/s; runs {', '.join(f'{t:.2f}' for t in times)} s); "
          f"peak memory {peak:.0f} MB")


if __name__ == "__main__":
    main()
