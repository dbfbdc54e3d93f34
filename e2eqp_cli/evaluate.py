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

from e2eqp_cli.errors import SpecError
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
    }


# ------------------------------------------------------------------------ experiment metrics
def _idx(plant, *names):
    """Index of the first of `names` that is a state of the plant (spellings differ: ydot, y_dot)."""
    states = list(plant.state_names)
    for n in names:
        if n in states:
            return states.index(n)
    raise SpecError(f"eval.metrics: plant `{plant.name}` has no state {' or '.join(f'`{n}`' for n in names)}; states: {', '.join(states)}")


from e2eqp_cli.plants.touchdown import landing_metrics  # noqa: E402  (at touchdown; the fixed-time miss is `miss_at_T`)


def cartpole_metrics(exp, traj, spec) -> tuple[dict[str, np.ndarray], dict]:
    """Upright over the last second: |θ − π| < 0.1 rad and |θ̇| < 0.5 rad/s at every step."""
    plant = exp.plant
    x = traj.x.detach().cpu().numpy()
    ith, ithd = _idx(plant, "theta"), _idx(plant, "theta_dot")
    n_last = max(1, int(round(1.0 / plant.dt)))
    th = x[-n_last:, :, ith]
    dev = np.abs(np.arctan2(np.sin(th - np.pi), np.cos(th - np.pi)))
    ok = (dev < 0.1).all(0) & (np.abs(x[-n_last:, :, ithd]) < 0.5).all(0)
    per = {"final_angle_error": dev[-1], "upright": ok.astype(float)}
    return per, {"success_rate": float(ok.mean())}


def tracking_metrics(exp, traj, spec) -> tuple[dict[str, np.ndarray], dict]:
    """Position error to the reference: time to reach 10 cm and stay, steady-state (last 2 s), RMS."""
    plant = exp.plant
    ref = np.asarray(spec.objective.loss.reference or [0.0] * plant.nx)
    idx = [i for i, n in enumerate(plant.state_names) if n in ("px", "py", "pz", "x", "y", "z")][:3]
    x = traj.x.detach().cpu().numpy()
    e = np.linalg.norm(x[:, :, idx] - ref[idx], axis=2)  # (T+1, B)
    dt = plant.dt
    inside = e < 0.10
    T1 = e.shape[0]
    settle = np.full(e.shape[1], np.nan)
    for b in range(e.shape[1]):
        outside = np.nonzero(~inside[:, b])[0]
        if outside.size == 0:
            settle[b] = 0.0
        elif outside[-1] < T1 - 1:
            settle[b] = (outside[-1] + 1) * dt
    n_last = max(1, int(round(2.0 / dt)))
    u = traj.u.detach().cpu().numpy()
    per = {
        "time_to_10cm": settle, "steady_state_error": e[-n_last:].mean(0),
        "rms_error": np.sqrt((e ** 2).mean(0)), "control_effort": np.sqrt((np.diff(u, axis=0) ** 2).sum(axis=(0, 2))),
    }
    return per, {"fraction_settled_10cm": float(np.isfinite(settle).mean())}


EXPERIMENT_METRICS = {"landing": landing_metrics, "cartpole_upright": cartpole_metrics, "tracking": tracking_metrics}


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
    for m in spec.eval.metrics:
        if m not in EXPERIMENT_METRICS:
            from e2eqp_cli.errors import did_you_mean

            raise SpecError(f"eval.metrics: unknown metric `{m}`; known: {', '.join(EXPERIMENT_METRICS)}.{did_you_mean(m, list(EXPERIMENT_METRICS))}")
        p, e = EXPERIMENT_METRICS[m](exp, traj, spec)
        per.update(p)
        experiment.update(e)
    status = traj.qp_status.cpu().numpy()
    summary = {
        "name": spec.name, "fleet": int(J.numel()), "seed": spec.eval.seed, "trained": trained,
        "run": str(run.path) if run is not None else None, "horizon": int(traj.u.shape[0]),
        "wall_s": wall, "failed_rollouts": int(traj.failed.sum()),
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
    if spec.log.rollouts:  # the first vehicles of the fleet, for Foxglove (pose too if the plant has one)
        from e2eqp_cli.spec import resolved_yaml
        from e2eqp_cli.train import log_rollouts

        summary["mcap"] = str(path.with_suffix(".mcap"))
        log_rollouts(exp, traj, J, path.with_suffix(".mcap"), {"spec": resolved_yaml(spec)}, "eval", spec.log.rollouts)
    RunDir(path.parent).write_json(path, summary)
    return EvalResult(name=spec.name, summary=summary, path=path, per_rollout=per)
