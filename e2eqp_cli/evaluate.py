"""Fleet evaluation: rollouts of a trained (or untrained) policy on a fresh seeded fleet, without
gradients, in one batch; `eval.json` with per-metric mean, median, p95, p99, max plus the
experiment's own metrics."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from e2eqp_cli.runs import RunDir, resolve_target, runs_of


@dataclass
class EvalResult:
    name: str
    summary: dict
    path: Path
    per_rollout: dict[str, np.ndarray]


def stats(a: np.ndarray) -> dict:
    a = np.asarray(a, dtype=np.float64)
    fin = a[np.isfinite(a)]
    if fin.size == 0:
        return {"mean": math.nan, "median": math.nan, "p95": math.nan, "p99": math.nan, "max": math.nan, "n_nonfinite": int(a.size)}
    return {
        "mean": float(fin.mean()), "median": float(np.median(fin)), "p95": float(np.percentile(fin, 95)),
        "p99": float(np.percentile(fin, 99)), "max": float(fin.max()), "n_nonfinite": int(a.size - fin.size),
        "min": float(fin.min()), "std": float(fin.std()),
    }


_MOVED = {"landing_metrics": "landing", "cartpole_metrics": "cartpole", "tracking_metrics": "tracking"}


def __getattr__(name: str):
    """The experiment metrics' old names (their home is `e2eqp_cli.metrics` now)."""
    import importlib

    if name == "EXPERIMENT_METRICS":
        from e2eqp_cli.metrics import METRICS

        return {k: m.fn for k, m in METRICS.items()}
    if name in _MOVED:
        return getattr(importlib.import_module(f"e2eqp_cli.metrics.{_MOVED[name]}"), name)
    raise AttributeError(name)


def _load_target(target: Path, out_root: Path, overrides: list[str], untrained: bool):
    from e2eqp_cli.spec import load_spec

    run_dir, spec_path = resolve_target(Path(target), Path(out_root))
    if spec_path is not None:
        ls = load_spec(spec_path, overrides)
        if untrained:
            return ls, None
        runs = runs_of(out_root, ls.spec.name)
        runs = [r for r in runs if (r / "checkpoint.pt").exists()]
        return ls, (RunDir(runs[-1]) if runs else None)
    run = RunDir(run_dir)
    ls = load_spec(run.resolved, overrides)
    return ls, run


def evaluate_experiment(exp, *, fleet: int, seed: int, T: int | None = None, keep: bool = False):
    """Roll out the fleet (one batch) without gradients; returns (traj, J, batch)."""
    from e2eqp_cli.rollout import rollout
    from e2eqp_cli.sampling import rollouts_per_plant, sample_batch

    spec = exp.spec
    T = T or spec.eval.horizon or spec.objective.horizon
    gen = torch.Generator().manual_seed(seed)
    n_roll = rollouts_per_plant(spec) if spec.disturbance.kind == "sinusoid_bank" else 1
    randomize = spec.eval.randomize if spec.eval.randomize is not None else spec.plant.randomize
    n_plants = fleet if n_roll == 1 else max(1, fleet // n_roll)
    batch = sample_batch(spec, exp.plant, n_plants=n_plants, n_rollouts=n_roll, T=T, gen=gen,
                         randomize=randomize, init=spec.eval.initial_state, plant_sampling="random", dtype=exp.dtype,
                         disturbance=spec.eval.disturbance)
    with torch.no_grad():
        traj = rollout(exp.plant, exp.policy, exp.estimator, batch, T, keep_obs=keep)
        J = exp.loss(traj)
    return traj, J, batch


def run_evaluation(target: Path, out_root: Path, *, overrides: list[str] | None = None, fleet: int | None = None,
                   untrained: bool = False) -> EvalResult:
    from e2eqp_cli.experiment import build_experiment

    ls, run = _load_target(target, out_root, list(overrides or []), untrained)
    spec = ls.spec
    exp = build_experiment(ls)
    trained = False
    if run is not None and run.checkpoint.exists():
        ck = torch.load(run.checkpoint, weights_only=False)
        exp.load_state_dict(ck["model"])
        trained = True
    n = fleet or spec.eval.fleet
    t0 = time.perf_counter()
    traj, J, batch = evaluate_experiment(exp, fleet=n, seed=spec.eval.seed)
    wall = time.perf_counter() - t0
    per: dict[str, np.ndarray] = {"J": J.cpu().numpy()}
    xT = traj.x[-1].cpu().numpy()
    per["qp_iterations_mean"] = traj.qp_iters.float().mean(0).cpu().numpy()
    experiment: dict = {}
    bounds = exp.plant.input_bounds()
    if bounds is not None:
        lo, hi = (b.cpu().numpy() for b in bounds)
        u = traj.u.cpu().numpy()
        viol = np.maximum(u - hi, 0).max(axis=(0, 2)) + np.maximum(lo - u, 0).max(axis=(0, 2))
        per["input_bound_violation"] = viol
        experiment["constraints_held_fraction"] = float(np.mean(viol <= 1e-7))
        from e2eqp_cli.compare import saturated_fraction

        per["saturated_fraction"] = saturated_fraction(u, lo, hi)
    from e2eqp_cli.metrics import get_metric

    for m in spec.eval.metrics:
        p, e = get_metric(m).fn(exp, traj, spec)
        per.update(p)
        experiment.update(e)
    from e2eqp_cli.compare import diverged

    div = diverged(traj.x.cpu().numpy(), getattr(spec.objective.loss, "reference", None))
    per["diverged"] = div.astype(float)
    status = traj.qp_status.cpu().numpy()
    summary = {
        "name": spec.name, "fleet": int(J.numel()), "seed": spec.eval.seed, "trained": trained,
        "run": str(run.path) if run is not None else None, "horizon": int(traj.u.shape[0]),
        "wall_s": wall, "failed_rollouts": int(traj.failed.sum()), "diverged_rollouts": int(div.sum()),
        "qp_status_counts": {str(k): int(v) for k, v in zip(*np.unique(status, return_counts=True))},
        "metrics": {k: stats(v) for k, v in per.items()},
        "experiment": experiment,
        "final_state_norm": stats(np.linalg.norm(xT, axis=1)),
    }
    if run is not None:
        path = run.eval_json
    else:
        path = Path(out_root) / spec.name / "eval-untrained.json"
        path.parent.mkdir(parents=True, exist_ok=True)
    if spec.log.rollouts:  # the worst k vehicles of the fleet, worst first, for Foxglove (pose too if the plant has one)
        from e2eqp_cli.logs.mcap import log_worst_rollouts
        from e2eqp_cli.spec import resolved_yaml

        summary["mcap"] = str(path.with_suffix(".mcap"))
        summary["mcap_rollouts"] = log_worst_rollouts(exp, traj, J, path.with_suffix(".mcap"), {"spec": resolved_yaml(spec)}, "eval", spec.log.rollouts)
    from e2eqp_cli.compare import (  # per-vehicle values: the worst vehicle can be found
        unit_of,
        write_per_vehicle,
    )

    summary["units"] = {k: unit_of(k) for k in per}
    summary["per_vehicle"] = str(write_per_vehicle(path.with_suffix(".csv"), per, batch, exp.plant.state_names))
    RunDir(path.parent).write_json(path, summary)
    return EvalResult(name=spec.name, summary=summary, path=path, per_rollout=per)
