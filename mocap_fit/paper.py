"""Reproduction of Lee, Flashner & McNitt-Gray (2011), section 4: ``mocap-fit paper``.

1. The single-frame experiment (section 4.1): at t = 0.2 s every link's CM is shifted by 0.1 m in
   x and the link rotated by 10° (in the plane); Algo_p is run on that frame for several exponent
   choices γ = (γ1, γ2, γ3), recording the max joint gap and |P| after each weighting iteration, and
   the final configuration is compared with the nominal one.
2. The whole noisy trial (section 4.2, marker noise N(1 cm, 1 cm²) per coordinate): the independent
   fit (before), the paper's method (Algo_p + Algo_v) and the exact method, with the paper's
   reported figures beside ours and errors against the simulator's ground truth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mocap_fit.fit.kinematics import joint_gaps
from mocap_fit.fit.problem import build_problem
from mocap_fit.fit.stage1 import Schedule, algo_p
from mocap_fit.geometry.quaternion import matrix_to_quat, quat_to_matrix
from mocap_fit.simulate import planar3
from mocap_fit.trial import Trial

GAMMAS = [(5, 2, 2), (2, 2, 2), (2, 5, 5), (5, 5, 5), (1, 1, 1)]
PAPER = {"gap": 1e-13, "gap_velocity": 0.02, "P": 1e-15, "L": 1e-11, "H": 5e-2}


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def single_frame(time_s: float = 0.2, shift: float = 0.1, angle_deg: float = 10.0,
                 gammas=GAMMAS) -> dict:
    """The perturbation experiment; returns per-γ histories and final errors."""
    truth = planar3.simulate()
    model = planar3.model()
    k = int(round(time_s * planar3.Planar3Params().rate))
    R = truth.R[k].copy()
    r = truth.r[k].copy()
    Rp = np.einsum("ab,sbc->sac", _rot_y(-np.radians(angle_deg)), R)  # θ + 10° in the plane
    rp = r + np.array([shift, 0.0, 0.0])
    x = np.stack([rp[s] + Rp[s] @ a for s, seg in enumerate(model.segments)
                  for a in seg.markers.values()])
    labels = [lab for seg in model.segments for lab in seg.markers]
    trial = Trial(labels=labels, rate=100.0, markers=x[None])
    prob = build_problem(model, trial)
    ref_com = truth.com[k][None]
    out = {"time_s": time_s, "runs": []}
    for gamma, with_p in [(g, True) for g in gammas] + [(gammas[0], False)]:
        res = algo_p(prob, ref_com if with_p else None, np.ones(1, dtype=bool) if with_p
                     else None, Schedule(gamma=tuple(map(float, gamma))), record=True)
        Rf = quat_to_matrix(res.q)[0]
        ang = np.degrees(2 * np.arccos(np.clip(np.abs(np.einsum(
            "si,si->s", res.q[0], matrix_to_quat(R))), 0, 1)))
        out["runs"].append({
            "gamma": gamma, "with_P": with_p, "history": res.history,
            "R": Rf, "r": res.r[0],
            "cm_error_m": np.linalg.norm(res.r[0] - r, axis=-1).tolist(),
            "angle_error_deg": ang.tolist(),
            "final_gap_max_m": float(np.linalg.norm(joint_gaps(prob, Rf[None], res.r),
                                                    axis=-1).max())})
    initial = np.linalg.norm(joint_gaps(prob, Rp[None], rp[None]), axis=-1)
    out["initial_gap_max_m"] = float(initial.max())
    out["nominal"] = {"R": R, "r": r}
    out["perturbed"] = {"R": Rp, "r": rp}
    return out


def whole_trial(seed: int = 0) -> dict:
    """Fit the paper's noisy trial with both methods; metrics and ground-truth errors."""
    from mocap_fit.pipeline import fit_trial

    truth = planar3.simulate()
    trial = planar3.noisy_trial(truth, seed=seed)
    trial.source = Path("planar3.c3d")
    model = planar3.model()
    out = {}
    for method in ("paper", "exact"):
        res = fit_trial(trial, model=model, method=method, flight=[(0.0, trial.duration)])
        out[method] = res
    return {"truth": truth, "results": out}


def truth_errors(state, truth, prob) -> dict:
    from mocap_fit.fit.kinematics import angular_momentum

    q = state.q
    ok = np.isfinite(q).all(axis=-1)
    d = np.abs(np.einsum("fsi,fsi->fs", np.nan_to_num(q), truth.q)).clip(0, 1)
    ang = np.where(ok, np.degrees(2 * np.arccos(d)), np.nan)
    h = angular_momentum(prob, state.R, state.r, state.w, state.v)
    return {"orientation_deg_mean": float(np.nanmean(ang)),
            "cm_mm_mean": float(np.nanmean(np.linalg.norm(state.r - truth.r, axis=-1)) * 1e3),
            "omega_rmse_rad_s": float(np.sqrt(np.nanmean((state.w - truth.w) ** 2))),
            "H_error_max": float(np.nanmax(np.linalg.norm(h - truth.H, axis=-1)))}


def table(whole: dict) -> str:
    """The markdown table: the paper's figures beside ours."""
    res_p, res_e = whole["results"]["paper"], whole["results"]["exact"]
    truth = whole["truth"]
    sp, se = res_p.summary(), res_e.summary()
    bp = sp["before"]
    rows = [("max joint gap \\|Δr\\| (m)", "joint_gap_max_m", "< 1e-13"),
            ("max gap velocity \\|Δv\\| (m/s)", "joint_gap_velocity_max_m_s", "< 0.02"),
            ("max \\|P\\| (m)", "P_max_m", "< 1e-15"),
            ("max \\|ΔL\\| (kg m/s)", "L_max_kg_m_s", "< 1e-11"),
            ("max \\|ΔH\\| (kg m²/s)", "H_max_kg_m2_s", "< 5e-2")]

    def f(v):
        return "n/a" if v is None else f"{v:.2e}"

    lines = ["| quantity | paper (reported) | before (independent fit) | paper method (ours) | "
             "exact method (ours) |", "|---|---|---|---|---|"]
    for name, key, reported in rows:
        lines.append(f"| {name} | {reported} | {f(bp[key])} | {f(sp['after'][key])} | "
                     f"{f(se['after'][key])} |")
    tb = truth_errors(res_p.before, truth, res_p.problem)
    tp = truth_errors(res_p.after, truth, res_p.problem)
    te = truth_errors(res_e.after, truth, res_e.problem)
    for name, key, fmt in (("orientation error vs truth, mean (deg)", "orientation_deg_mean",
                            "{:.2f}"),
                           ("CM position error vs truth, mean (mm)", "cm_mm_mean", "{:.2f}"),
                           ("angular-velocity RMSE vs truth (rad/s)", "omega_rmse_rad_s",
                            "{:.3f}"),
                           ("max \\|H − H_true\\| (kg m²/s)", "H_error_max", "{:.3f}")):
        lines.append(f"| {name} | — | {fmt.format(tb[key])} | {fmt.format(tp[key])} | "
                     f"{fmt.format(te[key])} |")
    return "\n".join(lines)


def write_report(out_dir: Path) -> str:
    """Run both experiments; write paper.md, single_frame.csv and plots; return the table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    (out_dir / "plots").mkdir(parents=True, exist_ok=True)
    sf = single_frame()
    whole = whole_trial()
    md = table(whole)
    rows = ["gamma,kappa,W1,W2,W3,self_iterations,gap_max_m,P_max_m"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    for run in sf["runs"]:
        if not run["with_P"]:
            continue
        g = "-".join(str(x) for x in run["gamma"])
        ks = [h["kappa"] for h in run["history"]]
        axes[0].semilogy(ks, [max(h["gap_max_m"], 1e-17) for h in run["history"]], "o-",
                         label=f"γ = ({g.replace('-', ', ')})")
        axes[1].semilogy(ks, [max(h["P_max_m"], 1e-17) for h in run["history"]], "o-")
        for h in run["history"]:
            rows.append(f"{g},{h['kappa']},{h['W1']:.3g},{h['W2']:.3g},{h['W3']:.3g},"
                        f"{h['self_iterations']},{h['gap_max_m']:.6g},{h['P_max_m']:.6g}")
    axes[0].set(xlabel="weighting iteration κ", ylabel="max joint gap (m)",
                title=f"single frame t = 0.2 s: joint gaps (start {sf['initial_gap_max_m']:.3f} m)")
    axes[1].set(xlabel="weighting iteration κ", ylabel="|P| (m)", title="CM error |P|")
    axes[0].legend(fontsize=8)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    fig.savefig(out_dir / "plots" / "single_frame_convergence.png", dpi=110)
    plt.close(fig)
    (out_dir / "single_frame.csv").write_text("\n".join(rows) + "\n")
    # configuration vs nominal (the paper's figure 4)
    fig, ax = plt.subplots(figsize=(8, 5), constrained_layout=True)
    nom = sf["nominal"]
    lens = planar3.Planar3Params().lengths
    first = sf["runs"][0]
    free = sf["runs"][-1]
    configs = ((nom["r"], nom["R"], "k-", "nominal"),
               (sf["perturbed"]["r"], sf["perturbed"]["R"], "r:", "perturbed (measured)"),
               (first["r"], first["R"], "b--", f"fitted, γ = {tuple(first['gamma'])}, with P"),
               (free["r"], free["R"], "g-.", "fitted, no CM constraint"))
    for r_, R_, style, label in configs:
        for s in range(3):
            u = R_[s] @ np.array([lens[s] / 2, 0, 0])
            ax.plot([r_[s, 0] - u[0], r_[s, 0] + u[0]], [r_[s, 2] - u[2], r_[s, 2] + u[2]], style,
                    lw=3, label=label if s == 0 else None)
    ax.set(xlabel="x (m)", ylabel="z (m)", title="three-link configuration at t = 0.2 s",
           aspect="equal")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=9, frameon=False)
    fig.savefig(out_dir / "plots" / "single_frame_configuration.png", dpi=110)
    plt.close(fig)
    # whole-trial plots (joint gaps, momentum errors) of both methods
    from mocap_fit.report.plots import plot_joint_gaps, plot_momentum_errors

    for method, res in whole["results"].items():
        plot_joint_gaps(res, out_dir / "plots" / f"trial_joint_gaps_{method}.png")
        plot_momentum_errors(res, out_dir / "plots" / f"trial_momentum_{method}.png")
    text = ["# Reproduction of Lee, Flashner & McNitt-Gray (2011), three-link planar flight", "",
            "Noisy trial (marker noise N(1 cm, 1 cm²) per coordinate, seed 0), 101 frames at "
            "100 Hz; `mocap-fit paper` regenerates this file.", "", md, "",
            "Single-frame experiment (t = 0.2 s, CMs shifted 0.1 m in x, links rotated 10°): "
            "see `single_frame.csv` and `plots/`.", ""]
    text += ["With the CM constraint (the nominal CM) the fit brings the CMs and the in-plane "
             "link angles back close to the nominal configuration (plots/"
             "single_frame_configuration.png), but the rigidly shifted markers cannot all be "
             "matched with the CM held there, so the links roll about their own axes (the angle "
             "errors below are dominated by that roll); without the constraint (last line) the "
             "angles stay within the 10° perturbation and the CMs keep the 0.1 m shift.", ""]
    for run in sf["runs"]:
        text.append(f"- γ = {tuple(run['gamma'])}"
                    f"{'' if run['with_P'] else ', no CM constraint'}: final max gap "
                    f"{run['final_gap_max_m']:.2e} m, CM error vs nominal "
                    f"{max(run['cm_error_m']) * 1000:.1f} mm, angle error "
                    f"{max(run['angle_error_deg']):.2f}°")
    (out_dir / "paper.md").write_text("\n".join(text) + "\n")
    return md

