"""Shared set-up of the benchmarks: a long noisy 14-segment trial with exact ground truth."""

from __future__ import annotations

import os

# one core: the targets are per core, and BLAS threads would blur the figures
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import json  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from mocap_fit.simulate.body14 import (  # noqa: E402
    make_body,
    markers_from_poses,
    random_motion,
    trial_from_markers,
)


def long_trial(n_frames: int = 10_000, noise: float = 0.0015, seed: int = 0):
    """A smooth whole-body movement at 100 Hz, Plug-in Gait markers, 1.5 mm noise."""
    body = make_body()
    R, r = random_motion(body, n_frames, rate=100.0, seed=seed)
    labels, x = markers_from_poses(body.model, R, r)
    x = x + np.random.default_rng(seed).normal(scale=noise, size=x.shape)
    trial = trial_from_markers({lab: x[:, i] for i, lab in enumerate(labels)}, 100.0,
                               body.subject)
    return body, trial, R, r


def timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def machine() -> str:
    import numpy

    return (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
            f"Python {platform.python_version()}, numpy {numpy.__version__}")


ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


def run_json(code: str, env: dict | None = None) -> dict:
    """Run Python ``code`` in a new process (one BLAS thread unless ``env`` says otherwise) and
    return the JSON object its last line of output prints: a figure that needs its own process,
    such as a peak memory or a start-up cost."""
    env = {**os.environ, **ONE_THREAD, **(env or {})}
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True, env=env).stdout
    return json.loads(out.strip().splitlines()[-1])


def each_size(child: str, sizes: str):
    """(frames, JSON object) for each comma-separated size: the ``child`` code, formatted with
    this folder (``bench``) and the size (``frames``), run in its own process (:func:`run_json`),
    so that each size's peak memory is its own."""
    bench = os.path.dirname(os.path.abspath(__file__))
    for n in (int(x) for x in sizes.split(",")):
        yield n, run_json(child.format(bench=bench, frames=n))
