"""The fleet as seeded shards: shard seeding and ranges, one shard's evaluation
(`evaluate_shard`), the driver's merger of per-vehicle arrays and the fleet's worst-k rollouts,
the metrics' fleet summaries, and the Ray task (`ray_connect`, `_shard_task`). `evaluate_fleet`
is the shared entry point; `e2eqp_cli.evaluate` re-exports every name (its docstring describes
the decomposition)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from e2eqp_cli.errors import SpecError


def eval_rollouts_per_plant(spec) -> int:
    """Rollouts per plant of an evaluation: what the eval disturbance (else the training
    disturbance) fixes through its registered kind's `fixed_rollouts()` (a frequency bank: one
    per frequency), one otherwise."""
    from e2eqp_cli.disturbances import fixed_rollouts

    d = spec.eval.disturbance if spec.eval.disturbance is not None else spec.disturbance
    n = fixed_rollouts(d)
    return 1 if n is None else int(n)


def _sample(exp, *, n_plants: int, n_roll: int, T: int, gen: torch.Generator):
    from e2eqp_cli.sampling import sample_batch

    spec = exp.spec
    randomize = spec.eval.randomize if spec.eval.randomize is not None else spec.plant.randomize
    return sample_batch(spec, exp.plant, n_plants=n_plants, n_rollouts=n_roll, T=T, gen=gen,
                        randomize=randomize, init=spec.eval.initial_state, plant_sampling="random", dtype=exp.dtype,
                        disturbance=spec.eval.disturbance)


# ------------------------------------------------------------------ the fleet as seeded shards
#: vehicles per shard unless `--shard` says otherwise; every committed evaluation (fleet ≤ 1000)
#: is one shard, i.e. exactly the single-batch evaluation of `evaluate.evaluate_experiment`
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
