"""Benchmark (not a test): the per-trial cost on real lab walks (issue 30), whole process
against whole process, as a user runs them.

- **One walk with its static**: ``mocap-fit WALK --static STATIC --no-rrd --no-plots``, the
  minimum wall time of ``--repeat`` runs of the whole process (bytecode caches on, as an installed
  package has them; numba's kernel cache warm from a first run that is not counted).
- **Start-up**: ``mocap-fit --help`` and ``python -c "import mocap_fit"``.
- **A batch**: ``mocap-fit batch`` of N copies of one walk on ``-j 2`` with its static, frames
  per second over the whole process (N = 20 and 60), and the fixed cost and per-walk core time
  that the two sizes imply.
- **Floors**: a process that imports numpy, scipy.linalg and click (what any fit imports), and
  one that imports numba and calls a trivial cached kernel (what the compiled backend costs
  before any work).
- **OpenSim IK** on the same frames, with mocap-fit's own exported ``.osim`` and fitted-marker
  TRC, where ``opensim`` is importable: the whole ``python -c`` process of one
  InverseKinematicsTool run, and the ratio.

The walks are the repository's ``tests/data/c3d`` (btk's PiG FlatFoot-Full and pyCGM's
Movement trial, each with its static). One BLAS thread in every process.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
from common import ONE_THREAD, machine  # noqa: E402

DATA = Path(__file__).resolve().parent.parent / "tests" / "data" / "c3d"
WALKS = {
    "btk": (DATA / "btk" / "PiG_Motion-FlatFoot-Full.c3d",
            DATA / "btk" / "PiG_Calibration-FlatFoot-Full.c3d", 315),
    "pycgm": (DATA / "pycgm" / "Movement_trial.c3d", DATA / "pycgm" / "Static_trial.c3d", 323),
}
TRIVIAL_KERNEL = """
import numba
@numba.njit(cache=True)
def total(x):
    s = 0.0
    for i in range(x.shape[0]):
        s += x[i]
    return s
"""
OPENSIM_IK = """
import sys, opensim as osim
ik = osim.InverseKinematicsTool()
m = osim.Model(sys.argv[1]); ik.setModel(m)
ik.setMarkerDataFileName(sys.argv[2]); ik.setStartTime(0.0); ik.setEndTime(float(sys.argv[3]))
ik.setOutputMotionFileName(sys.argv[4]); ik.set_report_errors(False)
tasks = osim.IKTaskSet()
for i in range(m.getMarkerSet().getSize()):
    t = osim.IKMarkerTask(); t.setName(m.getMarkerSet().get(i).getName()); t.setApply(True)
    t.setWeight(1.0); tasks.cloneAndAppend(t)
ik.set_IKTaskSet(tasks); ik.run()
"""


def env() -> dict:
    """The user's environment: bytecode caches on, one BLAS thread."""
    e = {**os.environ, **ONE_THREAD}
    e.pop("PYTHONDONTWRITEBYTECODE", None)
    return e


def wall(cmd: list[str], repeat: int) -> list[float]:
    """Wall times (s) of ``repeat`` runs of ``cmd`` (output discarded; a failure raises)."""
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, env=env(), stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL)
        out.append(time.perf_counter() - t0)
    return out


def mocap_fit(*args: str) -> list[str]:
    return [sys.executable, "-m", "mocap_fit", *args]


def fmt(ts: list[float]) -> str:
    return f"{min(ts):.2f} s (runs {', '.join(f'{t:.2f}' for t in ts)})"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--batch", default="20,60", help="batch sizes (comma-separated, 0: none)")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(Path(__file__).parent.parent
                                                                 / "mocap_fit")],
                   check=True, env=env(), stdout=subprocess.DEVNULL)
    from mocap_fit.io import load_trial

    try:
        import opensim  # noqa: F401
        has_opensim = True
    except ImportError:
        has_opensim = False
    print(f"machine: {machine()}")
    print(f"start-up: mocap-fit --help {fmt(wall(mocap_fit('--help'), args.repeat))}; "
          f"import mocap_fit "
          f"{fmt(wall([sys.executable, '-c', 'import mocap_fit'], args.repeat))}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "trivial_kernel.py").write_text(TRIVIAL_KERNEL)
        call = [sys.executable, "-c", "import sys, numpy as np; sys.path.insert(0, sys.argv[1]); "
                "import trivial_kernel; trivial_kernel.total(np.ones(3))", str(tmp)]
        wall(call, 1)  # compiled into numba's cache
        base = [sys.executable, "-c", "import numpy, scipy.linalg, click"]
        print(f"floors: numpy + scipy.linalg + click {fmt(wall(base, args.repeat))}"
              f"; numba and one cached trivial kernel {fmt(wall(call, args.repeat))}")
        for name, (walk, static, n_frames) in WALKS.items():
            out = tmp / name
            cmd = mocap_fit(str(walk), "--static", str(static), "--sex", "male", "--no-rrd",
                            "--no-plots", "--force", "--out", str(out))
            wall(cmd, 1)  # numba's cache and the bytecode written; not counted
            ts = wall(cmd, args.repeat)
            line = f"{name} walk ({n_frames} frames), whole process: {fmt(ts)}"
            if has_opensim:
                osim_file = next(out.glob("*.osim"))
                trc = next(out.glob("*_fit.trc"))
                ik = [sys.executable, "-c", OPENSIM_IK, str(osim_file), str(trc),
                      str((n_frames - 1) / load_trial(walk).rate),
                      str(tmp / f"{name}_ik.mot")]
                ti = wall(ik, args.repeat)
                line += f"; OpenSim IK {fmt(ti)}: ratio {min(ti) / min(ts):.2f}x"
            print(line)
        sizes = [int(s) for s in args.batch.split(",") if int(s) > 0]
        walk, static, n_frames = WALKS["btk"]
        got = {}
        for n in sizes:
            folder = tmp / f"batch{n}"
            folder.mkdir()
            for i in range(n):
                shutil.copy(walk, folder / f"walk{i:03d}.c3d")
            cmd = mocap_fit("batch", str(folder), "--static", str(static), "--sex", "male",
                            "-j", str(args.jobs), "--no-rrd", "--no-plots", "--force",
                            "--out", str(tmp / f"out{n}"))
            ts = wall(cmd, 1 if n > 20 else args.repeat)
            got[n] = min(ts)
            print(f"batch of {n} btk walks on {args.jobs} workers: {fmt(ts)} = "
                  f"{n * n_frames / min(ts):,.0f} frames/s")
        if len(got) >= 2:
            (a, ta), (b, tb) = sorted(got.items())[:2]
            per = (tb - ta) / (b - a)
            print(f"implied: fixed cost {ta - a * per:.2f} s, {per * args.jobs:.3f} s of a core "
                  "per walk")


if __name__ == "__main__":
    main()
