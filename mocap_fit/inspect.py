"""What ``mocap-fit inspect`` reports about a trial, as plain data (JSON-ready)."""

from __future__ import annotations

import numpy as np

from mocap_fit.runs import intervals, longest_run
from mocap_fit.trial import Trial


def summarize(trial: Trial) -> dict:
    """Summary of a trial: rates, markers with gaps, analog channels, plates, subject."""
    missing = ~np.isfinite(trial.markers).all(axis=-1)
    markers = [{"label": lab, "missing_pct": round(100.0 * float(missing[:, i].mean()), 2),
                "longest_gap_frames": longest_run(missing[:, i])}
               for i, lab in enumerate(trial.labels)]
    plates = []
    for p in trial.force_plates:
        loaded = p.loaded()
        plates.append({"index": p.index, "type": p.type,
                       "loaded_s": [[round(a / trial.rate, 4), round(b / trial.rate, 4)]
                                    for a, b in intervals(loaded)],
                       "max_vertical_force_n": round(float(np.nanmax(p.force[:, 2])), 1)
                       if p.force.size else 0.0})
    return {
        "file": str(trial.source),
        "rate_hz": trial.rate,
        "frames": trial.n_frames,
        "first_frame": trial.first_frame,
        "duration_s": round(trial.duration, 6),
        "units_stored": trial.units_stored,
        "vertical_axis": trial.vertical_axis,
        "markers": markers,
        "model_outputs": sorted(trial.model_outputs),
        "analog": {"rate_hz": trial.analog_rate, "channels": [
            {"label": lab, "unit": u} for lab, u in zip(trial.analog_labels, trial.analog_units,
                                                         strict=True)]},
        "force_plates": plates,
        "subject": trial.subject,
        "configurations": configurations(trial),
        "warnings": trial.warnings,
    }


def configurations(trial: Trial) -> list[dict]:
    """The shipped configurations the trial's markers satisfy (``missing`` empty) and what each
    of the others lacks, best first."""
    from mocap_fit.model.config import rank_configs

    present = {lab for lab, i in trial.index().items()  # Subject:Marker also as Marker
               if np.isfinite(trial.markers[:, i, 0]).any()}
    return [{"name": n, "missing": miss} for n, miss in rank_configs(present)]


def format_text(info: dict) -> str:
    """Human-readable form of :func:`summarize`."""
    out = [f"{info['file']}",
           f"  rate {info['rate_hz']:g} Hz, {info['frames']} frames (first {info['first_frame']}),"
           f" {info['duration_s']:.3f} s, units as stored: {info['units_stored']},"
           f" vertical axis in file: {info['vertical_axis'].upper()}"]
    mk = info["markers"]
    out.append(f"  markers ({len(mk)}):" + ("" if mk else " none"))
    for m in mk:
        gap = f", longest gap {m['longest_gap_frames']} frames" if m["missing_pct"] else ""
        out.append(f"    {m['label']:<16} {m['missing_pct']:6.2f} % missing{gap}")
    if info["model_outputs"]:
        out.append(f"  model outputs ({len(info['model_outputs'])}): "
                   + ", ".join(info["model_outputs"][:12])
                   + (" ..." if len(info["model_outputs"]) > 12 else ""))
    ch = info["analog"]["channels"]
    if ch:
        out.append(f"  analog: {len(ch)} channels at {info['analog']['rate_hz']:g} Hz: "
                   + ", ".join(c["label"] for c in ch[:16]) + (" ..." if len(ch) > 16 else ""))
    else:
        out.append("  analog: none")
    for p in info["force_plates"]:
        iv = ", ".join(f"{a:.3f}-{b:.3f} s" for a, b in p["loaded_s"]) or "never"
        out.append(f"  force plate {p['index']} (type {p['type']}): loaded {iv}; "
                   f"max vertical force {p['max_vertical_force_n']:.0f} N")
    if not info["force_plates"]:
        out.append("  force plates: none")
    if info["subject"]:
        out.append("  subject: " + ", ".join(f"{k}={v:g}" for k, v in info["subject"].items()))
    cfgs = info.get("configurations", [])
    ok = [c["name"] for c in cfgs if not c["missing"]]
    out.append("  configurations satisfied: " + (", ".join(ok) if ok else "none")
               + ("  (use --config NAME; the first uses most of the markers)" if ok else ""))
    for c in cfgs:
        if c["missing"]:
            miss = c["missing"]
            out.append(f"    {c['name']} lacks {len(miss)}: " + ", ".join(miss[:8])
                       + (" ..." if len(miss) > 8 else ""))
    for w in info["warnings"]:
        out.append(f"  warning: {w}")
    return "\n".join(out)
