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
    """Rollouts per plant of an evaluation: what the eval disturbance (else the training
    disturbance) fixes through its registered kind's `fixed_rollouts()` (a frequency bank: one
    per frequency), one otherwise."""
    from e2eqp_cli.disturbances import fixed_rollouts

    d = spec.eval.disturbance if spec.eval.disturbance is not None else spec.disturbance
    n = fixed_rollouts(d)
    return 1 if n is None else int(n)


def eval_name(trained: bool, fleet: int, seed: int, overrides: list[str]) -> str:
    """`eval-trained-fleet1000-seed12345[-<hash of the other overrides>]`: evaluations of one run
    never overwrite each other."""
    import hashlib

    rest = [o for o in overrides if o.split("=", 1)[0].strip() not in ("eval.seed", "eval.fleet")]
    tag = f"-{hashlib.sha256(chr(10).join(rest).encode()).hexdigest()[:8]}" if rest else ""
    return f"eval-{'trained' if trained else 'untrained'}-fleet{fleet}-seed{seed}{tag}"


def _sample(exp, *, n_plants: int, n_roll: int, T: int, gen: torch.Generator):
    from e2eqp_cli.sampling import sample_batch

    spec = exp.spec
    randomize = spec.eval.randomize if spec.eval.randomize is not None else spec.plant.randomize
    return sample_batch(spec, exp.plant, n_plants=n_plants, n_rollouts=n_roll, T=T, gen=gen,
                        randomize=randomize, init=spec.eval.initial_state, plant_sampling="random", dtype=exp.dtype,
                        disturbance=spec.eval.disturbance)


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


# ------------------------------------------------------------------ the fleet as seeded shards
#: vehicles per shard unless `--shard` says otherwise; every committed evaluation (fleet ≤ 1000)
#: is one shard, i.e. exactly the single-batch evaluation above
DEFAULT_SHARD = 10_000


def shard_seed(seed: int, k: int) -> int:
    """The seed of shard k of a fleet seeded with `seed`: shard 0 uses `seed` itself (so a fleet
    of one shard is today's single-batch fleet), shard k > 0 a 63-bit hash of (seed, k)."""
    import hashlib

    if k == 0:
        return int(seed)
    return int.from_bytes(hashlib.sha256(f"e2eqp-fleet-shard/{int(seed)}/{int(k)}".encode()).digest()[:8], "little") >> 1


def shard_ranges(fleet: int, n_roll: int, shard: int) -> list[tuple[int, int]]:
    """[(start, stop)) vehicle ranges of the shards: whole plants (a plant carries n_roll
    rollouts), `shard` vehicles rounded down to whole plants (at least one), the last one shorter."""
    per = max(1, int(shard) // n_roll) * n_roll
    return [(a, min(a + per, fleet)) for a in range(0, fleet, per)]


def take_rollouts(traj, idx):
    """The rollouts `idx` (LongTensor) of a trajectory (any dataclass of (T, B, …) tensors, a (B,)
    `failed`/`alive`-like field, and `p`, a dict of per-rollout tensors)."""
    import dataclasses

    sub = {}
    B = traj.x.shape[1]
    for f in dataclasses.fields(traj):
        v = getattr(traj, f.name)
        if v is None:
            sub[f.name] = None
        elif isinstance(v, dict):
            sub[f.name] = {k: (t[idx] if torch.is_tensor(t) and t.dim() > 0 and t.shape[0] == B else t) for k, t in v.items()}
        elif torch.is_tensor(v) and v.dim() == 1:
            sub[f.name] = v[idx]
        elif torch.is_tensor(v) and v.dim() >= 2 and v.shape[1] == B:
            sub[f.name] = v[:, idx]
        else:
            sub[f.name] = v
    return dataclasses.replace(traj, **sub)


def cat_rollouts(trajs: list):
    """Concatenate trajectories of the same horizon along the rollout axis (inverse of take)."""
    import dataclasses

    if len(trajs) == 1:
        return trajs[0]
    first = trajs[0]
    B = first.x.shape[1]
    out = {}
    for f in dataclasses.fields(first):
        vs = [getattr(t, f.name) for t in trajs]
        v = vs[0]
        if v is None:
            out[f.name] = None
        elif isinstance(v, dict):
            out[f.name] = {k: (torch.cat([d[k] for d in vs]) if torch.is_tensor(t) and t.dim() > 0 and t.shape[0] == B else t)
                           for k, t in v.items()}
        elif torch.is_tensor(v) and v.dim() == 1:
            out[f.name] = torch.cat(vs)
        elif torch.is_tensor(v) and v.dim() >= 2 and v.shape[1] == B:
            out[f.name] = torch.cat(vs, dim=1)
        else:
            out[f.name] = v
    return dataclasses.replace(first, **out)


def worst_order(J: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k largest J, worst first (non-finite counts as worst; ties: lower index)."""
    Jn = np.asarray(J, dtype=np.float64).reshape(-1)
    key = np.where(np.isfinite(Jn), Jn, np.inf)
    return np.argsort(-key, kind="stable")[: min(int(k), len(Jn))]


def shard_values(exp, traj, J, batch) -> dict:
    """Everything an evaluation keeps of one batch, all per vehicle except the metrics' own
    summaries: `per` (metric name -> (B,)), `params` (p name -> (B,)), `x0` (B, nx),
    `final_state_norm` (B,), `failed` (B,) bool, `qp_status` counts, `summaries` (metric ->
    its summary of this batch)."""
    from e2eqp_cli.compare import diverged, saturated_fraction
    from e2eqp_cli.metrics import get_metric

    spec = exp.spec
    B = int(J.numel())
    per: dict[str, np.ndarray] = {"J": J.cpu().numpy()}
    per["qp_iterations_mean"] = traj.qp_iters.float().mean(0).cpu().numpy()
    bounds = exp.plant.input_bounds()
    if bounds is not None:
        lo, hi = (b.cpu().numpy() for b in bounds)
        u = traj.u.cpu().numpy()
        per["input_bound_violation"] = np.maximum(u - hi, 0).max(axis=(0, 2)) + np.maximum(lo - u, 0).max(axis=(0, 2))
        per["saturated_fraction"] = saturated_fraction(u, lo, hi)
    summaries = {}
    for m in spec.eval.metrics:
        p, e = get_metric(m).fn(exp, traj, spec)
        per.update(p)
        summaries[m] = e
    per["diverged"] = diverged(traj.x.cpu().numpy(), getattr(spec.objective.loss, "reference", None)).astype(float)
    params = {}
    for k, v in sorted(batch.p.items()):
        a = np.asarray(v.detach().cpu().numpy() if hasattr(v, "detach") else v, dtype=float).reshape(-1)
        params[k] = np.broadcast_to(a, (B,)).copy() if a.size == 1 else a
    status = traj.qp_status.cpu().numpy()
    return {
        "n": B, "per": per, "params": params, "x0": batch.x0.detach().cpu().numpy(),
        "final_state_norm": np.linalg.norm(traj.x[-1].cpu().numpy(), axis=1),
        "failed": (traj.failed | ~torch.isfinite(J)).cpu().numpy(),
        "qp_status": {int(k): int(v) for k, v in zip(*np.unique(status, return_counts=True))},
        "summaries": summaries, "horizon": int(traj.u.shape[0]),
    }


def evaluate_shard(exp, *, seed: int, k: int, start: int, stop: int, T: int | None = None, worst: int = 0) -> dict:
    """Shard k (vehicles [start, stop)) of the fleet seeded with `seed`: its own generator
    (`shard_seed`), one batch, `shard_values`, plus the shard's `worst` rollouts (global vehicle
    indices, J, the sliced trajectory) as candidates for the fleet's worst k."""
    from e2eqp_cli.rollout import rollout

    spec = exp.spec
    T = T or spec.eval.horizon or spec.objective.horizon
    n_roll = eval_rollouts_per_plant(spec)
    gen = torch.Generator().manual_seed(shard_seed(seed, k))
    t0 = time.perf_counter()
    batch = _sample(exp, n_plants=(stop - start) // n_roll, n_roll=n_roll, T=T, gen=gen)
    with torch.no_grad():
        traj = rollout(exp.plant, exp.policy, exp.estimator, batch, T)
        J = exp.loss(traj)
    vals = shard_values(exp, traj, J, batch)
    vals["wall_s"] = time.perf_counter() - t0
    vals["start"], vals["shard"] = start, k
    if worst:
        order = worst_order(vals["per"]["J"], worst)
        vals["worst"] = {"vehicle": order + start, "J": vals["per"]["J"][order],
                         "traj": take_rollouts(traj, torch.as_tensor(order, dtype=torch.long))}
    return vals


@dataclass
class FleetResult:
    """Per-vehicle arrays of a whole fleet (vehicle i = row i): `per` metric -> (n,), `params`
    plant parameter -> (n,), `x0` (n, nx), `final_state_norm` (n,), `failed` (n,) bool; counts
    and the metrics' fleet summaries; `worst` = the fleet's worst rollouts (vehicle, J, traj)."""

    n: int
    shard: int
    shards: int
    per: dict[str, np.ndarray]
    params: dict[str, np.ndarray]
    x0: np.ndarray
    final_state_norm: np.ndarray
    failed: np.ndarray
    qp_status: dict[int, int]
    summaries: dict[str, dict]
    horizon: int
    wall_s: float
    worst: dict | None = None
    notes: list[str] | None = None
    nodes: int = 0  # Ray nodes that ran a shard (0: this process)


class _Merger:
    """Gathers shard results into preallocated per-vehicle arrays (memory: the per-vehicle arrays
    plus `worst` candidate rollouts, never a whole trajectory of the fleet)."""

    def __init__(self, n: int, worst: int):
        self.n, self.k = n, worst
        self.per = self.params = self.x0 = None
        self.final, self.failed = np.empty(n), np.zeros(n, dtype=bool)
        self.qp: dict[int, int] = {}
        self.summaries: list[dict] = []
        self.cand = None
        self.wall, self.horizon, self.count = 0.0, 0, 0
        self.nodes: set[str] = set()

    def add(self, v: dict) -> None:
        a, b = v["start"], v["start"] + v["n"]
        if self.per is None:
            self.per = {k: np.empty(self.n, dtype=np.asarray(x).dtype) for k, x in v["per"].items()}
            self.params = {k: np.empty(self.n) for k in v["params"]}
            self.x0 = np.empty((self.n, v["x0"].shape[1]))
            self.horizon = v["horizon"]
        for dst, src in ((self.per, v["per"]), (self.params, v["params"])):
            if set(dst) != set(src):
                raise RuntimeError(f"shard {v['shard']}: keys {sorted(src)} differ from the first shard's {sorted(dst)}")
            for k, x in src.items():
                dst[k][a:b] = x
        self.x0[a:b] = v["x0"]
        self.final[a:b], self.failed[a:b] = v["final_state_norm"], v["failed"]
        for s, c in v["qp_status"].items():
            self.qp[s] = self.qp.get(s, 0) + c
        self.summaries.append(v["summaries"])
        self.wall += v["wall_s"]
        self.count += 1
        if v.get("node") is not None:
            self.nodes.add(v["node"])
        if self.k and "worst" in v:
            self._keep_worst(v["worst"])

    def _keep_worst(self, w: dict) -> None:
        if self.cand is None:
            self.cand = w
        else:
            c = self.cand
            self.cand = {"vehicle": np.concatenate([c["vehicle"], w["vehicle"]]), "J": np.concatenate([c["J"], w["J"]]),
                         "traj": cat_rollouts([c["traj"], w["traj"]])}
        c = self.cand
        by_vehicle = np.argsort(c["vehicle"], kind="stable")  # ties broken by the global vehicle index
        keep = by_vehicle[worst_order(c["J"][by_vehicle], self.k)]
        self.cand = {"vehicle": c["vehicle"][keep], "J": c["J"][keep],
                     "traj": take_rollouts(c["traj"], torch.as_tensor(keep, dtype=torch.long))}


def fleet_summaries(spec, per: dict[str, np.ndarray], shard_summaries: list[dict]) -> tuple[dict, list[str]]:
    """The metrics' fleet summaries: a fleet of one shard keeps the metric's own; over several
    shards each is recomputed from the gathered per-vehicle values by the metric's registered
    `summary` (exact: quantiles, indices and fractions of the whole fleet), never averaged."""
    from e2eqp_cli.metrics import get_metric

    if len(shard_summaries) == 1:
        return dict(shard_summaries[0]), []
    out, notes = {}, []
    for m in spec.eval.metrics:
        fn = getattr(get_metric(m), "summary", None)
        if fn is None:
            notes.append(f"metric `{m}` registers no fleet summary over shards: its summary values are omitted "
                         "(its per-vehicle values are in the statistics)")
            continue
        out[m] = fn(per, spec)
    return out, notes


def check_driver_memory(exp, fleet: int) -> None:
    """Refuse (SpecError) a fleet whose per-vehicle arrays do not fit the driver's memory: the
    number of values per vehicle is counted on a probe of one plant (a few rollouts)."""
    from e2eqp_cli.assemble import _gib, machine_memory

    n_roll = eval_rollouts_per_plant(exp.spec)
    probe = evaluate_shard(exp, seed=0, k=0, start=0, stop=n_roll)
    cols = len(probe["per"]) + len(probe["params"]) + probe["x0"].shape[1] + 2
    need = int(fleet) * cols * 8 * 3 // 2  # float64 arrays plus the gather's and the CSV writer's working room
    avail = machine_memory()
    if need > avail:
        raise SpecError(f"--fleet {fleet}: keeping its {cols} values per vehicle on the driver needs about {_gib(need)}, "
                        f"more than this machine's {_gib(avail)} (lower --fleet)")


def evaluate_fleet(exp, *, fleet: int, seed: int, shard: int = DEFAULT_SHARD, T: int | None = None, worst: int = 0,
                   address: str | None = None, state: dict | None = None, workers: int = 1,
                   source: str | None = None) -> FleetResult:
    """The fleet of `fleet` vehicles seeded with `seed`, as the sequence of seeded shards of
    `shard` vehicles (`shard_ranges`, `shard_seed`), evaluated here one shard after another or,
    with `address`, as Ray tasks (`local`: a Ray instance on this machine); the result is the same
    either way. Returns per-vehicle arrays (metrics, plant parameters, x0): the shared evaluation
    an experiment can call instead of its own rollout loop."""
    n_roll = eval_rollouts_per_plant(exp.spec)
    if fleet % n_roll:
        raise SpecError(f"fleet {fleet}: each plant carries a whole bank of {n_roll} rollouts; give a multiple of {n_roll}")
    ranges = shard_ranges(fleet, n_roll, shard)
    merger = _Merger(fleet, worst)
    if address is None:
        for k, (a, b) in enumerate(ranges):
            merger.add(evaluate_shard(exp, seed=seed, k=k, start=a, stop=b, T=T, worst=worst))
    else:
        _ray_shards(exp, ranges, merger, seed=seed, T=T, worst=worst, address=address,
                    state=exp.state_dict() if state is None else state, workers=workers, source=source)
    summaries, notes = fleet_summaries(exp.spec, merger.per, merger.summaries)
    c = merger.cand
    return FleetResult(n=fleet, shard=max(1, int(shard) // n_roll) * n_roll, shards=len(ranges), per=merger.per,
                       params=merger.params, x0=merger.x0, final_state_norm=merger.final, failed=merger.failed,
                       qp_status=dict(sorted(merger.qp.items())), summaries=summaries, horizon=merger.horizon,
                       wall_s=merger.wall, worst=c, notes=notes, nodes=len(merger.nodes))


def ray_connect(address: str, workers: int) -> None:
    """Connect to Ray (sweeps and sharded evaluations): `local` starts a Ray instance of `workers`
    CPUs on this machine, anything else is a cluster address."""
    try:
        import ray
    except ImportError:
        raise SpecError("--address needs Ray: pip install -e '.[ray]'") from None
    if address == "local":
        ray.init(num_cpus=max(1, workers), include_dashboard=False, ignore_reinit_error=True)
    else:
        ray.init(address=address, ignore_reinit_error=True)


def _shard_task(resolved: str, source: str, state: dict | None, seed: int, k: int, start: int, stop: int,
                T: int | None, worst: int, threads: int = 1) -> dict:
    """A Ray task: rebuild the experiment from the resolved spec text (no file of the driver is
    read), load θ, evaluate shard k with the driver's intra-op thread count (a reduction split
    over another number of threads may round differently); returns numpy arrays and the shard's
    worst rollouts."""
    from e2eqp_cli.assemble import build_experiment
    from e2eqp_cli.config import load_spec

    torch.set_num_threads(max(1, int(threads)))
    torch.set_default_dtype(torch.float64)  # what the CLI sets at its edge
    exp = build_experiment(load_spec(source, [], text=resolved))
    if state is not None:
        exp.load_state_dict(state)
    out = evaluate_shard(exp, seed=seed, k=k, start=start, stop=stop, T=T, worst=worst)
    try:
        import ray

        out["node"] = ray.get_runtime_context().get_node_id()
    except Exception:  # noqa: BLE001 - outside Ray (a direct call): no node id
        out["node"] = None
    return out


def _ray_shards(exp, ranges, merger: _Merger, *, seed, T, worst, address, state, workers, source) -> None:
    from e2eqp_cli.config import resolved_yaml

    ray_connect(address, workers)
    import ray

    resolved = resolved_yaml(exp.spec)
    remote = ray.remote(_shard_task)
    state_ref = ray.put(state)
    threads = torch.get_num_threads()
    pending = {remote.remote(resolved, source or "<resolved spec>", state_ref, seed, k, a, b, T, worst, threads): k
               for k, (a, b) in enumerate(ranges)}
    while pending:  # merged as they finish: one shard's values in driver memory at a time
        done, _ = ray.wait(list(pending), num_returns=1)
        merger.add(ray.get(done[0]))
        del pending[done[0]]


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
