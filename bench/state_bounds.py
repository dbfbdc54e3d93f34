"""Check a trained MPC's state bounds on every rollout of its eval fleet (run by hand).

    PYTHONPATH=. python bench/state_bounds.py specs/di_state_bounds.yaml [--out runs] [--untrained]

Loads the latest trained run of the spec (or the untrained policy), rolls out the eval fleet
(spec.eval: fleet, seed, horizon) and reports, per bounded state of policy.state_bounds, the
largest violation of lo ≤ x ≤ hi over every step of every rollout, the rollouts that violate it
by more than 1e-6, and the QPs that failed (their members took the fallback input).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def main():
    from e2eqp_cli.assemble import build_experiment, load_trained
    from e2eqp_cli.evaluate import _load_target, evaluate_experiment

    ap = argparse.ArgumentParser()
    ap.add_argument("spec", type=Path)
    ap.add_argument("--out", type=Path, default=Path("runs"))
    ap.add_argument("--untrained", action="store_true")
    args = ap.parse_args()
    import torch

    ls, run, _notes = _load_target(args.spec, args.out, [], args.untrained)
    spec = ls.spec
    trained = run is not None and run.checkpoint.exists()
    exp = load_trained(run.path, loaded=ls)[1] if trained else build_experiment(ls)  # weights_only
    sb = spec.policy.state_bounds
    if sb is None:
        print("policy.state_bounds: none in this spec")
        return 2
    traj, J, _ = evaluate_experiment(exp, fleet=spec.eval.fleet, seed=spec.eval.seed)
    x = traj.x.cpu().numpy()  # (T+1, M, nx)
    names = list(exp.plant.state_names)
    print(f"{spec.name}: {'trained (' + str(run.path) + ')' if trained else 'untrained'}; fleet {x.shape[1]}, "
          f"{x.shape[0] - 1} steps, state bounds {sb.kind}; mean J {float(J.mean()):.4f}")
    worst = 0.0
    for s, lo, hi in zip(sb.states, sb.lo, sb.hi):
        xi = x[:, :, names.index(s)]
        v = np.maximum(xi - hi, 0) + np.maximum(lo - xi, 0)
        per = v.max(axis=0)
        worst = max(worst, float(per.max()))
        print(f"  {s} in [{lo}, {hi}]: max violation {float(per.max()):.2e}, rollouts violating by > 1e-6: "
              f"{int((per > 1e-6).sum())} of {per.size}; range [{float(xi.min()):.4f}, {float(xi.max()):.4f}]")
    failed = getattr(traj, "qp_failed", None)
    if failed is not None:
        print(f"  QP failures (fallback input used): {int(torch.as_tensor(failed).sum())}")
    return 0 if worst <= 1e-6 else 1


if __name__ == "__main__":
    sys.exit(main())
