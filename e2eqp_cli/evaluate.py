"""Fleet evaluation: rollouts of a trained (or untrained) policy on a fresh seeded fleet, without
gradients; `eval.json` with per-metric mean, median, p95, p99, max, min, std plus the experiment's
own metrics, and a per-vehicle CSV.

The fleet of n vehicles seeded with s is the sequence of shards of `shard` vehicles (whole plants;
default DEFAULT_SHARD): shard k is one batch drawn from its own generator seeded with
`shard_seed(s, k)` (shard 0: s itself, so a fleet of one shard is the single-batch fleet of
`evaluate_experiment`). Shards run one after another here or as Ray tasks (`--address`); the
driver gathers per-vehicle arrays only (never a whole trajectory) and computes every statistic,
every metric summary (the metric's registered `summary`) and the worst-k rollouts for the MCAP
log over the whole fleet. `evaluate_fleet` is the shared entry point that returns the per-vehicle
arrays (metrics, plant parameters, x0).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from e2eqp_cli.errors import SpecError
from e2eqp_cli.fleet import (  # noqa: F401 - the fleet-as-shards machinery, re-exported (its old home)
    DEFAULT_SHARD,
    FleetResult,
    _Merger,
    _ray_shards,
    _sample,
    _shard_task,
    cat_rollouts,
    check_driver_memory,
    eval_rollouts_per_plant,
    evaluate_fleet,
    evaluate_shard,
    fleet_summaries,
    ray_connect,
    shard_ranges,
    shard_seed,
    shard_values,
    take_rollouts,
    worst_order,
)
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


def eval_name(trained: bool, fleet: int, seed: int, overrides: list[str]) -> str:
    """`eval-trained-fleet1000-seed12345[-<hash of the other overrides>]`: evaluations of one run
    never overwrite each other."""
    import hashlib

    rest = [o for o in overrides if o.split("=", 1)[0].strip() not in ("eval.seed", "eval.fleet")]
    tag = f"-{hashlib.sha256(chr(10).join(rest).encode()).hexdigest()[:8]}" if rest else ""
    return f"eval-{'trained' if trained else 'untrained'}-fleet{fleet}-seed{seed}{tag}"


def evaluate_experiment(exp, *, fleet: int, seed: int, T: int | None = None, keep: bool = False):
    """Roll out the fleet (one batch, one generator seeded with `seed`) without gradients; returns
    (traj, J, batch). With a frequency-bank disturbance a plant carries one whole bank, so the
    fleet is rounded up to whole banks (`run_evaluation` refuses a fleet that is not a multiple).
    This is shard 0 of `evaluate_fleet`'s decomposition: for a fleet of at most one shard both
    give the same vehicles."""
    from e2eqp_cli.rollout import rollout

    spec = exp.spec
    T = T or spec.eval.horizon or spec.objective.horizon
    gen = torch.Generator().manual_seed(seed)
    n_roll = eval_rollouts_per_plant(spec)
    n_plants = fleet if n_roll == 1 else max(1, -(-fleet // n_roll))
    batch = _sample(exp, n_plants=n_plants, n_roll=n_roll, T=T, gen=gen)
    with torch.no_grad():
        traj = rollout(exp.plant, exp.policy, exp.estimator, batch, T, keep_obs=keep)
        J = exp.loss(traj)
    return traj, J, batch


def run_evaluation(target: Path, out_root: Path, *, overrides: list[str] | None = None, fleet: int | None = None,
                   untrained: bool = False, trust_code: bool = False, shard: int | None = None,
                   address: str | None = None, workers: int = 2) -> EvalResult:
    """Evaluate a run's trained policy, or (`untrained`, or a spec without a trained run) the
    initial policy of the spec; writes eval-<trained|untrained>-fleet<n>-seed<s>[-<hash>].json.
    The fleet is a sequence of seeded shards of `shard` vehicles (default DEFAULT_SHARD), run here
    or, with `address`, on Ray workers: the same numbers either way."""
    from e2eqp_cli.assemble import build_experiment
    from e2eqp_cli.runs import load_checkpoint

    overrides = list(overrides or [])
    ls, run, notes = _load_target(target, out_root, overrides, untrained, trust_code)
    spec = ls.spec
    n, n_roll, shard_n = _fleet_and_shard(ls, fleet, shard, address, notes)
    exp = build_experiment(ls)
    if fleet or shard is not None:  # the spec's own eval.fleet was checked at load; a shard is checked here, before allocating
        _check_shard_memory(exp, spec, n, n_roll, shard_n)
    trained = False
    if run is not None and not untrained:
        if not run.checkpoint.exists():
            raise SpecError(f"{run.path}: no checkpoint.pt (the run has not saved a policy yet); use --untrained for the initial policy")
        exp.load_state_dict(load_checkpoint(run.checkpoint)["model"])
        trained = True
    t0 = time.perf_counter()
    fr = evaluate_fleet(exp, fleet=n, seed=spec.eval.seed, shard=shard_n, worst=spec.log.rollouts, address=address,
                        workers=workers, source=str(ls.path) if ls.path is not None else None)
    wall = time.perf_counter() - t0
    notes += fr.notes or []
    per = fr.per
    what = (f"trained policy of run {run.path}" if trained else
            f"untrained (initial) policy of {'run ' + str(run.path) if run is not None else 'spec ' + str(ls.path)}")
    summary = _summary(spec, fr, run, trained, what, overrides, fleet, notes, wall, address)
    path = _write_evaluation(exp, spec, ls, fr, run, out_root, summary, what, trained, overrides, shard_n)
    return EvalResult(name=spec.name, summary=summary, path=path, per_rollout=per, policy=what, notes=notes)


def _fleet_and_shard(ls, fleet: int | None, shard: int | None, address: str | None, notes: list[str]) -> tuple[int, int, int]:
    """(fleet size, rollouts per plant, vehicles per shard), refusing a fleet that is not whole banks,
    a shard < 1, and user code with --address."""
    spec = ls.spec
    n = fleet or spec.eval.fleet
    n_roll = eval_rollouts_per_plant(spec)
    if n_roll > 1 and n % n_roll:
        lo, hi = (n // n_roll) * n_roll, (n // n_roll + 1) * n_roll
        raise SpecError(f"{'--fleet' if fleet else 'eval.fleet'} {n}: the evaluation disturbance is a bank of {n_roll} "
                        f"frequencies and each plant carries one whole bank, so the fleet must be a multiple of {n_roll}; "
                        f"use {' or '.join(str(v) for v in (lo, hi) if v > 0)}")
    shard_n = DEFAULT_SHARD if shard is None else int(shard)
    if shard_n < 1:
        raise SpecError(f"--shard {shard_n}: the vehicles per shard must be >= 1")
    if address is not None and any(nt.startswith("executes user code") for nt in notes):
        raise SpecError(f"--address: {ls.path} executes user code, which Ray workers on other nodes do not have; "
                        "evaluate it without --address")
    return n, n_roll, shard_n


def _check_shard_memory(exp, spec, n: int, n_roll: int, shard_n: int) -> None:
    """--fleet/--shard: one shard must fit the memory check, and the per-vehicle arrays the driver."""
    from e2eqp_cli.assemble import check_memory

    one = min(n, max(1, shard_n // n_roll) * n_roll)
    try:
        check_memory(spec, exp.plant, fleet=one)
    except SpecError as exc:
        raise SpecError(f"--fleet {n} (shards of {one}): {exc}") from None
    if n > one:
        check_driver_memory(exp, n)


def _summary(spec, fr, run, trained: bool, what: str, overrides: list[str], fleet: int | None, notes: list[str],
             wall: float, address: str | None) -> dict:
    """The eval-*.json summary of a fleet result (before its files are written)."""
    per = fr.per
    experiment: dict = {}
    if "input_bound_violation" in per:
        experiment["constraints_held_fraction"] = float(np.mean(per["input_bound_violation"] <= 1e-7))
    for e in fr.summaries.values():
        experiment.update(e)
    div = per["diverged"] > 0.5
    summary = {
        "name": spec.name, "fleet": int(fr.n), "seed": spec.eval.seed, "trained": trained, "policy": what,
        "run": str(run.path) if run is not None else None, "horizon": fr.horizon,
        "overrides": overrides, "fleet_option": fleet, "notes": notes,
        "wall_s": wall, "failed_rollouts": int(fr.failed.sum()), "diverged_rollouts": int(div.sum()),
        "qp_status_counts": {str(k): int(v) for k, v in fr.qp_status.items()},
        "metrics": {k: stats(v) for k, v in per.items()},
        "experiment": experiment,
        "final_state_norm": stats(fr.final_state_norm),
        "shards": {"size": fr.shard, "count": fr.shards, "ray": address, "nodes": fr.nodes,
                   "rollout_s": fr.wall_s},
    }
    return summary


def _write_evaluation(exp, spec, ls, fr, run, out_root: Path, summary: dict, what: str, trained: bool,
                      overrides: list[str], shard_n: int) -> Path:
    """Write eval-*.json (and its worst-rollout MCAP and per-vehicle CSV) into the run's folder, or
    --out/<name>/ for a spec; returns the JSON's path."""
    per = fr.per
    from e2eqp_cli.runs import runs_base

    folder = run.path if run is not None else runs_base(out_root, spec.name, ls)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SpecError(f"--out {out_root}: cannot create {folder}: {exc.strerror or exc}") from None
    name = eval_name(trained, int(fr.n), spec.eval.seed, overrides)
    if shard_n != DEFAULT_SHARD and fr.shards > 1:  # another decomposition is another fleet
        name += f"-shard{fr.shard}"
    path = folder / (name + ".json")
    if spec.log.rollouts and fr.worst is not None:  # the worst k vehicles of the fleet, worst first, for Foxglove
        from e2eqp_cli.config import resolved_yaml
        from e2eqp_cli.logs.mcap import log_selected_rollouts
        from e2eqp_cli.runs import package_versions, provenance_metadata

        meta = {"spec": resolved_yaml(spec), **{f"version.{k}": v for k, v in package_versions().items()},
                **provenance_metadata(), "policy": what}
        summary["mcap"] = str(path.with_suffix(".mcap"))
        w = fr.worst
        summary["mcap_rollouts"] = log_selected_rollouts(exp, w["traj"], w["J"], w["vehicle"], path.with_suffix(".mcap"),
                                                         meta, "eval")
    from e2eqp_cli.compare import (  # per-vehicle values: the worst vehicle can be found
        unit_of,
        write_per_vehicle,
    )

    summary["units"] = {k: unit_of(k) for k in per}
    from types import SimpleNamespace

    summary["per_vehicle"] = str(write_per_vehicle(path.with_suffix(".csv"), per, SimpleNamespace(p=fr.params, x0=fr.x0),
                                                   exp.plant.state_names))
    RunDir(path.parent).write_json(path, summary)
    return path
