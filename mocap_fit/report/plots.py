"""Report plots (matplotlib, Agg), in ``plots/``:

- ``joint_gaps.png``: joint gaps and gap velocities before and after, one row per limb (the joints
  of each subtree leaving the root segment);
- ``momentum_errors.png``: |P|, |ΔL|, |ΔH| before and after;
- ``cm_reference.png``: the CM's components against the force-implied reference, and |P|;
- ``momentum_components.png``: the components of L and H against their references;
- ``grf.png``: ground reaction force and centre of pressure per plate (only with plates);
- ``marker_residuals.png``: marker residuals per segment, log scale, blank where the segment's
  orientation is not determined (before: by the independent fit; after: see
  ``determination.png``), ticked where one of its markers is an outlier (marker_events.csv);
- ``determination.png``: how well each orientation is determined;
- ``joint_angles.png``: the joint angles (degrees), one row per joint kind, left and right
  overlaid;
- ``joint_moments.png`` and ``joint_powers.png``: sagittal moments (N m/kg, Plug-in Gait's sign)
  and powers (W/kg) of ankle, knee and hip per side, each foot's stance on a plate shaded, with
  Vicon's own Plug-in Gait curves overlaid where the trial stores them;
- ``residuals.png``: the residual force and moment before and after, log scale, with OpenSim
  RRA's guideline bands;
- ``cycles.png``: hip, knee and ankle flexion and sagittal moment over the gait cycle, mean ± SD
  per side (only where the trial has a complete gait cycle).

Every time plot shades the phases (flight blue, contact orange). Residuals are drawn on log scales
with a floor at 1e-16 (rounding level), so that the "after" curves of the exact method, at rounding
error, stay visible below the "before" ones.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

FLOOR = 1e-16
PHASE_COLOURS = {"flight": "#cfe3f7", "contact": "#fbe3c8"}


def _floor(x: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(x), np.maximum(x, FLOOR), np.nan)


def _nanmax(x) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.nanmax(x)) if np.isfinite(x).any() else float("nan")


def _shade_phases(ax, res) -> None:
    t = res.time
    for p in res.phases:
        if p.kind in PHASE_COLOURS:
            ax.axvspan(t[p.start], t[p.stop - 1], color=PHASE_COLOURS[p.kind], lw=0, zorder=0)


def _shade_weak(ax, res, k: int) -> None:
    """Grey bands where segment k's orientation is weakly determined."""
    if res.determination is None:
        return
    from mocap_fit.runs import intervals

    t = res.time
    for a, b in intervals(~res.determined()[:, k]):
        ax.axvspan(t[a], t[max(b - 1, a)] + 0.5 / res.trial.rate, color="#999999", alpha=0.35,
                   lw=0, zorder=0)


def _segment_grid(n: int, **kw):
    """A grid of n per-segment axes: (fig, axes, cols)."""
    cols = 4 if n > 6 else n
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.2 * rows + 0.8), sharex=True,
                             squeeze=False, constrained_layout=True, **kw)
    return fig, axes, cols


def _finish_grid(fig, axes, n: int, cols: int, path: Path, title: str, size: int) -> None:
    """Blank the unused axes, label the bottom row, title and save."""
    rows = len(axes)
    for k in range(n, rows * cols):
        axes[k // cols][k % cols].axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    fig.suptitle(title, fontsize=size)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_determination(res, path: Path) -> None:
    """λ_min per segment (log scale), the weak threshold, weak stretches shaded."""
    from mocap_fit.fit.determination import WEAK_M2

    t = res.time
    names = res.problem.names
    n = len(names)
    fig, axes, cols = _segment_grid(n, sharey=True)
    for k, name in enumerate(names):
        ax = axes[k // cols][k % cols]
        _shade_phases(ax, res)
        _shade_weak(ax, res, k)
        lam = np.maximum(res.determination[:, k], 1e-12)
        ax.semilogy(t, lam, color="#1f77b4", lw=1.2)
        ax.axhline(WEAK_M2, color="#d62728", lw=0.8, ls="--")
        pct = 100.0 * res.determined()[:, k].mean()
        roll = " (roll from reference)" if res.roll_prior[:, k].any() else ""
        ax.set_title(f"{name}: {pct:.0f} % determined{roll}", fontsize=8)
        ax.grid(True, alpha=0.3)
        if k % cols == 0:
            ax.set_ylabel("λ_min (m²)")
    _finish_grid(fig, axes, n, cols, path, _title(
        res, "how well each orientation is determined (dashed: weak below; grey: weak "
             "stretches)"), 11)


def _title(res, what: str) -> str:
    name = Path(str(res.trial.source)).name if res.trial.source else "trial"
    return f"{name}: {what} ({res.method} method)"


def limb_groups(prob) -> list[list[int]]:
    """Joint indices grouped by limb: each joint of the root segment starts a group, which holds
    every joint of the subtree beyond it (PiG: neck, each arm, each leg)."""
    parent, child = np.asarray(prob.parent), np.asarray(prob.child)
    children = set(child.tolist())
    roots = [s for s in range(prob.n_segments) if s not in children]
    groups: list[list[int]] = []
    for j0 in np.flatnonzero(np.isin(parent, roots)):
        group, todo = [], [int(j0)]
        while todo:
            j = todo.pop(0)
            group.append(j)
            todo += np.flatnonzero(parent == child[j]).tolist()
        groups.append(group)
    return groups


def plot_joint_gaps(res, path: Path, before=None, after=None) -> None:
    before = before or res.residuals(res.before)
    after = after or res.residuals(res.after)
    t = res.time
    names = res.problem.joint_names
    groups = limb_groups(res.problem)
    fig, axes = plt.subplots(len(groups), 2, figsize=(12, 1.9 * len(groups) + 1.2), sharex=True,
                             squeeze=False, constrained_layout=True)
    colours = plt.get_cmap("tab10")(np.arange(10))
    for row, group in enumerate(groups):
        for col, (key, unit, label) in enumerate((("gap", "m", "joint gap |Δr|"),
                                                  ("gap_velocity", "m/s", "gap velocity |Δv|"))):
            ax = axes[row][col]
            _shade_phases(ax, res)
            for n, j in enumerate(group):
                c = colours[n % 10]
                ax.plot(t, _floor(before[key][:, j]), color=c, lw=1.0, alpha=0.55)
                ax.plot(t, _floor(after[key][:, j]), color=c, lw=1.6, ls="--",
                        label=names[j])
            ax.set_yscale("log")
            ax.grid(True, which="major", alpha=0.3)
            bmax = _nanmax(before[key][:, group])
            amax = _nanmax(after[key][:, group])
            ax.set_title(f"{label}: max before {bmax:.3g}, after {amax:.3g} {unit}", fontsize=9)
            ax.set_ylabel(unit)
            if col == 1:
                ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5),
                          frameon=False)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    fig.suptitle(_title(res, "joint gaps before (solid, faint) and after (dashed), by limb"),
                 fontsize=12)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _error_panel(ax, res, t, b, a, label: str, unit: str) -> None:
    """A residual norm before and after on a log axis, phases shaded; a note where it does not
    exist (no reference)."""
    _shade_phases(ax, res)
    if np.isfinite(b).any() or np.isfinite(a).any():
        ax.plot(t, _floor(b), color="#d62728", lw=1.2, label="before (independent fit)")
        ax.plot(t, _floor(a), color="#1f77b4", lw=1.6, label="after")
        ax.set_yscale("log")
        ax.set_title(f"{label}: max before {_nanmax(b):.3g}, after {_nanmax(a):.3g} {unit}",
                     fontsize=10)
    else:
        ax.text(0.5, 0.5, "no CM or momentum reference (no flight phase, no force plates)",
                transform=ax.transAxes, ha="center", va="center", color="0.4")
        ax.set_title(label, fontsize=10)
    ax.set_ylabel(unit)
    ax.grid(True, alpha=0.3)


def plot_momentum_errors(res, path: Path, before=None, after=None) -> None:
    before = before or res.residuals(res.before)
    after = after or res.residuals(res.after)
    t = res.time
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True, constrained_layout=True)
    rows = (("P", "CM position error |P|", "m"), ("L", "linear momentum error |ΔL|", "kg m/s"),
            ("H", "angular momentum error |ΔH|", "kg m²/s"))
    for ax, (key, label, unit) in zip(axes, rows, strict=True):
        _error_panel(ax, res, t, before[key], after[key], label, unit)
    axes[-1].set_xlabel("time (s)")
    handles = [plt.Line2D([], [], color="#d62728", lw=1.2),
               plt.Line2D([], [], color="#1f77b4", lw=1.6),
               plt.Rectangle((0, 0), 1, 1, color=PHASE_COLOURS["flight"]),
               plt.Rectangle((0, 0), 1, 1, color=PHASE_COLOURS["contact"])]
    fig.legend(handles, ["before (independent fit)", "after", "flight", "contact"],
               loc="outside right", fontsize=9, frameon=False)
    fig.suptitle(_title(res, "whole-body CM and momentum errors"), fontsize=12)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_marker_residuals(res, path: Path, before=None, after=None) -> None:
    """Per segment, the RMS over its markers of |predicted − measured| (mm, log scale), blank
    where the segment's orientation is undetermined (not drawn as zero)."""
    import warnings

    before = before or res.residuals(res.before)
    after = after or res.residuals(res.after)
    t = res.time
    names = res.problem.names
    n = len(names)
    fig, axes, cols = _segment_grid(n, sharey=True)
    det_b = res.before_valid if res.before_valid is not None else np.ones(
        before["marker"].shape[:2], bool)
    det_a = res.determined() if res.determination is not None else np.ones_like(det_b)
    dropped = _outliers_per_segment(res)
    for k, name in enumerate(names):
        ax = axes[k // cols][k % cols]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            b = np.sqrt(np.nanmean(before["marker"][:, k] ** 2, axis=-1)) * 1000
            a = np.sqrt(np.nanmean(after["marker"][:, k] ** 2, axis=-1)) * 1000
        b = np.where(det_b[:, k], b, np.nan)
        a = np.where(det_a[:, k], a, np.nan)
        _shade_phases(ax, res)
        _shade_weak(ax, res, k)
        ax.plot(t, np.maximum(b, 1e-6), color="#d62728", lw=1.0, label="before")
        ax.plot(t, np.maximum(a, 1e-6), color="#1f77b4", lw=1.3, label="after")
        if dropped is not None and dropped[:, k].any():  # a tick per frame with a sample dropped
            d = dropped[:, k]
            ax.plot(t[d], np.full(int(d.sum()), 0.03), "|", color="black", ms=6,
                    transform=ax.get_xaxis_transform(), label="marker outlier")
        if np.isfinite(a).any() or np.isfinite(b).any():
            ax.set_yscale("log")
        rms = np.sqrt(np.nanmean(a ** 2)) if np.isfinite(a).any() else np.nan
        ax.set_title(f"{name}: RMS {rms:.1f} mm", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        if k % cols == 0:
            ax.set_ylabel("marker residual (mm)")
    axes[0][0].legend(fontsize=8)
    _finish_grid(fig, axes, n, cols, path, _title(
        res, "marker residuals per segment (RMS of its markers; blank: undetermined; grey: "
             "weak; ticks: outliers)"), 12)


def _outliers_per_segment(res) -> np.ndarray | None:
    """(F, S) frames where a marker of the segment is an outlier (dropped before the fit with
    ``--outliers drop``, kept with ``report``: :mod:`mocap_fit.fit.outliers`), or None."""
    from mocap_fit.fit.outliers import segment_columns

    cl = res.cleaning
    if cl is None or not cl.flagged.any():
        return None
    cols = segment_columns([list(s.markers) for s in res.model.segments], res.trial.index())
    out = np.zeros((res.trial.n_frames, len(cols)), dtype=bool)
    for k, c in enumerate(cols):
        if c:
            out[:, k] = cl.flagged[:, c].any(axis=1)
    return out


def _components(ax, t, ref, fitted, before, unit, title):
    """One component against its reference (the fit solid, the independent fit faint)."""
    if before is not None:
        ax.plot(t, before, color="#d62728", lw=0.9, alpha=0.6, label="before (independent fit)")
    ax.plot(t, fitted, color="#1f77b4", lw=1.4, label="after")
    if ref is not None and np.isfinite(ref).any():
        ax.plot(t, ref, color="k", lw=1.0, ls="--", label="reference")
    ax.set_title(title, fontsize=9)
    ax.set_ylabel(unit)
    ax.grid(True, alpha=0.3)


def plot_cm_reference(res, path: Path, before=None, after=None) -> None:
    """The whole-body CM's x, y, z against the force-implied reference, and |P| (log)."""
    from mocap_fit.fit.kinematics import com

    before = before or res.residuals(res.before)
    after = after or res.residuals(res.after)
    t = res.time
    prob = res.problem
    with np.errstate(all="ignore"):
        ca, cb = com(prob, res.after.r), com(prob, res.before.r)
    fig, axes = plt.subplots(4, 1, figsize=(11, 9), sharex=True, constrained_layout=True)
    for i, ax_name in enumerate("xyz"):
        ax = axes[i]
        _shade_phases(ax, res)
        _components(ax, t, res.ref_com[:, i], ca[:, i], cb[:, i], "m", f"CM {ax_name}")
    axes[0].legend(fontsize=8, loc="best")
    _error_panel(axes[3], res, t, before["P"], after["P"], "|P| = |CM − reference|", "m")
    axes[3].set_xlabel("time (s)")
    fig.suptitle(_title(res, "whole-body CM against its reference"), fontsize=12)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_momentum_components(res, path: Path) -> None:
    """L (kg m/s) and H about the CM (kg m²/s), x, y, z, against their references."""
    from mocap_fit.fit.kinematics import angular_momentum, linear_momentum

    prob = res.problem
    t = res.time
    vals = {}
    with np.errstate(all="ignore"):
        for name, st in (("after", res.after), ("before", res.before)):
            R = st.R
            vals[name] = (linear_momentum(prob, st.v),
                          angular_momentum(prob, R, st.r, st.w, st.v))
    refs = (np.where(res.ref_valid[:, None], res.ref_L, np.nan),
            np.where(res.mom_valid[:, None], res.ref_H, np.nan))
    fig, axes = plt.subplots(3, 2, figsize=(13, 8), sharex=True, constrained_layout=True)
    for col, (q, unit) in enumerate((("L", "kg m/s"), ("H", "kg m²/s"))):
        for i, ax_name in enumerate("xyz"):
            ax = axes[i][col]
            _shade_phases(ax, res)
            _components(ax, t, refs[col][:, i], vals["after"][col][:, i],
                        vals["before"][col][:, i], unit, f"{q}{ax_name}")
        axes[-1][col].set_xlabel("time (s)")
    axes[0][0].legend(fontsize=8, loc="best")
    fig.suptitle(_title(res, "linear momentum L and angular momentum H about the CM against "
                             "their references"), fontsize=12)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_grf(res, path: Path) -> bool:
    """Per plate: the ground reaction force (N) and its centre of pressure (m) while loaded.
    Returns False (no file) without plates."""
    plates = res.trial.force_plates
    if not plates:
        return False
    t = res.time
    n_f = len(t)
    fig, axes = plt.subplots(len(plates), 2, figsize=(13, 2.6 * len(plates) + 1.0), sharex=True,
                             squeeze=False, constrained_layout=True)
    colours = ("#d62728", "#2ca02c", "#1f77b4")
    for row, p in enumerate(plates):
        f, cop = p.force_pt[:n_f], p.cop_pt[:n_f]
        on = p.loaded()[:n_f]
        for col, (data, unit, what) in enumerate(((f, "N", "GRF"), (cop, "m", "COP"))):
            ax = axes[row][col]
            _shade_phases(ax, res)
            for i, ax_name in enumerate("xyz"):
                if what == "COP" and i == 2:
                    continue
                ax.plot(t, np.where(on, data[:, i], np.nan), color=colours[i], lw=1.2,
                        label=f"{what} {ax_name}")
            ax.set_title(f"plate {p.index}: {what} (lab frame)", fontsize=9)
            ax.set_ylabel(unit)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    fig.suptitle(_title(res, "ground reaction forces and centres of pressure"), fontsize=12)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def plot_joint_angles(time: np.ndarray, names: list[str], angles: np.ndarray, phases,
                      path: Path, title: str) -> None:
    """Joint angles (F, J, 3) in degrees: one row per joint kind (hip, knee, ...), its three
    columns as in ``angles.csv``; left red, right blue (midline joints black). ``phases``: a
    list of (kind, t0, t1) to shade."""
    from mocap_fit.fit.angles import KINDS, side_of

    kinds: dict[str, list[int]] = {}
    for j, n in enumerate(names):
        kinds.setdefault(n.rsplit("_", 1)[0] if side_of(n) else n, []).append(j)
    order = sorted(kinds, key=lambda k: list(KINDS).index(k) if k in KINDS else len(KINDS))
    fig, axes = plt.subplots(len(order), 3, figsize=(13, 2.0 * len(order) + 1.0), sharex=True,
                             squeeze=False, constrained_layout=True)
    heads = ("flexion (+) / extension", "adduction (+) / abduction", "internal (+) / external")
    colours = {-1: "#d62728", 1: "#1f77b4", 0: "k"}
    for row, kind in enumerate(order):
        for col in range(3):
            ax = axes[row][col]
            for kind_p, t0, t1 in phases:
                if kind_p in PHASE_COLOURS:
                    ax.axvspan(t0, t1, color=PHASE_COLOURS[kind_p], lw=0, zorder=0)
            for j in kinds[kind]:
                side = side_of(names[j])
                ax.plot(time, angles[:, j, col], color=colours[side], lw=1.2,
                        label={-1: "left", 1: "right", 0: names[j]}[side])
            head = heads[col]
            if kind == "shoulder":
                head = ("plane of elevation", "elevation (ISB, − raised)",
                        "axial rotation, internal +")[col]
            ax.set_title(f"{kind}: {head}", fontsize=9)
            ax.grid(True, alpha=0.3)
            if col == 0:
                ax.set_ylabel("deg")
        axes[row][2].legend(fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    fig.suptitle(title, fontsize=12)
    fig.savefig(path, dpi=100)
    plt.close(fig)


SAGITTAL = (("ankle", "Ankle"), ("knee", "Knee"), ("hip", "Hip"))


def _shade_stance(ax, time, kin, foot: int) -> None:
    from mocap_fit.runs import intervals

    ext = kin.external
    on = ((ext.foot == foot) & ext.loaded).any(axis=1) if ext.foot.size else np.zeros(0, bool)
    for a, b in intervals(on):
        ax.axvspan(time[a], time[b - 1], color=PHASE_COLOURS["contact"], lw=0, zorder=0)


def _plot_sagittal(time, kin, names, trial, values, vicon_kind, unit, path, title) -> bool:
    """One row per joint (ankle, knee, hip), one column per side; False if the model has none."""
    rows = [(k, lab) for k, lab in SAGITTAL if f"{k}_l" in kin.joint_names
            or f"{k}_r" in kin.joint_names]
    if not rows:
        return False
    fig, axes = plt.subplots(len(rows), 2, figsize=(12, 2.4 * len(rows) + 1.0), sharex=True,
                             squeeze=False, constrained_layout=True)
    outputs = getattr(trial, "model_outputs", {}) or {}
    for r, (kind, label) in enumerate(rows):
        for c, (side, pre) in enumerate((("l", "L"), ("r", "R"))):
            ax = axes[r][c]
            jn = f"{kind}_{side}"
            if f"foot_{side}" in names:
                _shade_stance(ax, time, kin, names.index(f"foot_{side}"))
            if jn in kin.joint_names:
                ax.plot(time, values[:, kin.joint_names.index(jn)], color="#1f77b4", lw=1.3,
                        label="mocap-fit")
            vic = outputs.get(f"{pre}{label}{vicon_kind}")
            if vic is not None:
                y = vic[:, 0] / 1000.0 if vicon_kind == "Moment" else vic[:, 2]
                y = np.where(y == 0, np.nan, y)  # Vicon writes 0 where it did not compute
                ax.plot(time, y, color="#ff7f0e", lw=1.0, label="Vicon Plug-in Gait")
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set_title(f"{jn}", fontsize=9)
            ax.set_ylabel(unit)
            ax.grid(True, alpha=0.3)
        axes[r][1].legend(fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("time (s); stance on a plate shaded")
    fig.suptitle(title, fontsize=12)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def plot_residuals(time, kin, mass: float, gravity: float, path: Path, title: str) -> None:
    """|F_res| and |M_res| before and after, log scale, with RRA's guidelines marked."""
    fig, axes = plt.subplots(2, 1, figsize=(11, 6), sharex=True, constrained_layout=True)
    for ax, key, unit in ((axes[0], "force", "N"), (axes[1], "moment", "N m")):
        for name, res, colour in (("before", kin.before, "#d62728"),
                                  ("after", kin.after, "#1f77b4")):
            ax.semilogy(time, _floor(np.linalg.norm(getattr(res, key), axis=-1)), color=colour,
                        lw=1.1, label=name)
        if key == "force":
            ax.axhspan(10.0, 25.0, color="#2ca02c", alpha=0.15, lw=0,
                       label="RRA guideline, peak 10-25 N")
            ax.axhline(0.01 * mass * gravity, color="#2ca02c", ls="--", lw=0.8,
                       label="1 % of body weight")
        else:
            ax.axhline(75.0, color="#2ca02c", ls="--", lw=0.8, label="RRA guideline, peak 75 N m")
        ax.set_ylabel(f"|residual {key}| ({unit})")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time (s); blank where a contact is not measured")
    fig.suptitle(title, fontsize=12)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def kinetic_plots(time, kin, model, trial, phases, folder: Path, name: str) -> list[Path]:
    """``joint_moments.png``, ``joint_powers.png`` and ``residuals.png`` into ``folder``
    (``name``: the trial's name for the titles); returns the paths in that order."""
    del phases  # the stance on a plate is shaded instead of the phases
    names = model.names
    paths = [folder / "joint_moments.png", folder / "joint_powers.png",
             folder / "residuals.png"]
    for path, values, what, unit in ((paths[0], kin.normalised[..., 0], "Moment", "N m/kg"),
                                     (paths[1], kin.power, "Power", "W/kg")):
        label = "sagittal joint moments (internal, extensor +)" if what == "Moment" else \
            "joint powers (generation +)"
        if not _plot_sagittal(time, kin, names, trial, values, what, unit, path,
                              f"{name}: {label}"):
            _empty(path, f"{name}: no ankle, knee or hip joint")
    plot_residuals(time, kin, kin.mass, float(np.linalg.norm(kin.gravity)), paths[2],
                   f"{name}: residual wrench (whole-body Newton-Euler)")
    return paths


def _empty(path: Path, title: str) -> None:
    fig = plt.figure(figsize=(6, 2))
    fig.suptitle(title)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_cycles(res, path: Path) -> bool:
    """The gait report's picture: hip, knee and ankle flexion (top) and their sagittal moments
    (bottom, N m/kg, where a plate measures the stance: each point over the cycles that have it)
    over 0-100 % of the gait cycle, mean ± SD of each side's complete cycles (left red, right
    blue), the mean foot off marked.
    False (nothing written) without a complete cycle."""
    from mocap_fit.fit.gait import N_POINTS, cycles, normalise_cycles

    names, ang = res.joint_angles()
    kin = res.kinetics()
    rate = res.trial.rate
    pct = np.arange(N_POINTS)
    sides = {s: cycles(res.events, s) for s in ("left", "right")}
    if not any(sides.values()):
        return False
    fig, axes = plt.subplots(2, 3, figsize=(13, 7), constrained_layout=True, squeeze=False)
    colours = {"left": "#d62728", "right": "#1f77b4"}
    for col, joint in enumerate(("hip", "knee", "ankle")):
        for side, cyc in sides.items():
            name = f"{joint}_{side[0]}"
            if not cyc or name not in names:
                continue
            j = names.index(name)
            spans = [(c["start"], c["end"]) for c in cyc]
            for row, series in enumerate((ang[:, j, 0], kin.normalised[:, j, 0])):
                # the moments are known where a plate measures the stance: each point's mean and
                # SD over the cycles that have it
                curves = normalise_cycles(series, rate, spans, partial=row == 1)  # (C, N)
                have = np.isfinite(curves).sum(axis=0)
                if not have.any():
                    continue
                with np.errstate(invalid="ignore"), warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    m, sd = np.nanmean(curves, axis=0), np.nanstd(curves, axis=0)
                ax = axes[row][col]
                ax.plot(pct, m, color=colours[side], lw=1.5,
                        label=f"{side} ({int(have.max())} cycles)")
                ax.fill_between(pct, m - sd, m + sd, color=colours[side], alpha=0.2, lw=0)
                off = np.mean([100.0 * (c["off"] - c["start"]) / (c["end"] - c["start"])
                               for c in cyc])
                ax.axvline(off, color=colours[side], lw=0.8, ls="--")
        axes[0][col].set_title(f"{joint} flexion (deg)", fontsize=10)
        axes[1][col].set_title(f"{joint} flexion moment (N m/kg, Plug-in Gait sign)",
                               fontsize=10)
        for row in range(2):
            axes[row][col].grid(True, alpha=0.3)
            axes[row][col].set_xlim(0, 100)
            axes[row][col].axhline(0.0, color="k", lw=0.5)
        axes[1][col].set_xlabel("% of gait cycle (dashed: foot off)")
    axes[0][2].legend(fontsize=8)
    fig.suptitle(_title(res, "gait cycles: mean ± SD"), fontsize=12)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def result_phases(res) -> list[tuple[str, float, float]]:
    """The phases of a fit as (kind, t0, t1) in seconds."""
    t = res.time
    return [(p.kind, float(t[p.start]), float(t[p.stop - 1])) for p in res.phases]


def write_plots(res, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    before, after = res.residuals(res.before), res.residuals(res.after)
    plot_joint_gaps(res, folder / "joint_gaps.png", before, after)
    plot_momentum_errors(res, folder / "momentum_errors.png", before, after)
    plot_cm_reference(res, folder / "cm_reference.png", before, after)
    plot_momentum_components(res, folder / "momentum_components.png")
    plot_grf(res, folder / "grf.png")
    plot_marker_residuals(res, folder / "marker_residuals.png", before, after)
    if res.determination is not None:
        plot_determination(res, folder / "determination.png")
    plot_joint_angles(res.time, *res.joint_angles(), result_phases(res),
                      folder / "joint_angles.png", _title(res, "joint angles (ISB, degrees)"))
    plot_cycles(res, folder / "cycles.png")
    kinetic_plots(res.time, res.kinetics(), res.model, res.trial, result_phases(res), folder,
                  Path(str(res.trial.source)).name if res.trial.source else "trial")
