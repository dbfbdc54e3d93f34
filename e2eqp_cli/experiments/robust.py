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
from e2eqp_cli.experiments.prose import dist, grid, join, num, one_or_each, threads, vector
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
    rep.update(_nominal_report(spec, s, K, W1, W2, L, J))
    if s["family"]:
        rep.update(_family_report(exp, spec, s, K, W1, W2, L, J))
    if base is not None:
        rep["baselines"] = {k: v for k, v in base.items()}
    if history:
        its, Ks = gain_history(run_dir, exp)
        rep["gain_history"] = {"iterations": its, "K": Ks}
    RunDir(run_dir).write_json(Path(run_dir) / "report.json", _jsonable(rep))
    return rep


def _nominal_report(spec, s: dict, K, W1, W2, L: float, J) -> dict:
    """True norms of the learned gain on the nominal plant (and √L against the one L samples)."""
    rep: dict = {}
    if spec.objective.loss.kind == "gain_ratio":
        rep.update(nominal_norms(K, s, W1, W2))
        rep["weights"] = {"Q_e": W1, "R_e": W2}
        # the sampled objective approximates a squared norm: compare √L with the true norm
        rho_w = spec.objective.over_disturbances.kind
        if not s["family"]:
            true = {"trapezoid_mean": rep["h2_norm"], "max": rep["hinf_norm"]}.get(rho_w)
            if true is not None:
                rep["sampled_norm"] = math.sqrt(L)
                rep["sampled_vs_true_rel"] = math.sqrt(L) / true - 1.0
            lo, hi = spec.disturbance.omega_range
            rep["bank"] = {"omega": np.linspace(lo, hi, J.shape[1]), "sqrt_G": np.sqrt(J[0])}
        return rep
    A_nom = nominal_norms(K, s, np.eye(2), np.eye(1))
    rep.update({k: A_nom[k] for k in ("h2_norm", "hinf_norm", "hinf_omega", "spectral_radius")})
    rep["norm_weights"] = "Q_e = I, R_e = 1"
    rep["weights"] = {"Q": W1, "R": W2}
    return rep


def _family_report(exp, spec, s: dict, K, W1, W2, L: float, J) -> dict:
    """Worst-case H∞ over the family, and for a quadratic loss the exact costs over it."""
    gain_ratio = spec.objective.loss.kind == "gain_ratio"
    Qe, Re = (W1, W2) if gain_ratio else (np.eye(2), np.eye(1))
    wc = family_worst_hinf(K, s["b_range"], s["c_range"], s["dt"], Qe, Re)
    rep: dict = {"worst_case_hinf": wc,
                 "family": {"b_range": s["b_range"], "c_range": s["c_range"], "grid": f"{FAMILY_GRID}×{FAMILY_GRID}"}}
    if gain_ratio and spec.objective.over_disturbances.kind == "max" and spec.objective.over_plants.kind == "max":
        rep["sampled_norm"] = math.sqrt(L)
        rep["sampled_vs_true_rel"] = math.sqrt(L) / wc["value"] - 1.0
    if spec.objective.loss.kind == "quadratic":
        S0 = second_moment(spec.initial_state)
        Jf = quadratic_costs(K, family_params(s["b_range"], s["c_range"]), s["dt"], W1, W2, S0)
        Jm = J.mean(axis=1)  # ρ_w = mean over initial states (sampled, finite horizon)
        rep["true_cost"] = {"mean": float(Jf.mean()), "max": float(Jf.max()),
                            "grid": f"{FAMILY_GRID}×{FAMILY_GRID}", "E_x0x0T": S0}
        rep["sampled_cost"] = {
            "mean": float(Jm.mean()),
            "max": float(Jm.max()),
            "plants": int(len(Jm)),
            "initial_states": int(J.shape[1]),
            "horizon_s": spec.objective.horizon * s["dt"],
            "E_x0x0T_hat": _empirical_second_moment(exp, spec),
        }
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
    ov = (lambda n: _quick_overrides(n)) if ctx.quick else (lambda n: [])
    figdir = ctx.out_dir / "figures"
    specs = {n: ctx.load(f"{n}.yaml", ov(n)).spec for n in ("di_h2", "di_hinf", "di_entropic", "di_robust_hinf")}
    s = plant_setting(specs["di_robust_hinf"])
    Qe, Re = loss_weights(specs["di_robust_hinf"])
    base = baselines(s, Qe, Re)
    base_json = _jsonable({k: v for k, v in base.items()})

    claims, fig_a, r2, rinf = _fig_1a(ctx, ov, base, base_json, figdir)
    betas = _betas(specs["di_entropic"], ctx.quick)
    claims_b, fig_b, reps_b = _fig_1b(ctx, ov, specs["di_entropic"], betas, base["K_H2"], figdir)
    claims_c, fig_c, rrob, wc = _fig_1c(ctx, ov, base, base_json, s, Qe, Re, figdir)
    notes = join([setting_notes(specs, ctx.quick, len(betas)), _measured_notes(r2, rinf, reps_b, rrob), threads(),
                  "Each run directory holds report.json (gain_K, true H2/H∞ norms, worst case over the family where "
                  "the spec has one, the gain history) and the figure of its panel under figures/."])
    return {"figures": [fig_a, fig_b, fig_c], "claims": claims + claims_b + claims_c, "notes": notes}


def _fig_1a(ctx, ov, base, base_json, figdir):
    """H2- and H∞-type objectives against K_H2 and γ_min: (claims, figure, H2 report, H∞ report)."""
    r2 = analyse_run(ctx.train("di_h2.yaml", ov("di_h2")), base_json)
    rinf = analyse_run(ctx.train("di_hinf.yaml", ov("di_hinf")), base_json)
    K2, Ki, gmin = base["K_H2"], base["K_Hinf"], base["gamma_min"]
    h2_opt = base["nominal_K_H2"]["h2_norm"]
    e_K = _rel(r2["gain_K"], K2)
    e_h2 = r2["h2_norm"] / h2_opt - 1.0
    e_inf = rinf["hinf_norm"] / gmin - 1.0
    claims = [
        {"claim": "H2-type objective recovers K_H2 (entries within a few %)",
         "paper": "Fig. 1a: approximates K_H2",
         "measured": f"K_θ = [{r2['gain_K'][0][0]:.4f}, {r2['gain_K'][0][1]:.4f}] vs K_H2 = [{K2[0, 0]:.4f}, {K2[0, 1]:.4f}]: max entry error {e_K * 100:.2f}%",
         "holds": bool(e_K <= 0.05)},
        {"claim": "learned H2-type gain: true H2 norm within 0.5% of the optimum",
         "paper": "Fig. 1a",
         "measured": f"‖T‖₂ = {r2['h2_norm']:.5f} vs {h2_opt:.5f} ({e_h2 * 100:+.3f}%); sampled √L = {r2['sampled_norm']:.5f} ({r2['sampled_vs_true_rel'] * 100:+.3f}% vs its true norm)",
         "holds": bool(abs(e_h2) <= 0.005)},
        {"claim": "H∞-type objective: learned gain's true H∞ norm within 1% of γ_min",
         "paper": "Fig. 1a: approximates K_H∞",
         "measured": f"‖T‖∞ = {rinf['hinf_norm']:.5f} vs γ_min = {gmin:.5f} ({e_inf * 100:+.2f}%); K_θ = [{rinf['gain_K'][0][0]:.3f}, {rinf['gain_K'][0][1]:.3f}] vs K_H∞ = [{Ki[0, 0]:.3f}, {Ki[0, 1]:.3f}] (the optimum is flat); sampled √L = {rinf['sampled_norm']:.5f} ({rinf['sampled_vs_true_rel'] * 100:+.2f}% vs true)",
         "holds": bool(e_inf <= 0.01)},
    ]
    return claims, fig_1a(r2, rinf, base, figdir / "fig1a_h2_hinf_gains.png"), r2, rinf


def _betas(spec, quick: bool) -> list[float]:
    """The β of the entropic sweep (quick: the smallest, a middle and the largest)."""
    betas = list(spec.sweep.values) if spec.sweep is not None else [spec.objective.over_plants.beta]
    if quick and len(betas) > 3:
        betas = sorted(betas)
        betas = [betas[0], betas[len(betas) // 2], betas[-1]]
    return betas


def _fig_1b(ctx, ov, spec, betas, K2, figdir):
    """The β sweep of the entropic risk: (claims, figure, one report per β)."""
    reps_b = []
    for beta in betas:
        run = ctx.train("di_entropic.yaml", ov("di_entropic") + [f"objective.over_plants.beta={beta}"],
                        label=f"di_entropic β={beta:g}")
        reps_b.append(analyse_run(run, None, history=False))
    reps_b.sort(key=lambda r: r["beta"])
    se = plant_setting(spec)
    Qc, Rc = loss_weights(spec)
    Jref = quadratic_costs(K2, family_params(se["b_range"], se["c_range"]), se["dt"], Qc, Rc,
                           second_moment(spec.initial_state))
    fig = fig_1b(reps_b, figdir / "fig1b_entropic_pareto.png", {"mean": float(Jref.mean()), "max": float(Jref.max())})
    avg = [r["true_cost"]["mean"] for r in reps_b]
    worst = [r["true_cost"]["max"] for r in reps_b]
    mono = _monotone(avg, worst)
    mono_s = _monotone([r["sampled_cost"]["mean"] for r in reps_b], [r["sampled_cost"]["max"] for r in reps_b])
    pts = "; ".join(f"β={r['beta']:g}: ({a:.3f}, {w:.3f})" for r, a, w in zip(reps_b, avg, worst, strict=True))
    claims = [{
        "claim": "entropic risk: average-case cost rises and worst-case cost falls monotonically in β (true costs over the family)",
        "paper": "Fig. 1b: β interpolates between average- and worst-case",
        "measured": f"(mean, max) of exact E[cost] over the {FAMILY_GRID}×{FAMILY_GRID} family: {pts}; on the sampled training objective: {'monotone' if mono_s else 'not monotone'}",
        "holds": bool(mono),
    }]
    return claims, fig, reps_b


def _fig_1c(ctx, ov, base, base_json, s, Qe, Re, figdir):
    """Max over plants × bank against the LMI gain: (claims, figure, report, baselines' worst cases)."""
    from e2eqp_cli.runs import RunDir

    rrob = analyse_run(ctx.train("di_robust_hinf.yaml", ov("di_robust_hinf")), base_json)
    wc = {k: family_worst_hinf(base[f"K_{k}"], s["b_range"], s["c_range"], s["dt"], Qe, Re) for k in ("LMI", "Hinf", "H2")}
    rrob["baselines_worst_case_hinf"] = wc
    RunDir(rrob["run"]).write_json(Path(rrob["run"]) / "report.json", _jsonable(rrob))
    fig = fig_1c(rrob, wc, base, figdir / "fig1c_worst_case_hinf.png", s, Qe, Re)
    learned, lmi = rrob["worst_case_hinf"]["value"], wc["LMI"]["value"]
    claims = [{
        "claim": "max-max learned policy: true worst-case H∞ over the family ≤ the LMI gain's true worst case",
        "paper": "Fig. 1c: the learned policy minimizes the sampled value, the LMI a certified bound",
        "measured": f"learned {learned:.5f} vs LMI true {lmi:.5f} (certified {base['gamma_cert']:.5f}): "
        f"{(learned / lmi - 1) * 100:+.2f}%; nominal K_H∞ {wc['Hinf']['value']:.4f}, K_H2 {wc['H2']['value']:.4f}; "
        f"sampled √L = {rrob['sampled_norm']:.5f} ({rrob['sampled_vs_true_rel'] * 100:+.2f}% vs true)",
        "holds": bool(learned <= lmi),
    }]
    return claims, fig, rrob, wc


# ----------------------------------------------------------------------------------- the prose
def setting_notes(specs: dict, quick: bool, n_betas: int) -> str:
    """The setup paragraphs of the section, every number from the resolved specs that ran
    (`specs`: di_h2, di_hinf, di_entropic, di_robust_hinf -> their `Spec`)."""
    h2, hinf, ent, rob = (specs[k] for k in ("di_h2", "di_hinf", "di_entropic", "di_robust_hinf"))
    pol = {k: v.policy for k, v in specs.items()}
    fam = plant_setting(rob)
    (b0, b1), (c0, c1) = fam["b_range"], fam["c_range"]
    par = {"log_diag": "log-diagonal", "cholesky": "Cholesky"}
    policy = (
        f"Policy: the unconstrained MPC QP (N = {one_or_each({k: p.horizon for k, p in pol.items()})}, the plant's "
        f"nominal linearization; learned: {one_or_each({k: ', '.join(p.learn) for k, p in pol.items()})}, "
        f"{one_or_each({k: par.get(p.cost.parametrization, p.cost.parametrization) for k, p in pol.items()})} "
        "weights), so u = −K_θ x exactly; K_θ is read off as −(u(e_i) − u(0)). Baselines: dlqr, game-Riccati "
        f"bisection for γ_min, the common-Lyapunov LMI over the {2 ** len(rob.plant.randomize)} vertices of "
        f"b ∈ [{num(b0)}, {num(b1)}], c ∈ [{num(c0)}, {num(c1)}] (cvxpy + Clarabel). True norms are exact; worst "
        f"cases over a {FAMILY_GRID}×{FAMILY_GRID} grid of the family (vectorized sweep on {N_OMEGA} frequencies, "
        "the worst plants refined exactly with `hinf_norm`)."
    )
    banks = {k: v for k, v in specs.items() if v.objective.loss.kind == "gain_ratio"}
    M = one_or_each({k: v.disturbance.n_frequencies for k, v in banks.items()})
    lo, hi = h2.disturbance.omega_range
    windows = one_or_each({k: v.objective.horizon - v.objective.loss.discard for k, v in banks.items()})
    sampling = (
        f"Sampling: the bank is the uniform grid of M = {M} frequencies ω_j on [{num(lo)}, {num(hi)}] rad/sample. The "
        f"rollout discards the transient ({one_or_each({k: v.objective.loss.discard for k, v in banks.items()})} "
        f"steps) and then keeps a window of {windows} steps; a window of 2(M−1) steps holds whole periods of "
        "every bank frequency of [0, π], so each G_j is then the steady-state squared gain at ω_j without window "
        f"leakage. The robust spec trains on a {grid(rob.train.plants, len(rob.plant.randomize))} plant grid "
        f"({rob.plant.sampling} sampling) of the family."
    )
    Q, R = ent.objective.loss.Q, ent.objective.loss.R
    init = ", ".join(f"{n} ~ {dist(d)}" for n, d in ent.initial_state.states.items())
    entropic = (
        f"Entropic sweep: quadratic cost Σ xᵀQx + uᵀRu with Q = {vector(Q)}, R = {vector(R)} over "
        f"{num(ent.objective.horizon * plant_setting(ent)['dt'])} s from {ent.train.rollouts} "
        f"{'fixed' if not ent.train.resample else 'resampled'} initial states ({init})"
        + (", the same on each plant of the training grid (`initial_state.common`, so that the per-plant costs "
           "differ by the plant, not by the draw)" if ent.initial_state.common else "")
        + f", over a {grid(ent.train.plants, len(ent.plant.randomize))} plant grid; the Pareto plot shows the "
        "exact expected infinite-horizon cost tr(P_K E[x₀x₀ᵀ]) averaged and maximized over the "
        f"{FAMILY_GRID}×{FAMILY_GRID} family, and the sampled training values."
    )
    its = one_or_each({k: v.train.iterations for k, v in specs.items()})
    budget = (f"{'Quick' if quick else 'Full'} budget: {its} iterations, {n_betas} β values "
              f"({', '.join(num(b) for b in (ent.sweep.values if ent.sweep else []))} in the spec's sweep).")
    return join([policy, sampling, entropic, budget + (" The claims' tolerances need the full budget." if quick else "")])


def _measured_notes(r2, rinf, reps_b, rrob) -> str:
    """The sampled-vs-true paragraph: measured values only."""
    wc = rrob["worst_case_hinf"]
    sc, tc = reps_b[0]["sampled_cost"], reps_b[0]["true_cost"]
    return (
        f"Sampled vs true for the final gains: H2 √L {r2['sampled_norm']:.5f} vs ‖T‖₂ {r2['h2_norm']:.5f}; "
        f"H∞-type √L {rinf['sampled_norm']:.5f} vs ‖T‖∞ {rinf['hinf_norm']:.5f} (closed-loop spectral radius "
        f"{rinf['spectral_radius']:.3f}); max-max √L {rrob['sampled_norm']:.5f} vs true worst case {wc['value']:.5f} "
        f"(at b = {wc['b']:.3f}, c = {wc['c']:.3f}, ω = {wc['omega']:.3f}). Entropic: the sampled costs are lower "
        f"than the exact ones where the fixed draws have tr Ê[x₀x₀ᵀ] = {np.trace(np.asarray(sc['E_x0x0T_hat'])):.3f} "
        f"against tr E[x₀x₀ᵀ] = {np.trace(np.asarray(tc['E_x0x0T'])):.3f}."
    )
