"""The MuJoCo cart-pole fleet: untuned MPC (the spec's initial Q, R) vs the ES-tuned MPC of a run,
on the same 256 instances (pole mass drawn from the spec's randomize:, initial states from its
initial_state), 5 s each. Reports the loss J (mean, worst), the fraction balanced (|hinge| < 0.05
rad and |cart| < 0.5 m over the last second) and the pole mass of the worst instance.

    python bench/mujoco_fleet.py runs/mujoco_cartpole/<stamp>
"""

from __future__ import annotations

import argparse
import platform
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def fleet(exp, n: int, seed: int, T: int) -> dict:
    from e2eqp_cli.evaluate import evaluate_experiment

    traj, J, batch = evaluate_experiment(exp, fleet=n, seed=seed, T=T)
    x = traj.x.numpy()
    last = max(1, int(round(1.0 / exp.plant.dt)))
    ih, ic = exp.plant.state_names.index("hinge"), exp.plant.state_names.index("slider")
    hinge = np.arctan2(np.sin(x[-last:, :, ih]), np.cos(x[-last:, :, ih]))
    ok = (np.abs(hinge) < 0.05).all(0) & (np.abs(x[-last:, :, ic]) < 0.5).all(0)
    J = J.numpy()
    m = batch.p["pole_mass"].numpy()
    return {"J_mean": J.mean(), "J_p95": np.percentile(J, 95), "J_max": J.max(), "balanced": ok.mean(),
            "worst_mass": m[J.argmax()], "unbalanced_masses": np.sort(m[~ok])}


def main() -> None:
    from e2eqp_cli.assemble import build_experiment
    from e2eqp_cli.config import load_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--fleet", type=int, default=256)
    a = ap.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    ls = load_spec(ROOT / "specs" / "mujoco_cartpole.yaml")
    T, seed = ls.spec.eval.horizon, ls.spec.eval.seed
    untuned = build_experiment(ls)
    tuned = build_experiment(load_spec(ROOT / "specs" / "mujoco_cartpole.yaml"))
    tuned.load_state_dict(torch.load(a.run / "checkpoint.pt", weights_only=False)["model"])
    print(f"machine: {platform.machine()}, torch {torch.__version__}; fleet {a.fleet}, seed {seed}, {T} steps of {untuned.plant.dt:g} s")
    print("| MPC | Q diag | R | J mean | J p95 | J worst | balanced | pole mass of the worst |")
    print("|---|---|---|---|---|---|---|---|")
    for label, exp in (("untuned (spec's Q, R)", untuned), ("ES-tuned", tuned)):
        r = fleet(exp, a.fleet, seed, T)
        Q = torch.diagonal(exp.policy.Qw()).tolist()
        R = torch.diagonal(exp.policy.Rw()).tolist()
        print(f"| {label} | {', '.join(f'{q:.3g}' for q in Q)} | {', '.join(f'{v:.3g}' for v in R)} | {r['J_mean']:.2f} | "
              f"{r['J_p95']:.2f} | {r['J_max']:.2f} | {r['balanced']:.3f} | {r['worst_mass']:.3f} kg |")
        if len(r["unbalanced_masses"]):
            print(f"|  | not balanced: {len(r['unbalanced_masses'])} instances, pole masses "
                  f"{r['unbalanced_masses'].min():.3f}–{r['unbalanced_masses'].max():.3f} kg |||||||")


if __name__ == "__main__":
    main()
