"""The paper's §III-B (Fig. 1 a–c): robust-control objectives recovered by the outer loss.

Four specs on the double integrator, all with the unconstrained MPC QP (action exactly linear,
``u = −K_θ x``), each compared with a classical design computed independently (numpy/scipy/
cvxpy in `e2eqp_cli.baselines`, never the torch pipeline):

- `di_h2`:  trapezoid mean of the sinusoid bank's squared gains  ->  K_H2 (dlqr), its H2 norm;
- `di_hinf`: max over the bank  ->  γ_min of static state feedback (game Riccati bisection);
- `di_entropic`: quadratic cost from random initial states, entropic risk over a plant grid,
  swept over β  ->  the average- vs worst-case Pareto front over the family;
- `di_robust_hinf`: max over plants × bank  ->  true worst-case H∞ over the family, against the
  common-Lyapunov LMI gain (certified bound and true value), the nominal K_H∞ and K_H2.

The learned gain is read off the policy exactly: ``K_θ = −[u(e_1) − u(0), …, u(e_n) − u(0)]``.
"True" norms are exact (Lyapunov / frequency sweep with Bruinsma–Steinbuch refinement), and
worst cases run over a 41×41 grid of the family, finer than the training grid.

This module analyses runs and writes the section; reading a run is `robust_runs.py`, the family
norms and classical designs are `e2eqp_cli/baselines/family.py`, the figures `robust_figures.py`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from e2eqp_cli.baselines.family import (  # noqa: F401  (the family analysis lives beside the baselines)
    FAMILY_GRID,
    N_OMEGA,
    _family_matrices,
    family_freq_gains,
    family_params,
    family_worst_hinf,
    nominal_norms,
    quadratic_costs,
)
from e2eqp_cli.baselines.family import design_baselines as baselines
from e2eqp_cli.experiments.robust_figures import _save, fig_1a, fig_1b, fig_1c  # noqa: F401
from e2eqp_cli.experiments.robust_runs import (  # noqa: F401  (reading a run)
    _empirical_second_moment,
    _weight,
    gain_history,
    load_run,
    loss_weights,
    plant_setting,
    policy_gain,
    sampled_objective,
    second_moment,
    set_theta,
)

NAME = "robust"
TITLE = "Robust control on the double integrator (§III-B, Fig. 1 a–c)"

SPECS = ("di_h2.yaml", "di_hinf.yaml", "di_entropic.yaml", "di_robust_hinf.yaml")


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def analyse_run(run_dir: Path, base: dict | None = None, history: bool = True) -> dict:
    """Everything the report needs about one run; writes `report.json` into the run directory."""
    from e2eqp_cli.runs import RunDir

    ls, exp = load_run(run_dir)
    spec = ls.spec
    s = plant_setting(spec)
    W1, W2 = loss_weights(spec)
    K = policy_gain(exp.policy, exp.plant.nx)
    rep: dict = {
        "spec": spec.name,
        "run": str(run_dir),
        "gain_K": K,
        "loss": spec.objective.loss.kind,
        "rho_w": spec.objective.over_disturbances.kind,
        "rho_p": spec.objective.over_plants.kind,
    }
    if spec.objective.over_plants.kind == "entropic":
        rep["beta"] = spec.objective.over_plants.beta
    L, J = sampled_objective(exp, spec)
    rep["sampled_objective"] = L
    if spec.objective.loss.kind == "gain_ratio":
        rep.update(nominal_norms(K, s, W1, W2))
        rep["weights"] = {"Q_e": W1, "R_e": W2}
        # the sampled objective approximates a squared norm: compare √L with the true norm
        rho_w = spec.objective.over_disturbances.kind
        if not s["family"]:
            true = (
                rep["h2_norm"]
                if rho_w == "trapezoid_mean"
                else rep["hinf_norm"]
                if rho_w == "max"
                else None
            )
            if true is not None:
                rep["sampled_norm"] = math.sqrt(L)
                rep["sampled_vs_true_rel"] = math.sqrt(L) / true - 1.0
            lo, hi = spec.disturbance.omega_range
            rep["bank"] = {"omega": np.linspace(lo, hi, J.shape[1]), "sqrt_G": np.sqrt(J[0])}
    else:
        A_nom = nominal_norms(K, s, np.eye(2), np.eye(1))
        rep.update(
            {
                "h2_norm": A_nom["h2_norm"],
                "hinf_norm": A_nom["hinf_norm"],
                "hinf_omega": A_nom["hinf_omega"],
                "spectral_radius": A_nom["spectral_radius"],
                "norm_weights": "Q_e = I, R_e = 1",
            }
        )
        rep["weights"] = {"Q": W1, "R": W2}
    if s["family"]:
        Qe, Re = (W1, W2) if spec.objective.loss.kind == "gain_ratio" else (np.eye(2), np.eye(1))
        wc = family_worst_hinf(K, s["b_range"], s["c_range"], s["dt"], Qe, Re)
        rep["worst_case_hinf"] = wc
        rep["family"] = {
            "b_range": s["b_range"],
            "c_range": s["c_range"],
            "grid": f"{FAMILY_GRID}×{FAMILY_GRID}",
        }
        if (
            spec.objective.loss.kind == "gain_ratio"
            and spec.objective.over_disturbances.kind == "max"
            and spec.objective.over_plants.kind == "max"
        ):
            rep["sampled_norm"] = math.sqrt(L)
            rep["sampled_vs_true_rel"] = math.sqrt(L) / wc["value"] - 1.0
        if spec.objective.loss.kind == "quadratic":
            S0 = second_moment(spec.initial_state)
            Jf = quadratic_costs(K, family_params(s["b_range"], s["c_range"]), s["dt"], W1, W2, S0)
            Jm = J.mean(axis=1)  # ρ_w = mean over initial states (sampled, finite horizon)
            rep["true_cost"] = {
                "mean": float(Jf.mean()),
                "max": float(Jf.max()),
                "grid": f"{FAMILY_GRID}×{FAMILY_GRID}",
                "E_x0x0T": S0,
            }
            rep["sampled_cost"] = {
                "mean": float(Jm.mean()),
                "max": float(Jm.max()),
                "plants": int(len(Jm)),
                "initial_states": int(J.shape[1]),
                "horizon_s": spec.objective.horizon * s["dt"],
                "E_x0x0T_hat": _empirical_second_moment(exp, spec),
            }
    if base is not None:
        rep["baselines"] = {k: v for k, v in base.items()}
    if history:
        its, Ks = gain_history(run_dir, exp)
        rep["gain_history"] = {"iterations": its, "K": Ks}
    RunDir(run_dir).write_json(Path(run_dir) / "report.json", _jsonable(rep))
    return rep


# ----------------------------------------------------------------------------------- reproduce
def _quick_overrides(name: str) -> list[str]:
    """Reduced budgets: a coarser bank (17 frequencies; window 32 = 2·16 whole periods), fewer
    iterations. Still end to end; numbers are not the full-budget ones."""
    if name == "di_h2":
        return ["train.iterations=15", "disturbance.n_frequencies=17", "objective.horizon=132"]
    if name == "di_hinf":
        return ["train.iterations=15", "disturbance.n_frequencies=17", "objective.horizon=232"]
    if name == "di_robust_hinf":
        return [
            "train.iterations=15",
            "disturbance.n_frequencies=17",
            "objective.horizon=232",
            "train.plants=2",
        ]
    if name == "di_entropic":
        return ["train.iterations=15", "train.rollouts=8"]
    return []


def _monotone(avg, worst) -> bool:
    """Average-case cost non-decreasing and worst-case cost non-increasing along increasing β."""
    return bool(np.all(np.diff(avg) >= 0) and np.all(np.diff(worst) <= 0))


def _rel(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)) / np.abs(np.asarray(b))))


def reproduce(ctx) -> dict:
    q = ctx.quick
    ov = (lambda n: _quick_overrides(n)) if q else (lambda n: [])
    figdir = ctx.out_dir / "figures"
    claims: list[dict] = []

    run_h2 = ctx.train("di_h2.yaml", ov("di_h2"))
    run_inf = ctx.train("di_hinf.yaml", ov("di_hinf"))
    ls_rob = ctx.load("di_robust_hinf.yaml", ov("di_robust_hinf"))
    s = plant_setting(ls_rob.spec)
    Qe, Re = loss_weights(ls_rob.spec)
    base = baselines(s, Qe, Re)
    base_json = _jsonable({k: v for k, v in base.items()})

    # ---- Fig. 1a
    r2 = analyse_run(run_h2, base_json)
    rinf = analyse_run(run_inf, base_json)
    K2 = base["K_H2"]
    h2_opt = base["nominal_K_H2"]["h2_norm"]
    e_K = _rel(r2["gain_K"], K2)
    e_h2 = r2["h2_norm"] / h2_opt - 1.0
    claims.append(
        {
            "claim": "H2-type objective recovers K_H2 (entries within a few %)",
            "paper": "Fig. 1a: approximates K_H2",
            "measured": f"K_θ = [{r2['gain_K'][0][0]:.4f}, {r2['gain_K'][0][1]:.4f}] vs K_H2 = [{K2[0, 0]:.4f}, {K2[0, 1]:.4f}]: max entry error {e_K * 100:.2f}%",
            "holds": bool(e_K <= 0.05),
        }
    )
    claims.append(
        {
            "claim": "learned H2-type gain: true H2 norm within 0.5% of the optimum",
            "paper": "Fig. 1a",
            "measured": f"‖T‖₂ = {r2['h2_norm']:.5f} vs {h2_opt:.5f} ({e_h2 * 100:+.3f}%); sampled √L = {r2['sampled_norm']:.5f} ({r2['sampled_vs_true_rel'] * 100:+.3f}% vs its true norm)",
            "holds": bool(abs(e_h2) <= 0.005),
        }
    )
    gmin = base["gamma_min"]
    e_inf = rinf["hinf_norm"] / gmin - 1.0
    Ki = base["K_Hinf"]
    claims.append(
        {
            "claim": "H∞-type objective: learned gain's true H∞ norm within 1% of γ_min",
            "paper": "Fig. 1a: approximates K_H∞",
            "measured": f"‖T‖∞ = {rinf['hinf_norm']:.5f} vs γ_min = {gmin:.5f} ({e_inf * 100:+.2f}%); K_θ = [{rinf['gain_K'][0][0]:.3f}, {rinf['gain_K'][0][1]:.3f}] vs K_H∞ = [{Ki[0, 0]:.3f}, {Ki[0, 1]:.3f}] (the optimum is flat); sampled √L = {rinf['sampled_norm']:.5f} ({rinf['sampled_vs_true_rel'] * 100:+.2f}% vs true)",
            "holds": bool(e_inf <= 0.01),
        }
    )
    figs = [fig_1a(r2, rinf, base, figdir / "fig1a_h2_hinf_gains.png")]

    # ---- Fig. 1b: the β sweep
    ls_ent = ctx.load("di_entropic.yaml", ov("di_entropic"))
    betas = (
        list(ls_ent.spec.sweep.values)
        if ls_ent.spec.sweep is not None
        else [ls_ent.spec.objective.over_plants.beta]
    )
    if q and len(betas) > 3:  # quick: the smallest, a middle and the largest β
        betas = sorted(betas)
        betas = [betas[0], betas[len(betas) // 2], betas[-1]]
    reps_b = []
    for beta in betas:
        run = ctx.train(
            "di_entropic.yaml",
            ov("di_entropic") + [f"objective.over_plants.beta={beta}"],
            label=f"di_entropic β={beta:g}",
        )
        reps_b.append(analyse_run(run, None, history=False))
    reps_b.sort(key=lambda r: r["beta"])
    se = plant_setting(ls_ent.spec)
    Qc, Rc = loss_weights(ls_ent.spec)
    Jref = quadratic_costs(
        K2,
        family_params(se["b_range"], se["c_range"]),
        se["dt"],
        Qc,
        Rc,
        second_moment(ls_ent.spec.initial_state),
    )
    figs.append(
        fig_1b(
            reps_b,
            figdir / "fig1b_entropic_pareto.png",
            {"mean": float(Jref.mean()), "max": float(Jref.max())},
        )
    )
    avg = [r["true_cost"]["mean"] for r in reps_b]
    worst = [r["true_cost"]["max"] for r in reps_b]
    mono = _monotone(avg, worst)
    avg_s = [r["sampled_cost"]["mean"] for r in reps_b]
    worst_s = [r["sampled_cost"]["max"] for r in reps_b]
    mono_s = _monotone(avg_s, worst_s)
    pts = "; ".join(
        f"β={r['beta']:g}: ({a:.3f}, {w:.3f})" for r, a, w in zip(reps_b, avg, worst, strict=True)
    )
    claims.append(
        {
            "claim": "entropic risk: average-case cost rises and worst-case cost falls monotonically in β (true costs over the family)",
            "paper": "Fig. 1b: β interpolates between average- and worst-case",
            "measured": f"(mean, max) of exact E[cost] over the {FAMILY_GRID}×{FAMILY_GRID} family: {pts}; on the sampled training objective: {'monotone' if mono_s else 'not monotone'}",
            "holds": bool(mono),
        }
    )

    # ---- Fig. 1c
    run_rob = ctx.train("di_robust_hinf.yaml", ov("di_robust_hinf"))
    rrob = analyse_run(run_rob, base_json)
    wc = {
        k: family_worst_hinf(base[f"K_{k}"], s["b_range"], s["c_range"], s["dt"], Qe, Re)
        for k in ("LMI", "Hinf", "H2")
    }
    for rep in (rrob,):
        rep["baselines_worst_case_hinf"] = wc
        from e2eqp_cli.runs import RunDir

        RunDir(rep["run"]).write_json(Path(rep["run"]) / "report.json", _jsonable(rep))
    figs.append(fig_1c(rrob, wc, base, figdir / "fig1c_worst_case_hinf.png", s, Qe, Re))
    learned, lmi = rrob["worst_case_hinf"]["value"], wc["LMI"]["value"]
    claims.append(
        {
            "claim": "max-max learned policy: true worst-case H∞ over the family ≤ the LMI gain's true worst case",
            "paper": "Fig. 1c: the learned policy minimizes the sampled value, the LMI a certified bound",
            "measured": f"learned {learned:.5f} vs LMI true {lmi:.5f} (certified {base['gamma_cert']:.5f}): "
            f"{(learned / lmi - 1) * 100:+.2f}%; nominal K_H∞ {wc['Hinf']['value']:.4f}, K_H2 {wc['H2']['value']:.4f}; "
            f"sampled √L = {rrob['sampled_norm']:.5f} ({rrob['sampled_vs_true_rel'] * 100:+.2f}% vs true)",
            "holds": bool(learned <= lmi),
        }
    )

    notes = _notes(ctx, r2, rinf, reps_b, rrob, wc, base)
    return {"figures": figs, "claims": claims, "notes": notes}


def _notes(ctx, r2, rinf, reps_b, rrob, wc, base) -> str:
    sc = reps_b[0]["sampled_cost"]
    lines = [
        "Policy: the unconstrained MPC QP (N = 10, nominal model; Q, R, P learned, log-diagonal), so "
        "u = −K_θ x exactly; K_θ is read off as −(u(e_i) − u(0)). Baselines: dlqr, game-Riccati bisection "
        "for γ_min, the common-Lyapunov LMI over the four vertices of b ∈ [0.7, 1.3], c ∈ [0, 0.5] "
        "(cvxpy + Clarabel). True norms are exact; worst cases over a "
        f"{FAMILY_GRID}×{FAMILY_GRID} grid of the family (vectorized sweep on {N_OMEGA} frequencies, the worst "
        "plants refined exactly with `hinf_norm`).",
        "Sampling: the bank is the paper's uniform grid ω_j = jπ/(M−1) on [0, π] (M = 64; 17 in quick mode). "
        "The rollout discards the transient (100 steps for H2, 200 for the H∞-type specs, whose gains have a "
        "slow pole |z| ≈ 0.966) and then keeps a window of 2(M−1) steps, which holds whole periods of every "
        "bank frequency, so each G_j is the steady-state squared gain at ω_j without window leakage. The "
        "family's worst frequencies (ω ≈ 0.06–0.08 at b = 0.7 and ω = π at b = 1.3, c = 0.5) lie on or within "
        "half a grid step of the bank; the robust spec trains on a 3×3 plant grid that includes the vertices.",
        f"Sampled vs true for the final gains: H2 √L {r2['sampled_norm']:.5f} vs ‖T‖₂ {r2['h2_norm']:.5f}; "
        f"H∞-type √L {rinf['sampled_norm']:.5f} vs ‖T‖∞ {rinf['hinf_norm']:.5f}; max-max √L {rrob['sampled_norm']:.5f} "
        f"vs true worst case {rrob['worst_case_hinf']['value']:.5f} (at b = {rrob['worst_case_hinf']['b']:.3f}, "
        f"c = {rrob['worst_case_hinf']['c']:.3f}, ω = {rrob['worst_case_hinf']['omega']:.3f}).",
        f"Entropic sweep: quadratic cost Σ xᵀx + u² over {sc['horizon_s']:g} s from {sc['initial_states']} fixed uniform "
        f"initial states in [−1, 1]², the same on each of the {sc['plants']} plants of the training grid "
        "(`initial_state.common`, so that the per-plant costs differ by the plant, not by the draw); the Pareto plot shows the exact expected infinite-horizon cost tr(P_K E[x₀x₀ᵀ]) "
        f"averaged and maximized over the {FAMILY_GRID}×{FAMILY_GRID} family, and the sampled training values "
        f"(lower: the fixed draws have tr Ê[x₀x₀ᵀ] = {np.trace(np.asarray(reps_b[0]['sampled_cost']['E_x0x0T_hat'])):.3f} "
        f"against tr E[x₀x₀ᵀ] = {np.trace(np.asarray(reps_b[0]['true_cost']['E_x0x0T'])):.3f}).",
        "Training runs with one torch thread (set for the duration of this experiment, then restored): the QPs "
        "are 10×10, and on the shared 2-core machine the default thread pool made a rollout step up to 10× slower.",
        "Each run directory holds report.json (gain_K, true H2/H∞ norms, worst case over the family where the "
        "spec has one, the gain history) and the figure of its panel under figures/.",
    ]
    if ctx.quick:
        lines.append(
            "Quick budget: 15 iterations, a 17-frequency bank, a 2×2 plant grid for the max-max spec, 8 initial "
            "states and three β values; the claims' tolerances need the full budget."
        )
    return "\n\n".join(lines)
