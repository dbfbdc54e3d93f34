"""1 vs 2 threads on the compiled paths, timed in blocks (run by hand, under a quiet machine).

    PYTHONPATH=. python bench/qp_thread_scaling.py [--batch 1024] [--reps 9] [--rounds 2]
        [--families random chain_hard chain_soft di_mpc sparse_mpc projection] [--dtype float64]

For every family of bench/qp_families.py: the median wall time of solve_qp forward+backward
(L = Σ wᵢᵀzᵢ, gradients with respect to q and h) with SolverOptions(threads=1) and threads=2,
torch at 1 thread. Unlike `bench/qp.py --peers` (every row interleaved call by call) and
`bench/qp_threads.py` (float32/float64 alternated call by call, which misses the solver's
single-entry caches), each thread count runs `--reps` calls in a row (a block), and the blocks
alternate `--rounds` times; the speed-up is 1-thread median / 2-thread median per round. A
2-thread number is only meaningful with both cores free.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import qp_families as fam  # noqa: E402

from e2eqp_cli.qp import SolverOptions, solve_qp  # noqa: E402


def _block(data, w, threads, reps):
    H, q, G, h, E, b = data
    ts = []
    for _ in range(reps + 1):
        qq, hh = q.clone().requires_grad_(), h.clone().requires_grad_()
        t0 = time.perf_counter()
        z = solve_qp(H, qq, G, hh, E, b, options=SolverOptions(threads=threads))
        (z * w).sum().backward()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts[1:]) * 1e3


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--reps", type=int, default=9)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--families", nargs="+", default=list(fam.FAMILIES))
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    dt = getattr(torch, args.dtype)
    print(f"B = {args.batch}, {args.dtype}, torch 1 thread, medians of {args.reps} calls per block")
    print("| family | path | round | 1 thread ms | 2 threads ms | speed-up |")
    print("|---|---|---|---|---|---|")
    for name in args.families:
        data = tuple(None if x is None else x.to(dt) for x in fam.make(name, args.batch))
        w = torch.randn(data[1].shape, dtype=dt, generator=torch.Generator().manual_seed(1))
        _, info = solve_qp(*data, options=SolverOptions(threads=2), return_info=True)
        for r in range(args.rounds):
            t1, t2 = _block(data, w, 1, args.reps), _block(data, w, 2, args.reps)
            print(f"| {name} | {info.path} | {r + 1} | {t1:.2f} | {t2:.2f} | {t1 / t2:.2f} |", flush=True)
        assert torch.get_num_threads() == 1


if __name__ == "__main__":
    main()
