"""The robust experiment's figures (Fig. 1 a–c of the paper) from its analysed runs."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np

from e2eqp_cli.baselines.family import FAMILY_GRID, N_OMEGA, family_freq_gains, family_params


# ------------------------------------------------------------------------------------ figures
def _save(fig, path: Path, copies=()) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    for d in copies:
        d = Path(d) / "figures"
        d.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, d / path.name)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def fig_1a(r2: dict, rinf: dict, base: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for ax, r, Kref, lab in (
        (axes[0], r2, base["K_H2"], "H2"),
        (axes[1], rinf, base["K_Hinf"], "H∞"),
    ):
        its, Ks = r["gain_history"]["iterations"], np.asarray(r["gain_history"]["K"])
        for j, c in enumerate(("C0", "C1")):
            ax.plot(its, Ks[:, 0, j], color=c, label=f"learned K[{j + 1}]")
            ax.axhline(
                Kref[0, j], color=c, ls="--", lw=1, label=f"K_{lab}[{j + 1}] = {Kref[0, j]:.3f}"
            )
        K = np.asarray(r["gain_K"])[0]
        ax.set_title(
            f"{lab}-type objective: K_θ = [{K[0]:.3f}, {K[1]:.3f}]\n"
            f"true ‖T‖₂ = {r['h2_norm']:.4f}, ‖T‖∞ = {r['hinf_norm']:.4f}",
            fontsize=9,
        )
        ax.set_xlabel("iteration")
        ax.set_ylabel("gain entry")
        ax.legend(fontsize=7)
    ax = axes[2]
    from e2eqp_cli.baselines import closed_loop, double_integrator, freq_gain

    A, B, Bw = double_integrator(1.0, 0.0, 0.1)
    Qe, Re = np.asarray(r2["weights"]["Q_e"]), np.asarray(r2["weights"]["R_e"])
    om = np.linspace(0, math.pi, 1024)
    for K, lab, st in (
        (np.asarray(r2["gain_K"]), "learned (H2-type)", "C0-"),
        (base["K_H2"], "K_H2", "C0--"),
        (np.asarray(rinf["gain_K"]), "learned (H∞-type)", "C1-"),
        (base["K_Hinf"], "K_H∞", "C1--"),
    ):
        ax.semilogx(om[1:], freq_gain(*closed_loop(A, B, Bw, K, Qe, Re), om[1:]), st, label=lab)
    for r, c, lab in ((r2, "C0", "H2"), (rinf, "C1", "H∞")):
        if "bank" in r:
            w, g = np.asarray(r["bank"]["omega"]), np.asarray(r["bank"]["sqrt_G"])
            ax.semilogx(
                w[1:], g[1:], ".", color=c, ms=4, label=f"sampled √G_j ({lab}-type, final θ)"
            )
    ax.axhline(
        base["gamma_min"], color="k", lw=0.8, ls=":", label=f"γ_min = {base['gamma_min']:.4f}"
    )
    ax.set_xlabel("ω (rad/sample)")
    ax.set_ylabel(r"$\sigma_{\max}\,T(e^{i\omega})$")
    ax.set_title("closed-loop gain w → e (nominal plant)", fontsize=9)
    ax.legend(fontsize=7)
    fig.suptitle("Fig. 1a: recovery of K_θ under H2- and H∞-type objectives", fontsize=10)
    fig.tight_layout()
    return _save(fig, path, [r2["run"], rinf["run"]])


def fig_1b(reps: list[dict], path: Path, ref: dict | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    x = [r["true_cost"]["mean"] for r in reps]
    y = [r["true_cost"]["max"] for r in reps]
    xs = [r["sampled_cost"]["mean"] for r in reps]
    ys = [r["sampled_cost"]["max"] for r in reps]
    for ax, (a, b), lab in (
        (axes[0], (x, y), f"true (exact, {FAMILY_GRID}×{FAMILY_GRID} family grid)"),
        (axes[1], (xs, ys), "sampled (training plants and initial states)"),
    ):
        ax.plot(a, b, "o-", color="C2")
        for r, ai, bi in zip(reps, a, b, strict=True):
            ax.annotate(
                f"β={r['beta']:g}", (ai, bi), textcoords="offset points", xytext=(5, 4), fontsize=8
            )
        ax.set_xlabel("average-case cost over the family")
        ax.tick_params(axis="x", labelrotation=30)
        ax.set_ylabel("worst-case cost over the family")
        ax.set_title(lab, fontsize=9)
    if ref is not None:
        axes[0].plot([ref["mean"]], [ref["max"]], "k*", label="K_H2 (nominal LQR)")
        axes[0].legend(fontsize=8)
    fig.suptitle(
        "Fig. 1b: entropic risk over the plant family traces average vs worst case", fontsize=10
    )
    fig.tight_layout()
    return _save(fig, path, [r["run"] for r in reps])


def fig_1c(rrob: dict, wc: dict, base: dict, path: Path, setting: dict, Qe, Re) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 4.2), gridspec_kw={"width_ratios": [1.1, 1]})
    labels = ["learned\nmax-max", "LMI\n(true)", "LMI\n(certified)", "nominal\nK_H∞", "K_H2"]
    vals = [
        rrob["worst_case_hinf"]["value"],
        wc["LMI"]["value"],
        base["gamma_cert"],
        wc["Hinf"]["value"],
        wc["H2"]["value"],
    ]
    colors = ["C2", "C0", "C9", "C1", "C3"]
    bars = ax.bar(labels, vals, color=colors)
    for bar, v in zip(bars, vals, strict=True):
        ax.text(
            bar.get_x() + bar.get_width() / 2, v, f"{v:.4f}", ha="center", va="bottom", fontsize=8
        )
    ax.axhline(
        base["gamma_min"],
        color="k",
        ls=":",
        lw=0.8,
        label=f"nominal γ_min = {base['gamma_min']:.4f}",
    )
    ax.set_ylim(min(vals + [base["gamma_min"]]) * 0.95, max(vals) * 1.04)
    ax.set_ylabel(f"worst-case H∞ norm over the family ({FAMILY_GRID}×{FAMILY_GRID} grid)")
    ax.set_title(
        f"sampled max-max objective √L = {rrob['sampled_norm']:.4f} "
        f"({rrob['sampled_vs_true_rel'] * 100:+.2f}% vs its true worst case)",
        fontsize=9,
    )
    ax.legend(fontsize=8)
    # where the worst case sits: max over c of the peak gain, as a function of b
    params = family_params(setting["b_range"], setting["c_range"])
    om = np.linspace(0.0, math.pi, N_OMEGA)
    bs = np.unique(params[:, 0])
    lo = math.inf
    for K, lab, c in (
        (np.asarray(rrob["gain_K"]), "learned max-max", "C2"),
        (base["K_LMI"], "LMI", "C0"),
        (base["K_Hinf"], "nominal K_H∞", "C1"),
    ):
        peak = family_freq_gains(K, params, setting["dt"], Qe, Re, om).max(axis=1)
        curve = [peak[params[:, 0] == b].max() for b in bs]
        lo = min(lo, min(curve))
        ax2.plot(bs, curve, color=c, label=lab)
    ax2.axhline(
        base["gamma_cert"],
        color="C9",
        ls="--",
        lw=0.8,
        label=f"LMI certificate {base['gamma_cert']:.4f}",
    )
    ax2.set_xlabel("input gain b (max over damping c)")
    ax2.set_ylabel("H∞ norm")
    ax2.set_ylim(
        lo - 0.02 * (max(vals[:4]) - lo) - 1e-3, max(vals[:4]) + 0.05 * (max(vals[:4]) - lo) + 1e-3
    )
    ax2.legend(fontsize=8)
    ax2.set_title(
        f"worst case over c ∈ [{setting['c_range'][0]:g}, {setting['c_range'][1]:g}] per b",
        fontsize=9,
    )
    fig.suptitle(
        "Fig. 1c: worst-case disturbance amplification across the uncertain plant family",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, path, [rrob["run"]])
