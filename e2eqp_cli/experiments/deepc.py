"""Issue 10 (paper abstract and §III-C): a black-box QP policy, DeePC learned end to end.

The plant is unknown to the policy: `policy.structure: deepc` excites the plant once (PRBS),
builds Hankel matrices of the recorded (u, y), checks the rank conditions and solves, at every
step, the DeePC QP on the last T_ini inputs and noisy outputs (`estimator: history`). Its
weights Q, R, λ_g, λ_y are learned by backprop through rollouts of the true plant.

Specs: `deepc_double_integrator` (y = x with measurement noise σ = 0.02 in the data and in
closed loop) and `deepc_msd` (hardening mass-spring-damper, y = position, noise-free: the
mismatch is the nonlinearity). Baselines:
- hand-picked DeePC: the same spec untrained, i.e. the literature's common defaults
  Q = I on outputs, R = 0.1, λ_g = 1e2, λ_y = 1e5 (the order of magnitude of Coulson, Lygeros &
  Dörfler 2019 and of Elokda et al. 2021: a large slack weight, a moderate g-regularizer; here
  both regularizers are squared 2-norms);
- model-based MPC (`deepc_*_mpc`): the condensed MPC QP given the true linear model (the double
  integrator's own; the msd's linearization at the origin) and the true state, same Q, R,
  horizon, P = Q (the last DeePC stage has weight Q).

Measured:
1. noise-free double integrator, λ_g = 1e-9, λ_y = 1e6 (solver tol 1e-12): DeePC and MPC closed
   loops (same seeded initial conditions) have the same cost, relative difference < 1e-4;
2. learned vs hand-picked DeePC weights, mean closed-loop cost over the seeded evaluation fleet
   (same initial conditions and noise for both: a paired comparison), for both plants;
3. figure: closed-loop position and input of learned / hand-picked DeePC and MPC.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from e2eqp_cli.experiments.prose import num, threads

NAME = "deepc"
TITLE = "Black-box QP policy: DeePC learned end to end from input–output data (§III-C)"

PLANTS = {
    "double_integrator": ("deepc_double_integrator.yaml", "deepc_double_integrator_mpc.yaml"),
    "msd": ("deepc_msd.yaml", "deepc_msd_mpc.yaml"),
}
QUICK_TRAIN = ["train.iterations=8"]
QUICK_FLEET, FULL_FLEET = 32, 256
EQUIV_FLEET = {True: 8, False: 64}
# noise-free, (almost) unregularized DeePC: the fundamental lemma's exact case
EXACT = ["policy.data.noise_std=0", "estimator.measurement_noise=0", "policy.lambda_g=1e-9", "policy.lambda_y=1e6"]
EQUIV_TOL = 1e-4
FIG_X0 = 3  # trajectories drawn per plant


def build(spec: str, overrides: list[str] | None = None, run: Path | None = None):
    """Experiment from a spec in specs/ (optionally with a trained run's θ loaded)."""
    from e2eqp_cli.assemble import build_experiment, load_trained
    from e2eqp_cli.config import load_spec
    from e2eqp_cli.reproduce import SPECS_DIR

    ls = load_spec(SPECS_DIR / spec, list(overrides or []))
    if run is not None:
        return load_trained(run, loaded=ls, require=True)[1]
    return build_experiment(ls)


def fleet_costs(exp, fleet: int, seed: int, T: int | None = None, keep: bool = False):
    """Per-rollout closed-loop costs J (fleet,) on the seeded fleet, and the trajectory."""
    from e2eqp_cli.evaluate import evaluate_experiment

    traj, J, _ = evaluate_experiment(exp, fleet=fleet, seed=seed, T=T, keep=keep)
    return J.detach().cpu().numpy(), traj


def equivalence(fleet: int, seed: int = 12345, T: int | None = None) -> dict:
    """Noise-free double integrator: DeePC (exact data, tiny λ_g, large λ_y) vs true-model MPC."""
    spec, mpc_spec = PLANTS["double_integrator"]
    dp = build(spec, EXACT)
    dp.policy.solver_options = {"tol": 1e-12}  # large λ_y makes H ill-conditioned
    mp = build(mpc_spec)
    Jd, td = fleet_costs(dp, fleet, seed, T)
    Jm, tm = fleet_costs(mp, fleet, seed, T)
    if not torch.equal(td.x[0], tm.x[0]):
        raise RuntimeError("equivalence: the two fleets start from different initial states")
    rel = np.abs(Jd - Jm) / np.abs(Jm)
    return {"J_deepc": float(Jd.mean()), "J_mpc": float(Jm.mean()), "rel_mean": abs(Jd.mean() - Jm.mean()) / Jm.mean(),
            "rel_max": float(rel.max()), "u_max_diff": float((td.u - tm.u).abs().max()),
            "data": dp.policy.data_report}


def weights(exp) -> dict:
    p = exp.policy
    return {"Q": np.diag(p.Qw().detach().numpy()).round(4).tolist(), "R": np.diag(p.Rw().detach().numpy()).round(4).tolist(),
            "lambda_g": float(f"{float(p.lambda_g.detach()):.4g}"), "lambda_y": float(f"{float(p.lambda_y.detach()):.4g}")}


def compare(ctx, key: str) -> dict:
    spec, mpc_spec = PLANTS[key]
    over = QUICK_TRAIN if ctx.quick else []
    run = ctx.train(spec, over, label=f"deepc {key}")
    fleet = QUICK_FLEET if ctx.quick else FULL_FLEET
    hand = build(spec)
    learned = build(spec, run=run)
    mpc = build(mpc_spec)
    seed = hand.spec.eval.seed
    out = {"run": str(run), "fleet": fleet, "seed": seed, "data": hand.policy.data_report,
           "w_hand": weights(hand), "w_learned": weights(learned)}
    for name, exp in (("hand", hand), ("learned", learned), ("mpc", mpc)):
        J, traj = fleet_costs(exp, fleet, seed)
        out[f"J_{name}"] = J
        out[f"fail_{name}"] = int(traj.failed.sum())
    figs = {}
    for name, exp in (("hand", hand), ("learned", learned), ("mpc", mpc)):
        _, traj = fleet_costs(exp, FIG_X0, seed)
        figs[name] = traj
    out["traj"] = figs
    out["dt"] = hand.plant.dt
    return out


def figure(results: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(results)
    fig, axes = plt.subplots(2, len(keys), figsize=(5.5 * len(keys), 6), sharex="col", squeeze=False)
    style = {"mpc": ("k", "-", "MPC (true linear model, true state)"), "hand": ("tab:red", "--", "DeePC, hand-picked weights"),
             "learned": ("tab:blue", "-", "DeePC, learned weights")}
    titles = {"double_integrator": "double integrator, noise σ = 0.02", "msd": "nonlinear mass-spring-damper"}
    for c, key in enumerate(keys):
        r = results[key]
        for name in ("mpc", "hand", "learned"):
            tr = r["traj"][name]
            col, ls, lab = style[name]
            t = np.arange(tr.x.shape[0]) * r["dt"]
            for i in range(tr.x.shape[1]):
                axes[0, c].plot(t, tr.x[:, i, 0].numpy(), color=col, ls=ls, lw=1.2, label=lab if i == 0 else None)
                axes[1, c].step(t[:-1], tr.u[:, i, 0].numpy(), where="post", color=col, ls=ls, lw=1.0)
        axes[0, c].set_title(titles.get(key, key))
        axes[0, c].set_ylabel("position")
        axes[1, c].set_ylabel("input u")
        axes[1, c].set_xlabel("time (s)")
        for a in axes[:, c]:
            a.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _fmt_data(d: dict) -> str:
    return (f"{d['length']} {d['excitation']} samples, {d['columns']} Hankel columns, PE order {d['input_pe_order']} "
            f"(input Hankel rank {d['input_hankel_rank']}), data rank {d['data_rank']} vs LTI rank {d['lti_rank']}, "
            f"σ at the LTI rank {d['sv_at_lti_rank']:.3g}, σ_min {d['sv_min']:.3g}, noise {d['noise_std']:g}")


def reproduce(ctx) -> dict:
    claims, notes = [], []
    eq = equivalence(EQUIV_FLEET[ctx.quick])
    ctx.log(f"[deepc] equivalence: J_deepc {eq['J_deepc']:.6f}, J_mpc {eq['J_mpc']:.6f}, rel {eq['rel_mean']:.2e}")
    claims.append({
        "claim": "noise-free double integrator: DeePC and true-model MPC have the same closed-loop cost (to 1e-4)",
        "paper": "DeePC ≡ MPC on LTI data (§III-C; Willems' lemma)",
        "measured": f"J = {eq['J_deepc']:.6f} vs {eq['J_mpc']:.6f} (mean over {EQUIV_FLEET[ctx.quick]}), relative "
                    f"{eq['rel_mean']:.1e} (max per rollout {eq['rel_max']:.1e}), max |Δu| {eq['u_max_diff']:.1e}",
        "holds": bool(eq["rel_max"] < EQUIV_TOL),
    })
    ex = ctx.load(PLANTS["double_integrator"][0], EXACT).spec.policy  # the exact case's resolved weights
    notes.append(f"Exact-data DeePC (λ_g = {num(ex.lambda_g)}, λ_y = {num(ex.lambda_y)}): {_fmt_data(eq['data'])}.")
    results = {}
    for key in PLANTS:
        r = compare(ctx, key)
        results[key] = r
        Jh, Jl, Jm = r["J_hand"], r["J_learned"], r["J_mpc"]
        gain = 1.0 - Jl.mean() / Jh.mean()
        better = float(np.mean(Jl < Jh))
        ctx.log(f"[deepc {key}] J hand {Jh.mean():.4f}, learned {Jl.mean():.4f}, mpc {Jm.mean():.4f}")
        claims.append({
            "claim": f"{key}: learning Q, R, λ_g, λ_y lowers the closed-loop cost below the hand-picked DeePC weights",
            "paper": "black-box policy learned end to end (abstract, §III-C)",
            "measured": f"mean J {Jl.mean():.4f} learned vs {Jh.mean():.4f} hand-picked: {100 * gain:+.1f} % "
                        f"(lower in {100 * better:.0f} % of {r['fleet']} paired rollouts, seed {r['seed']}); "
                        f"true-model MPC {Jm.mean():.4f}",
            "holds": bool(Jl.mean() < Jh.mean()),
        })
        notes.append(
            f"**{key}**: data: {_fmt_data(r['data'])}. Weights hand-picked {r['w_hand']} → learned {r['w_learned']}. "
            f"Failed rollouts hand/learned/mpc: {r['fail_hand']}/{r['fail_learned']}/{r['fail_mpc']}."
        )
    notes.append(
        "MPC sees the true state (no measurement noise) and, on the msd, the linearization at the origin; DeePC sees "
        "only the last T_ini inputs and (noisy) outputs. Hand-picked = the spec's initial weights; learned = the same "
        "spec after training; both evaluated on the same seeded initial conditions and noise. The MPC baseline is "
        "not trained and its cost (Q, R, N, P = Q) is not the loss's cost-to-go, so it is a reference, not a lower "
        "bound: a learned DeePC (larger Q/R, i.e. a shorter effective horizon penalty) can end below it."
    )
    notes.append(threads())
    fig = figure(results, Path(ctx.out_dir) / "figures" / "deepc_trajectories.png")
    return {"figures": [fig], "claims": claims, "notes": "\n\n".join(notes)}
