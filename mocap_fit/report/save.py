"""Writing a fit's outputs atomically into one folder.

Everything is written into a temporary folder beside the target (``.<name>.<pid>.<random>.tmp``),
which is renamed into place only when every file is complete: a failed or interrupted run leaves
no partial output, and temporary folders a killed run left behind (whose process is gone) are
removed by the next run. The output folder is claimed by that rename, which fails if the folder
appeared meanwhile: of two runs racing for one folder without ``force``, one wins and the other
gets "already exists". With ``force`` an existing folder is replaced only if it is a mocap-fit
output (it has our ``summary.json``): the old one is moved aside, the new one renamed in, the old
one removed. A folder holding one of the inputs is never replaced.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from mocap_fit.errors import InputError


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def _clean(obj):
    """NaN/inf to None (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, float | np.floating) and not np.isfinite(obj):
        return None
    return obj


def _umask() -> int:
    import os

    mask = os.umask(0)
    os.umask(mask)
    return mask


def is_output(folder: Path) -> bool:
    """A folder mocap-fit wrote: it holds a summary.json with our keys."""
    try:
        s = json.loads((Path(folder) / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(s, dict) and {"frames", "method", "before", "after"} <= set(s)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(out_dir: Path) -> list[Path]:
    """Remove the temporary folders of ``out_dir`` whose process is gone (a run killed with
    SIGKILL); returns them."""
    gone = []
    for p in out_dir.parent.glob(f".{glob.escape(out_dir.name)}.*.tmp"):
        parts = p.name[len(out_dir.name) + 2:].split(".")
        if p.is_dir() and parts and parts[0].isdigit() and not _alive(int(parts[0])):
            shutil.rmtree(p, ignore_errors=True)
            gone.append(p)
    return gone


def output_stem(res) -> str:
    return Path(str(res.trial.source)).stem if res.trial.source else "trial"


def gait_document(res) -> dict:
    """The content of gait.json: the spatio-temporal parameters per side (each complete cycle
    and their mean) and of both sides, with their definitions' source, and the events they come
    from compared with the file's own."""
    from mocap_fit.fit.events import compare_events

    return {"definitions": "mocap_fit.fit.gait (Vicon Nexus's gait cycle parameters)",
            **res.gait(),
            "file_events": compare_events(res.trial.events, res.events, res.trial.rate)}


def save_result(res, out_dir: Path, rrd: bool, plots: bool, force: bool, fmt: str,
                trc_up: str) -> Path:
    """Write ``res``'s outputs into ``out_dir``; the options as
    :class:`mocap_fit.options.OutputOptions` checked them (FitResult.save makes one)."""
    out_dir = Path(out_dir)
    inputs = [Path(str(res.trial.source)).resolve()] if res.trial.source else []
    target = out_dir.resolve()
    for i in inputs:
        if i == target or target in i.parents:
            raise InputError(out_dir, "refusing to replace a folder that holds an input file")
    if out_dir.exists() and not force:
        raise InputError(out_dir, "already exists (use --force to replace it)")
    if out_dir.exists() and not is_output(out_dir):
        raise InputError(out_dir, "exists and is not a mocap-fit output: not replaced, even "
                                  "with --force")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out_dir)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.{os.getpid()}.", suffix=".tmp",
                                dir=out_dir.parent))
    tmp.chmod(0o777 & ~_umask())
    try:
        from mocap_fit.report.tables import write_tables

        stem = output_stem(res)
        write_tables(res, tmp, stem, fmt, up=trc_up)
        res.model.to_json(tmp / "model.json")
        if plots:
            from mocap_fit.report.plots import write_plots

            write_plots(res, tmp / "plots")
        if rrd:
            from mocap_fit.report.rrd import write_rrd

            write_rrd(res, tmp / f"{stem}.rrd")
        gait = res.gait()
        if gait is not None:
            (tmp / "gait.json").write_text(json.dumps(_clean(gait_document(res)), indent=2,
                                                      default=_json_default) + "\n")
        summary = _clean(res.summary())
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default)
                                          + "\n")
        old = None
        if force and out_dir.exists():
            if not is_output(out_dir):
                raise InputError(out_dir, "exists and is not a mocap-fit output: not replaced")
            old = out_dir.with_name(f".{out_dir.name}.{os.getpid()}.old-{tmp.name[-12:]}.tmp")
            out_dir.rename(old)
        try:
            os.rename(tmp, out_dir)  # the claim: fails if the folder appeared meanwhile
        except OSError:
            if old is not None:
                old.rename(out_dir)
            raise InputError(out_dir, "already exists (another run wrote it meanwhile; use "
                                      "--force to replace it)") from None
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir
