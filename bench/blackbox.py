"""Analytic gradients through our model vs ES through Gymnasium's own environment, same task.

Reads two finished runs (trained with `e2eqp train`):
  --analytic RUN  from specs/pendulum_projection.yaml (BPTT through e2eqp_cli/plants/pendulum.py)
  --es RUN        from specs/gym_pendulum.yaml (antithetic ES through Gymnasium Pendulum-v1)
and scores both final policies on Gymnasium's Pendulum-v1 over the same seeded episodes (the
analytic policy's θ is loaded into the gymnasium spec's policy: the same layout). Reports the
simulator steps and the training wall time in total and until the training return first reached
a threshold (moving average over 10 iterations at the final training horizon; both specs train on
the same horizon and cost, so the two training returns measure the same thing), and the final
returns over full 200-step episodes. Usage:

    python bench/blackbox.py --analytic runs/pendulum_projection/<stamp> --es runs/gym_pendulum/<stamp>
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def rows(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if '"iteration"' in x]


def cost_curve(run: Path, scale: float, rollouts: int) -> dict:
    rs = rows(run)
    steps = np.cumsum([r.get("sim_steps", rollouts * r["T"]) for r in rs])
    wall = np.cumsum([r["time_s"] for r in rs])
    ret = np.array([-r["loss"] / scale for r in rs])
    full = np.array([r["T"] == max(x["T"] for x in rs) for r in rs])  # the final training horizon
    return {"steps": steps, "wall": wall, "ret": ret, "full": full}


def first_reach(c: dict, threshold: float, window: int = 10):
    for i in range(len(c["ret"])):
        lo = i - window + 1
        if lo >= 0 and c["full"][lo:i + 1].all() and c["ret"][lo:i + 1].mean() >= threshold:
            return i, int(c["steps"][i]), float(c["wall"][i])
    return None


def gym_returns(ckpt: Path, episodes: int, seed: int) -> np.ndarray:
    from e2eqp_cli.assemble import build_experiment
    from e2eqp_cli.config import load_spec
    from e2eqp_cli.evaluate import evaluate_experiment

    exp = build_experiment(load_spec(ROOT / "specs" / "gym_pendulum.yaml"))
    sd = torch.load(ckpt, weights_only=False)["model"]
    exp.policy.load_state_dict(sd["policy"])
    traj, _, _ = evaluate_experiment(exp, fleet=episodes, seed=seed, T=200)
    return traj.reward.sum(0).numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--analytic", type=Path, required=True)
    ap.add_argument("--es", type=Path, required=True)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--threshold", type=float, default=-200.0)
    a = ap.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    print(f"machine: {platform.processor() or platform.machine()}, {platform.system()}, torch {torch.__version__}, 1 thread")
    print(f"| training | simulator | iterations | simulator steps | wall time (s) | to training return ≥ {a.threshold:g}: steps / wall s (iteration) | Gymnasium Pendulum-v1 return over {a.episodes} seeded episodes: mean / median / min |")
    print("|---|---|---|---|---|---|---|")
    import yaml

    for label, sim, run in (("analytic (BPTT)", "our torch model", a.analytic), ("antithetic ES", "Gymnasium env", a.es)):
        spec_rows = rows(run)
        res = yaml.safe_load((run / "resolved.yaml").read_text())
        scale = res["objective"]["loss"].get("scale", 1.0)
        B = res["train"]["rollouts"] * res["train"]["plants"]
        c = cost_curve(run, scale, B)
        hit = first_reach(c, a.threshold)
        hit_s = f"{hit[1]:,} / {hit[2]:.0f} (iteration {hit[0]})" if hit else "not reached"
        ret = gym_returns(run / "checkpoint.pt", a.episodes, a.seed)
        print(f"| {label} | {sim} | {len(spec_rows)} | {int(c['steps'][-1]):,} | {c['wall'][-1]:.0f} | {hit_s} | "
              f"{ret.mean():.1f} / {np.median(ret):.1f} / {ret.min():.1f} |")


if __name__ == "__main__":
    main()
