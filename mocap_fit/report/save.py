"""Writing a fit's outputs atomically into one folder.

Everything is written into a temporary folder beside the target, which is renamed into place
only when every file is complete: a failed or interrupted run leaves no partial output. An
existing output folder is replaced only with ``force`` (the old one is removed after the new one
is in place), and a folder holding one of the inputs is never replaced.
"""

from __future__ import annotations

import json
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


def output_stem(res) -> str:
    return Path(str(res.trial.source)).stem if res.trial.source else "trial"


def save_result(res, out_dir: Path, rrd: bool = True, plots: bool = True,
                force: bool = False, fmt: str = "csv", trc_up: str = "z") -> Path:
    from mocap_fit.report.tables import FORMATS

    if fmt not in FORMATS:
        raise InputError("--format", f"must be one of {', '.join(FORMATS)}, not {fmt!r}")
    if trc_up not in ("y", "z"):
        raise InputError("--trc-up", f"must be y or z, not {trc_up!r}")
    out_dir = Path(out_dir)
    inputs = [Path(str(res.trial.source)).resolve()] if res.trial.source else []
    target = out_dir.resolve()
    for i in inputs:
        if i == target or target in i.parents:
            raise InputError(out_dir, "refusing to replace a folder that holds an input file")
    if out_dir.exists() and not force:
        raise InputError(out_dir, "already exists (use --force to replace it)")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".tmp", dir=out_dir.parent))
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
        summary = _clean(res.summary())
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default)
                                          + "\n")
        old = None
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old-{tmp.name[-12:]}")
            out_dir.rename(old)
        tmp.rename(out_dir)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir
