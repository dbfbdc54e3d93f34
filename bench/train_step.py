"""Benchmark: wall time and peak memory of one training iteration (forward rollout + backward) of a
constrained double-integrator MPC (N = 20, |u| ≤ 1), its breakdown (QP forward, QP backward,
plant, rest), and how time and memory grow with the batch M and the horizon T.

Run by hand: `python bench/train_step.py` (writes bench/train_step.json and prints a Markdown
table for bench/RESULTS.md). Each configuration runs in a fresh process so that peak RSS is its
own; medians of 5 repetitions after one warm-up; 1 intra-op thread (the project default).
"""

from __future__ import annotations

import json
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

SPEC = """
name: bench_train_step
plant: {kind: double_integrator, params: {dt: 0.1}}
initial_state: {states: {position: {uniform: [-3, 3]}, velocity: {uniform: [-1, 1]}}}
policy:
  structure: mpc
  horizon: 20
  cost: {Q: [1.0, 1.0], R: 1.0, P: [1.0, 1.0]}
  input_bounds: {lo: [-1.0], hi: [1.0]}
  learn: [Q, R, P]
objective: {horizon: 100, loss: {kind: quadratic, Q: [1.0, 0.1], R: 0.01}}
train: {rollouts: 128}
"""


def child(M: int, T: int) -> dict:
    import torch

    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    from e2eqp_cli.assemble import build_experiment
    from e2eqp_cli.config import load_spec
    from e2eqp_cli.objective import batch_loss
    from e2eqp_cli.qp import layer
    from e2eqp_cli.sampling import sample_batch

    ls = load_spec(None, [f"objective.horizon={T}", f"train.rollouts={M}"], text=SPEC)
    exp = build_experiment(ls)
    gen = torch.Generator().manual_seed(0)
    batch = sample_batch(ls.spec, exp.plant, n_plants=1, n_rollouts=M, T=T, gen=gen)
    timers = {"qp_fwd": 0.0, "qp_bwd": 0.0, "plant": 0.0}
    fwd, bwd = layer._QPFunction.forward, layer._QPFunction.backward
    step = exp.plant.step

    def tf(*a, **k):
        t = time.perf_counter()
        out = fwd(*a, **k)
        timers["qp_fwd"] += time.perf_counter() - t
        return out

    def tb(*a, **k):
        t = time.perf_counter()
        out = bwd(*a, **k)
        timers["qp_bwd"] += time.perf_counter() - t
        return out

    def ts(*a, **k):
        t = time.perf_counter()
        out = step(*a, **k)
        timers["plant"] += time.perf_counter() - t
        return out

    layer._QPFunction.forward = staticmethod(tf)
    layer._QPFunction.backward = staticmethod(tb)
    exp.plant.step = ts
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rows = []
    for rep in range(6):
        for k in timers:
            timers[k] = 0.0
        t0 = time.perf_counter()
        L, *_ = batch_loss(exp, batch, T)
        L.backward()
        total = time.perf_counter() - t0
        if rep:
            rows.append({"total": total, **timers, "rest": total - sum(timers.values())})
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    return {"M": M, "T": T, **med, "peak_rss_mb": peak / 1024, "rss_growth_mb": (peak - base_rss) / 1024}


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        print(json.dumps(child(int(sys.argv[2]), int(sys.argv[3]))))
        return
    configs = [(128, 100), (32, 100), (64, 100), (256, 100), (512, 100), (128, 25), (128, 50), (128, 200)]
    results = []
    for M, T in configs:
        out = subprocess.run([sys.executable, __file__, "--child", str(M), str(T)], capture_output=True, text=True, check=True)
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f"M={M} T={T}: {results[-1]['total']:.3f} s", file=sys.stderr)
    meta = {"machine": f"{platform.machine()} {platform.processor()}", "python": platform.python_version(), "threads": 1}
    Path(__file__).with_name("train_step.json").write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    print("| M | T | total s | QP fwd | QP bwd | plant | rest | peak RSS MB | RSS growth MB |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['M']} | {r['T']} | {r['total']:.3f} | {r['qp_fwd']:.3f} | {r['qp_bwd']:.3f} | {r['plant']:.3f} | {r['rest']:.3f} | {r['peak_rss_mb']:.0f} | {r['rss_growth_mb']:.0f} |")


if __name__ == "__main__":
    main()
