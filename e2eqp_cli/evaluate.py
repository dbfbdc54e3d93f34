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
    policy: str = ""
    notes: list[str] | None = None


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


def _load_target(target: Path, out_root: Path, overrides: list[str], untrained: bool, trust_code: bool = False):
    """(loaded spec, run or None, notes). A spec evaluates its newest trained run (or, without one,
    its untrained policy, said in a note); a run directory evaluates its own resolved spec and the
    copy of its user code."""
    from e2eqp_cli.config import load_spec
    from e2eqp_cli.runs import check_user_code, read_spec_file, run_user_code

    notes: list[str] = []
    run_dir, spec_path = resolve_target(Path(target), Path(out_root))
    if spec_path is not None:
        ls = load_spec(spec_path, overrides, text=read_spec_file(spec_path))
        code = check_user_code(ls, trust_code)
        if code is not None:
            notes.append(f"executes user code {code}")
        if untrained:
            return ls, None, notes
        runs = [r for r in runs_of(out_root, ls.spec.name) if (r / "checkpoint.pt").exists()]
        if not runs:
            notes.append(f"no trained run of `{ls.spec.name}` under {out_root}: evaluating the untrained (initial) "
                         f"policy of {spec_path}")
            return ls, None, notes
        return ls, RunDir(runs[-1]), notes
    run = RunDir(run_dir)
    code = run_user_code(run)
    if code is not None:
        notes.append(f"executes user code {code} (the run's copy, sha256 checked)")
    ls = load_spec(run.resolved, overrides, text=read_spec_file(run.resolved))
    return ls, run, notes


def eval_rollouts_per_plant(spec) -> int:
    """Rollouts per plant of an evaluation: the eval disturbance's frequency bank when it has one
    (else the training disturbance's), one otherwise."""
    d = spec.eval.disturbance if spec.eval.disturbance is not None else spec.disturbance
    return int(d.n_frequencies) if d.kind == "sinusoid_bank" else 1


def eval_name(trained: bool, fleet: int, seed: int, overrides: list[str]) -> str:
    """`eval-trained-fleet1000-seed12345[-<hash of the other overrides>]`: evaluations of one run
    never overwrite each other."""
    import hashlib

    rest = [o for o in overrides if o.split("=", 1)[0].strip() not in ("eval.seed", "eval.fleet")]
    tag = f"-{hashlib.sha256(chr(10).join(rest).encode()).hexdigest()[:8]}" if rest else ""
    return f"eval-{'trained' if trained else 'untrained'}-fleet{fleet}-seed{seed}{tag}"


def evaluate_experiment(exp, *, fleet: int, seed: int, T: int | None = None, keep: bool = False):
    """Roll out the fleet (one batch) without gradients; returns (traj, J, batch). With a
    frequency-bank disturbance a plant carries one whole bank, so the fleet is rounded up to whole
    banks (`run_evaluation` refuses a fleet that is not a multiple)."""
    from e2eqp_cli.rollout import rollout
    from e2eqp_cli.sampling import sample_batch

    spec = exp.spec
    T = T or spec.eval.horizon or spec.objective.horizon
    gen = torch.Generator().manual_seed(seed)
    n_roll = eval_rollouts_per_plant(spec)
    randomize = spec.eval.randomize if spec.eval.randomize is not None else spec.plant.randomize
    n_plants = fleet if n_roll == 1 else max(1, -(-fleet // n_roll))
    batch = sample_batch(spec, exp.plant, n_plants=n_plants, n_rollouts=n_roll, T=T, gen=gen,
                         randomize=randomize, init=spec.eval.initial_state, plant_sampling="random", dtype=exp.dtype,
                         disturbance=spec.eval.disturbance)
    with torch.no_grad():
        traj = rollout(exp.plant, exp.policy, exp.estimator, batch, T, keep_obs=keep)
        J = exp.loss(traj)
    return traj, J, batch


def run_evaluation(target: Path, out_root: Path, *, overrides: list[str] | None = None, fleet: int | None = None,
                   untrained: bool = False, trust_code: bool = False) -> EvalResult:
    """Evaluate a run's trained policy, or (`untrained`, or a spec without a trained run) the
    initial policy of the spec; writes eval-<trained|untrained>-fleet<n>-seed<s>[-<hash>].json."""
    from e2eqp_cli.assemble import build_experiment
    from e2eqp_cli.runs import load_checkpoint

    overrides = list(overrides or [])
    ls, run, notes = _load_target(target, out_root, overrides, untrained, trust_code)
    spec = ls.spec
    n = fleet or spec.eval.fleet
    n_roll = eval_rollouts_per_plant(spec)
    if n_roll > 1 and n % n_roll:
        lo, hi = (n // n_roll) * n_roll, (n // n_roll + 1) * n_roll
        raise SpecError(f"{'--fleet' if fleet else 'eval.fleet'} {n}: the evaluation disturbance is a bank of {n_roll} "
                        f"frequencies and each plant carries one whole bank, so the fleet must be a multiple of {n_roll}; "
                        f"use {' or '.join(str(v) for v in (lo, hi) if v > 0)}")
    exp = build_experiment(ls)
    if fleet:  # the spec's own eval.fleet was checked at load; a --fleet is checked here, before allocating
        from e2eqp_cli.assemble import check_memory

        try:
            check_memory(spec, exp.plant, fleet=n)
        except SpecError as exc:
            raise SpecError(f"--fleet {n}: {exc}") from None
    trained = False
    if run is not None and not untrained:
        if not run.checkpoint.exists():
            raise SpecError(f"{run.path}: no checkpoint.pt (the run has not saved a policy yet); use --untrained for the initial policy")
        exp.load_state_dict(load_checkpoint(run.checkpoint)["model"])
        trained = True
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
    what = (f"trained policy of run {run.path}" if trained else
            f"untrained (initial) policy of {'run ' + str(run.path) if run is not None else 'spec ' + str(ls.path)}")
    summary = {
        "name": spec.name, "fleet": int(J.numel()), "seed": spec.eval.seed, "trained": trained, "policy": what,
        "run": str(run.path) if run is not None else None, "horizon": int(traj.u.shape[0]),
        "overrides": overrides, "fleet_option": fleet, "notes": notes,
        "wall_s": wall, "failed_rollouts": int((traj.failed | ~torch.isfinite(J)).sum()), "diverged_rollouts": int(div.sum()),
        "qp_status_counts": {str(k): int(v) for k, v in zip(*np.unique(status, return_counts=True))},
        "metrics": {k: stats(v) for k, v in per.items()},
        "experiment": experiment,
        "final_state_norm": stats(np.linalg.norm(xT, axis=1)),
    }
    from e2eqp_cli.runs import runs_base

    folder = run.path if run is not None else runs_base(out_root, spec.name, ls)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SpecError(f"--out {out_root}: cannot create {folder}: {exc.strerror or exc}") from None
    path = folder / (eval_name(trained, int(J.numel()), spec.eval.seed, overrides) + ".json")
    if spec.log.rollouts:  # the worst k vehicles of the fleet, worst first, for Foxglove (pose too if the plant has one)
        from e2eqp_cli.config import resolved_yaml
        from e2eqp_cli.logs.mcap import log_worst_rollouts
        from e2eqp_cli.runs import package_versions, provenance_metadata

        meta = {"spec": resolved_yaml(spec), **{f"version.{k}": v for k, v in package_versions().items()},
                **provenance_metadata(), "policy": what}
        summary["mcap"] = str(path.with_suffix(".mcap"))
        summary["mcap_rollouts"] = log_worst_rollouts(exp, traj, J, path.with_suffix(".mcap"), meta, "eval", spec.log.rollouts)
    from e2eqp_cli.compare import (  # per-vehicle values: the worst vehicle can be found
        unit_of,
        write_per_vehicle,
    )

    summary["units"] = {k: unit_of(k) for k in per}
    summary["per_vehicle"] = str(write_per_vehicle(path.with_suffix(".csv"), per, batch, exp.plant.state_names))
    RunDir(path.parent).write_json(path, summary)
    return EvalResult(name=spec.name, summary=summary, path=path, per_rollout=per, policy=what, notes=notes)
