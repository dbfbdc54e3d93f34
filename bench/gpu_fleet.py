"""The lander fleet on a device: one no-grad closed-loop rollout of 100,000 vehicles (prepared for
a GPU; run by `bench/gpu.py --fleet`, or alone).

    PYTHONPATH=. python bench/gpu_fleet.py [--spec specs/lander_dr.yaml] [--fleet 100000] [--reps 3]
    PYTHONPATH=. python bench/gpu_fleet.py --dry-run     # the same code on the CPU, 64 vehicles

The fleet is drawn on the CPU with the spec's evaluation distribution (one generator, seed
--seed) and moved to the device with the untrained policy of the spec (its initial θ: this
times the engine, not a training run). Reported: the median wall time of the rollout
(torch.cuda.synchronize around it), vehicles per second, the fraction of QP solves that came
back SOLVED, and a check: the first 256 vehicles' trajectories against the same vehicles
rolled out on the CPU (the compiled kernels there), which must agree to 1e-6 (float64).
--dry-run takes the torch path (kernels off) on the CPU instead of the device: a check that
the script still runs on this tree, not a timing. Exit status 1 when the check fails or the
rollout raises (the error is printed).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent


def _experiment(spec: Path, kernel: bool | None):
    from e2eqp_cli.assemble import build_experiment
    from e2eqp_cli.config import load_spec

    sets = [] if kernel is None else [f"policy.solver.kernel={str(kernel).lower()}"]
    return build_experiment(load_spec(spec, sets))


def _fleet(exp, n: int, seed: int, T: int):
    from e2eqp_cli.fleet import _sample

    return _sample(exp, n_plants=n, n_roll=1, T=T, gen=torch.Generator().manual_seed(seed))


def _to(batch, dev):
    mv = lambda t: None if t is None else t.to(dev)
    return dataclasses.replace(batch, x0=mv(batch.x0), p={k: mv(v) for k, v in batch.p.items()},
                               w=mv(batch.w), v=mv(batch.v), omega=mv(batch.omega))


def _head(batch, k: int):
    cut = lambda t, d: None if t is None else (t[:k] if d == 0 else t[:, :k])
    return dataclasses.replace(batch, x0=cut(batch.x0, 0), p={n: cut(v, 0) for n, v in batch.p.items()},
                               w=cut(batch.w, 1), v=cut(batch.v, 1), omega=cut(batch.omega, 0), n_plants=k)


def run(spec: Path, fleet: int, reps: int, seed: int, dry_run: bool) -> int:
    from e2eqp_cli.qp import SOLVED
    from e2eqp_cli.rollout import rollout

    dev = torch.device("cpu" if dry_run or not torch.cuda.is_available() else "cuda")
    if dev.type == "cpu" and not dry_run:
        print("no CUDA device: nothing to do (--dry-run runs the script on the CPU)")
        return 1
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    exp = _experiment(spec, False if dry_run else None)
    T = exp.spec.eval.horizon or exp.spec.objective.horizon
    batch = _fleet(exp, fleet, seed, T)
    k = min(256, fleet)
    ref = _experiment(spec, None)  # the CPU reference: compiled kernels where they apply
    with torch.no_grad():
        xr = rollout(ref.plant, ref.policy, ref.estimator, _head(batch, k), T).x
    exp.policy.to(dev)
    exp.estimator.to(dev)
    on_dev = _to(batch, dev)
    out, ts = {}, []
    for _ in range(reps):
        sync()
        t = time.perf_counter()
        with torch.no_grad():
            out["traj"] = rollout(exp.plant, exp.policy, exp.estimator, on_dev, T)
        sync()
        ts.append(time.perf_counter() - t)
    traj = out["traj"]
    dx = float((traj.x[:, :k].cpu() - xr).abs().max())
    st = traj.qp_status.cpu()
    solves = st[st >= 0]  # −1: no QP at that step (a vehicle at rest after touchdown)
    solved = f"{float((solves == SOLVED).double().mean()):.4f} of {solves.numel()}" if solves.numel() else "no QP"
    t = statistics.median(ts)
    where = torch.cuda.get_device_name(0) if dev.type == "cuda" else "cpu (dry run, torch path)"
    print(f"| lander fleet ({spec.name}) | {fleet} | T = {T} | {where} | {t:.2f} s | {fleet / t:,.0f} vehicles/s "
          f"| SOLVED {solved} | failed vehicles {int(traj.failed.sum())} | max |x − x_cpu| over {k} vehicles {dx:.1e} |", flush=True)
    return 0 if dx <= 1e-6 else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spec", type=Path, default=ROOT / "specs" / "lander_dr.yaml")
    ap.add_argument("--fleet", type=int, default=100_000)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--dry-run", action="store_true", help="on the CPU (torch path), 64 vehicles, 1 rep")
    a = ap.parse_args(argv)
    if a.dry_run:
        a.fleet, a.reps = min(a.fleet, 64), 1
    try:
        return run(a.spec, a.fleet, a.reps, a.seed, a.dry_run)
    except Exception as exc:  # a device mismatch on a real GPU must be reported, not end the session
        print(f"| lander fleet | {a.fleet} | failed: {type(exc).__name__}: {exc} |", flush=True)
        return 1


if __name__ == "__main__":
    sys.exit(main())
