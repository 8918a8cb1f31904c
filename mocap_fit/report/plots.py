"""Report plots (matplotlib, Agg): joint gaps, momentum errors, marker residuals.

Residuals are drawn on log scales with a floor at 1e-16 (rounding level), so that the "after"
curves of the exact method, at rounding error, stay visible below the "before" ones.
"""

from __future__ import annotations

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
    from mocap_fit.inspect import intervals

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


def plot_joint_gaps(res, path: Path, before=None, after=None) -> None:
    before = before or res.residuals(res.before)
    after = after or res.residuals(res.after)
    t = res.time
    names = res.problem.joint_names
    colours = plt.get_cmap("tab20")(np.linspace(0, 1, max(len(names), 2)))
    fig, axes = plt.subplots(2, 1, figsize=(11, 7.5), sharex=True, constrained_layout=True)
    for ax, key, unit, label in ((axes[0], "gap", "m", "joint gap |Δr|"),
                                 (axes[1], "gap_velocity", "m/s", "gap velocity |Δv|")):
        for j in range(len(names)):
            ax.plot(t, _floor(before[key][:, j]), color=colours[j], lw=1.0, alpha=0.55)
            ax.plot(t, _floor(after[key][:, j]), color=colours[j], lw=1.6, ls="--")
        ax.set_yscale("log")
        ax.set_ylabel(f"{label} ({unit})")
        ax.grid(True, which="major", alpha=0.3)
        bmax, amax = _nanmax(before[key]), _nanmax(after[key])
        ax.set_title(f"{label}: max before {bmax:.3g} {unit}, after {amax:.3g} {unit}",
                     fontsize=10)
    axes[1].set_xlabel("time (s)")
    handles = [plt.Line2D([], [], color=colours[j], lw=2) for j in range(len(names))]
    handles += [plt.Line2D([], [], color="k", lw=1, alpha=0.55),
                plt.Line2D([], [], color="k", lw=1.6, ls="--")]
    fig.legend(handles, list(names) + ["before (independent fit)", "after"], loc="outside right",
               fontsize=8, frameon=False)
    fig.suptitle(_title(res, "joint gaps before and after"), fontsize=12)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_momentum_errors(res, path: Path, before=None, after=None) -> None:
    before = before or res.residuals(res.before)
    after = after or res.residuals(res.after)
    t = res.time
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True, constrained_layout=True)
    rows = (("P", "CM position error |P|", "m"), ("L", "linear momentum error |ΔL|", "kg m/s"),
            ("H", "angular momentum error |ΔH|", "kg m²/s"))
    for ax, (key, label, unit) in zip(axes, rows, strict=True):
        _shade_phases(ax, res)
        b, a = before[key], after[key]
        if np.isfinite(b).any() or np.isfinite(a).any():
            ax.plot(t, _floor(b), color="#d62728", lw=1.2, label="before (independent fit)")
            ax.plot(t, _floor(a), color="#1f77b4", lw=1.6, label="after")
            ax.set_yscale("log")
            ax.set_title(f"{label}: max before {_nanmax(b):.3g}, after {_nanmax(a):.3g} "
                         f"{unit}", fontsize=10)
        else:
            ax.text(0.5, 0.5, "no CM or momentum reference (no flight phase, no force plates)",
                    transform=ax.transAxes, ha="center", va="center", color="0.4")
            ax.set_title(label, fontsize=10)
        ax.set_ylabel(unit)
        ax.grid(True, alpha=0.3)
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
    before = before or res.residuals(res.before)
    after = after or res.residuals(res.after)
    t = res.time
    names = res.problem.names
    n = len(names)
    fig, axes, cols = _segment_grid(n)
    for k, name in enumerate(names):
        ax = axes[k // cols][k % cols]
        with np.errstate(all="ignore"):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                b = np.sqrt(np.nanmean(before["marker"][:, k] ** 2, axis=-1)) * 1000
                a = np.sqrt(np.nanmean(after["marker"][:, k] ** 2, axis=-1)) * 1000
        _shade_weak(ax, res, k)
        ax.plot(t, b, color="#d62728", lw=1.0, label="before")
        ax.plot(t, a, color="#1f77b4", lw=1.3, label="after")
        ax.set_title(f"{name}: RMS {np.nanmean(a):.1f} mm", fontsize=9)
        ax.grid(True, alpha=0.3)
        if k % cols == 0:
            ax.set_ylabel("marker residual (mm)")
    axes[0][0].legend(fontsize=8)
    _finish_grid(fig, axes, n, cols, path, _title(
        res, "marker residuals per segment (RMS over the segment's markers)"), 12)


def write_plots(res, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    before, after = res.residuals(res.before), res.residuals(res.after)
    plot_joint_gaps(res, folder / "joint_gaps.png", before, after)
    plot_momentum_errors(res, folder / "momentum_errors.png", before, after)
    plot_marker_residuals(res, folder / "marker_residuals.png", before, after)
    if res.determination is not None:
        plot_determination(res, folder / "determination.png")
