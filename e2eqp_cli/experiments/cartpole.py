"""The paper's §IV-B: CartPole swing-up with the projection QP (≡ one-hidden-layer ReLU network).

Two specs that differ only in `policy.structure`: `cartpole_projection` (z* from `solve_qp`) and
`cartpole_relu` (u = s(W2 relu(W1 φ + b1) + b2)). Both are trained from the same seed (hence the
same initial weights) with batches of B = 128 rollouts from initial states all around the circle,
a curriculum of growing horizons, a wrapped quadratic loss to upright and the DARE cost-to-go of
the upright linearization applied when the terminal angle is within the gate.

What is measured:
- success rate (upright over the last second: |θ − π| < 0.1 rad, |θ̇| < 0.5 rad/s) of a 10 s
  rollout from 1000 seeded initial conditions near hanging (`eval.json`, metric cartpole_upright);
- the equivalence: the trained projection weights copied into the ReLU network give the same
  actions along a whole trajectory (and the ReLU weights in the projection QP);
- the phase portrait θ vs θ̇ of five initial conditions near hanging, both policies side by side;
- the number of distinct active sets (hidden-unit patterns = affine pieces) visited;
- the training wall time of each (the projection QP goes through the QP solver).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from e2eqp_cli.errors import SpecError
from e2eqp_cli.experiments.prose import num, threads

NAME = "cartpole"
TITLE = "CartPole swing-up: projection QP ≡ one-hidden-layer ReLU network (§IV-B)"

SPECS = {"projection": "cartpole_projection.yaml", "relu": "cartpole_relu.yaml"}
# five initial conditions near hanging: (p, ṗ, θ, θ̇)
FIVE_X0 = [
    [0.0, 0.0, 0.10, 0.0],
    [0.0, 0.0, -0.10, 0.0],
    [0.05, 0.0, 0.20, -0.10],
    [-0.05, 0.0, -0.20, 0.10],
    [0.0, 0.05, 0.02, 0.20],
]
QUICK = [
    "train.iterations=24", "train.curriculum.iterations=[8,8,8]", "train.curriculum.horizons=[10,20,30]",
    "eval.fleet=100",
]
SUCCESS_TARGET = 0.95


# ------------------------------------------------------------------------------ helpers
def fixed_batch(x0, T: int, plant, dtype=torch.float64):
    """A batch of the given initial states (B, nx), nominal plant, no disturbance or noise."""
    from e2eqp_cli.sampling import Batch

    x0 = torch.as_tensor(x0, dtype=dtype).reshape(-1, plant.nx)
    B = x0.shape[0]
    z = torch.zeros
    return Batch(x0=x0, p={}, w=z(T, B, plant.nw, dtype=dtype), v=z(T + 1, B, plant.ny, dtype=dtype),
                 n_plants=1, n_rollouts=B)


def copy_weights(src, dst) -> None:
    """Load the one-hidden-layer weights of `src` into `dst` (projection ↔ mlp)."""
    s, d = src.state_dict(), dst.state_dict()
    if set(s) != set(d):
        raise SpecError(f"copy_weights: different parameter layouts ({', '.join(s)} vs {', '.join(d)})")
    for k in s:
        if s[k].shape != d[k].shape:
            raise SpecError(f"copy_weights: `{k}` is {tuple(s[k].shape)} in the source, {tuple(d[k].shape)} in the target")
    dst.load_state_dict(s)


def closed_loop(exp, x0, T: int, policy=None):
    """Roll out (no gradients) from x0 (B, nx); returns the Trajectory with observations kept."""
    from e2eqp_cli.rollout import rollout

    with torch.no_grad():
        return rollout(exp.plant, policy or exp.policy, exp.estimator, fixed_batch(x0, T, exp.plant, exp.dtype), T,
                       keep_obs=True)


def actions(policy, obs: torch.Tensor) -> torch.Tensor:
    """u (N, nu) for observations (N, n_obs) (or (T, B, n_obs), flattened)."""
    with torch.no_grad():
        return policy(obs.reshape(-1, obs.shape[-1]))[0]


def active_patterns(policy, obs: torch.Tensor) -> np.ndarray:
    """(N, h) bool: hidden unit i is on (z_i > 0). For the projection QP this is read from the
    QP solver's active set (z_i ≥ 0 not active), for the ReLU network from W1 φ + b1 > 0."""
    obs = obs.reshape(-1, obs.shape[-1])
    with torch.no_grad():
        if hasattr(policy, "solve"):
            _, info = policy.solve(obs)
            return (~info.active).cpu().numpy()
        return (policy.pre_activation(obs) > 0).cpu().numpy()


def count_regions(patterns: np.ndarray) -> int:
    """Distinct rows of a (N, h) boolean matrix: the affine pieces of the law that were visited."""
    return int(np.unique(np.asarray(patterns, dtype=bool), axis=0).shape[0])


def equivalence(exp_a, exp_b, x0, T: int) -> dict:
    """Copy a's weights into b's structure and compare along a's closed loop.

    Returns max |u_a − u_b| on a's observations (the 1e-8 check), the max state gap between the
    two closed loops, and whether the active sets agree."""
    copy_weights(exp_a.policy, exp_b.policy)
    tr_a = closed_loop(exp_a, x0, T)
    u_a, u_b = tr_a.u.reshape(-1, tr_a.u.shape[-1]), actions(exp_b.policy, tr_a.obs)
    tr_b = closed_loop(exp_b, x0, T)
    same_sets = bool((active_patterns(exp_a.policy, tr_a.obs) == active_patterns(exp_b.policy, tr_a.obs)).all())
    return {"max_action_gap": float((u_a - u_b).abs().max()), "max_state_gap": float((tr_a.x - tr_b.x).abs().max()),
            "same_active_sets": same_sets, "steps": T, "rollouts": int(tr_a.x.shape[1])}


def upright(traj, dt: float) -> np.ndarray:
    """Per rollout: |θ − π| < 0.1 and |θ̇| < 0.5 at every step of the last second."""
    x = traj.x.detach().cpu().numpy()
    n = max(1, int(round(1.0 / dt)))
    dev = np.abs(np.arctan2(np.sin(x[-n:, :, 2] - np.pi), np.cos(x[-n:, :, 2] - np.pi)))
    return (dev < 0.1).all(0) & (np.abs(x[-n:, :, 3]) < 0.5).all(0)


def train_seconds(run: Path) -> tuple[float, float, int]:
    """(wall s of the whole training, summed per-iteration step time s, iterations) of a run."""
    done = json.loads((Path(run) / "done.json").read_text()) if (Path(run) / "done.json").exists() else {}
    rows = [json.loads(line) for line in (Path(run) / "metrics.jsonl").read_text().splitlines() if line.strip()]
    rows = [r for r in rows if "iteration" in r]
    return float(done.get("wall_s", math.nan)), float(sum(r.get("time_s", 0.0) for r in rows)), len(rows)


def step_seconds(exps: dict, T: int = 40, reps: int = 5) -> dict:
    """Median wall time of one training step (rollout, loss, backward) per structure, interleaved
    on one fixed batch so that both see the same machine load."""
    import time

    from e2eqp_cli.objective import batch_loss
    from e2eqp_cli.sampling import sample_batch

    e0 = next(iter(exps.values()))
    b = sample_batch(e0.spec, e0.plant, n_plants=1, n_rollouts=e0.spec.train.rollouts, T=T,
                     gen=torch.Generator().manual_seed(0), dtype=e0.dtype)
    t: dict = {k: [] for k in exps}
    for _ in range(reps):
        for k, e in exps.items():
            t0 = time.perf_counter()
            L, *_ = batch_loss(e, b, T)
            L.backward()
            t[k].append(time.perf_counter() - t0)
            e.policy.zero_grad(set_to_none=True)
    return {k: float(np.median(v)) for k, v in t.items()}


def load_trained(ctx, spec: str, overrides, run: Path):
    """The experiment of `spec` with `overrides` (the spec the run trained) and the run's θ."""
    from e2eqp_cli.assemble import load_trained as load

    return load(Path(run), loaded=ctx.load(spec, overrides), require=True)[1]


def phase_portrait(trajs: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(trajs), figsize=(5.2 * len(trajs), 4.2), sharey=True)
    for ax, (label, tr) in zip(np.atleast_1d(axes), trajs.items(), strict=True):
        x = tr.x.detach().cpu().numpy()
        for b in range(x.shape[1]):
            ax.plot(x[:, b, 2], x[:, b, 3], lw=1.0)
            ax.plot(x[0, b, 2], x[0, b, 3], "ko", ms=3)
        for k in (-1, 1):
            ax.axvline(k * math.pi, color="0.6", ls="--", lw=0.8)
        if np.abs(x[:, :, 2]).max() > 2 * math.pi + 0.5:  # a spinning (failed) policy: keep ±2π in view
            ax.set_xlim(-2 * math.pi - 0.5, 2 * math.pi + 0.5)
        ax.set_xlabel("θ (rad, unwrapped; 0 hanging, ±π upright)")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("θ̇ (rad/s)")
    fig.suptitle("CartPole swing-up from five initial conditions near hanging (10 s)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def training_curves(runs: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for (label, run), style in zip(runs.items(), ("-", "--"), strict=False):
        rows = [json.loads(line) for line in (Path(run) / "metrics.jsonl").read_text().splitlines() if line.strip()]
        rows = [r for r in rows if "iteration" in r]
        ax.semilogy([r["iteration"] for r in rows], [r["loss"] / r["T"] for r in rows], style, label=label, lw=1)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss / horizon")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------- reproduce
def reproduce(ctx) -> dict:
    from e2eqp_cli.evaluate import run_evaluation

    ov = QUICK if ctx.quick else []
    runs, exps, evals = {}, {}, {}
    for key, spec in SPECS.items():
        runs[key] = ctx.train(spec, ov, label=f"cartpole_{key}")
        exps[key] = load_trained(ctx, spec, ov, runs[key])
        res = run_evaluation(runs[key], ctx.runs, overrides=ov)
        evals[key] = res.summary
        ctx.log(f"[cartpole_{key}] success rate {res.summary['experiment']['success_rate']:.3f} "
                f"over {res.summary['fleet']} initial conditions near hanging")
    spec0 = exps["projection"].spec
    T_eval = spec0.eval.horizon or 200
    dt = exps["projection"].plant.dt
    fig_dir = ctx.out_dir / "figures"

    # the five initial conditions, both policies
    trajs = {key: closed_loop(exps[key], FIVE_X0, T_eval) for key in SPECS}
    ok5 = {key: upright(trajs[key], dt) for key in SPECS}
    figs = [phase_portrait({f"projection QP ({int(ok5['projection'].sum())}/5 upright)": trajs["projection"],
                            f"ReLU network ({int(ok5['relu'].sum())}/5 upright)": trajs["relu"]},
                           fig_dir / "cartpole_phase.png")]
    figs.append(training_curves({k: runs[k] for k in SPECS}, fig_dir / "cartpole_training.png"))
    m = _measure(ctx, ov, exps, runs, trajs, spec0, T_eval)
    m.update(ok5=ok5, sr={k: evals[k]["experiment"]["success_rate"] for k in SPECS},
             n_fleet=evals["projection"]["fleet"], T_eval=T_eval, dt=dt)
    return {"figures": figs, "claims": _claims(ctx, m, spec0), "notes": _notes(m, spec0, exps),
            "measured": {"success_rate": m["sr"], "train_s": m["times"], "regions_5": m["regions5"],
                         "regions_fleet": m["regions_fleet"], "equivalence": m["eq"],
                         "trained_weight_gap": m["w_gap"], "step_s": m["step_s"]}}


def _measure(ctx, ov, exps, runs, trajs, spec0, T_eval) -> dict:
    """Active sets in use, the weight gap of the two trainings, the equivalence both ways, timings."""
    from e2eqp_cli.assemble import build_experiment
    from e2eqp_cli.evaluate import evaluate_experiment

    # distinct active sets along the five trajectories and along every evaluation rollout
    regions5 = {k: count_regions(active_patterns(exps[k].policy, trajs[k].obs)) for k in SPECS}
    regions_fleet = {}
    for k in SPECS:
        tr_f, _, _ = evaluate_experiment(exps[k], fleet=spec0.eval.fleet, seed=spec0.eval.seed, keep=True)
        regions_fleet[k] = count_regions(active_patterns(exps[k].policy, tr_f.obs))
    # same seed, same loss, and the QP's implicit gradient is the ReLU's: the two trainings should
    # follow one path up to rounding (chaotic rollouts may amplify it)
    w_gap = max(float((exps["projection"].policy.state_dict()[n] - exps["relu"].policy.state_dict()[n]).abs().max())
                for n in exps["projection"].policy.state_dict())
    # equivalence of the trained weights in the other structure, both ways (fresh experiments)
    other = {"projection": "relu", "relu": "projection"}
    eq = {}
    for k in SPECS:
        target = build_experiment(ctx.load(SPECS[other[k]], ov))
        eq[k] = equivalence(exps[k], target, FIVE_X0, T_eval)
    T_step = max(spec0.train.curriculum.horizons) if spec0.train.curriculum else spec0.objective.horizon
    return {"regions5": regions5, "regions_fleet": regions_fleet, "w_gap": w_gap, "eq": eq,
            "gap": max(e["max_action_gap"] for e in eq.values()),
            "times": {k: train_seconds(runs[k]) for k in SPECS}, "T_step": T_step,
            "step_s": step_seconds(exps, T=T_step)}


def _claims(ctx, m: dict, spec0) -> list[dict]:
    eq, gap, sr, ok5, n_fleet = m["eq"], m["gap"], m["sr"], m["ok5"], m["n_fleet"]
    regions5, regions_fleet = m["regions5"], m["regions_fleet"]
    budget = "quick budget (reduced training): " if ctx.quick else ""
    t_end = num(m["T_eval"] * m["dt"])

    def holds(v: bool):
        return None if ctx.quick else bool(v)

    return [
        {"claim": "projection-QP weights copied into the ReLU network (and back) give the same actions along a whole trajectory",
         "paper": "π_QP(x) = π_ReLU(x) (eq. relu_qp_equivalence)",
         "measured": f"max |Δu| = {gap:.1e} N over 5 × {m['T_eval']} steps (QP→ReLU {eq['projection']['max_action_gap']:.1e}, "
                     f"ReLU→QP {eq['relu']['max_action_gap']:.1e}); active sets identical: "
                     f"{eq['projection']['same_active_sets'] and eq['relu']['same_active_sets']}",
         "holds": bool(gap < 1e-8)},
        {"claim": f"the projection QP learns the swing-up (upright over the last second of {t_end} s)",
         "paper": "swing-up and stabilization from five ICs near hanging (Fig. cartpole-phase)",
         "measured": f"{budget}success {sr['projection']:.3f} of {n_fleet} ICs near hanging; "
                     f"{int(ok5['projection'].sum())}/5 phase-portrait ICs",
         "holds": holds(sr["projection"] >= SUCCESS_TARGET and ok5["projection"].all())},
        {"claim": "the ReLU network (same layout, same training) learns the swing-up",
         "paper": "both policies swing up and converge to upright",
         "measured": f"{budget}success {sr['relu']:.3f} of {n_fleet} ICs near hanging; {int(ok5['relu'].sum())}/5 phase-portrait ICs",
         "holds": holds(sr["relu"] >= SUCCESS_TARGET and ok5["relu"].all())},
        {"claim": "the learned law is piecewise affine with several active sets in use",
         "paper": "constraints become active in different regions, producing different affine laws",
         "measured": f"distinct active sets along the 5 trajectories: projection {regions5['projection']}, "
                     f"ReLU {regions5['relu']}; along all {n_fleet} evaluation rollouts: projection "
                     f"{regions_fleet['projection']}, ReLU {regions_fleet['relu']} (of 2^{spec0.policy.hidden} sign patterns)",
         "holds": bool(min(regions5.values()) > 1)},
    ]


def _notes(m: dict, spec0, exps) -> str:
    times, step_s, T_step, eq = m["times"], m["step_s"], m["T_step"], m["eq"]
    return (
        f"Training wall time on this machine: projection QP {times['projection'][0]:.0f} s, "
        f"ReLU {times['relu'][0]:.0f} s ({times['projection'][2]} iterations each; summed step time "
        f"{times['projection'][1]:.0f} s vs {times['relu'][1]:.0f} s; the machine is shared, so these move with its "
        f"load). One training step at T = {T_step}, B = {spec0.train.rollouts}, timed interleaved: projection QP "
        f"{step_s['projection']:.2f} s, ReLU {step_s['relu']:.2f} s ({step_s['projection'] / step_s['relu']:.1f}× for "
        f"the QP solver and its implicit backward). Curriculum of horizons "
        f"{spec0.train.curriculum.horizons if spec0.train.curriculum else spec0.objective.horizon}, B = "
        f"{spec0.train.rollouts}, lr {spec0.train.lr} ({spec0.train.lr_schedule}), hidden {spec0.policy.hidden}, "
        f"|u| ≤ {exps['projection'].plant.params.force_max} N. Closed loops with copied weights differ by at most "
        f"{max(e['max_state_gap'] for e in eq.values()):.1e} in the state over {num(m['T_eval'] * m['dt'])} s. "
        f"Both trainings start from the same seeded weights; the trained weights differ by at most "
        f"{m['w_gap']:.1e} (max |Δθ|) between the two structures. " + threads()
    )
