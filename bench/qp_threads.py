"""float32 vs float64 and 1 vs 2 threads on the compiled paths (run by hand, under bench-lock).

    PYTHONPATH=. python bench/qp_threads.py [--batches 128 1024] [--reps 7]

For every family of bench/qp_families.py: the median wall time of solve_qp forward+backward
(L = Σ wᵢᵀzᵢ, gradients with respect to q, h, b) in float64 and float32 with
SolverOptions(threads=1) and threads=2 (the compiled kernels split the batch into contiguous
chunks, one per numba thread), interleaved; plus the float32 answer's z and gradient error
against the exact float64 reference (first 8 members), which is what float32 allows.
CPU time (process_time) is printed beside the wall time: on a shared machine the wall time of a
2-thread run is only meaningful when both cores are free.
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


def _rel(a, b):
    a, b = a.double(), b.double()
    return float(((a - b).abs().amax(-1) / (1 + b.abs().amax(-1))).max())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", type=int, nargs="+", default=[128, 1024])
    ap.add_argument("--families", nargs="+", default=list(fam.FAMILIES))
    ap.add_argument("--reps", type=int, default=7)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print("| family | B | dtype | threads | fwd+bwd ms (wall) | cpu ms | speed-up vs 1 thread | z err | grad err |")
    print("|---|---|---|---|---|---|---|---|---|")
    for M in args.batches:
        for name in args.families:
            data = fam.make(name, M)
            H, q, G, h, E, b = data
            w = torch.randn(M, q.shape[1], dtype=torch.float64, generator=torch.Generator().manual_seed(1))
            zr, gqr, _, _, _ = fam.reference(data, 8, w)
            cases = [(dt, t) for dt in (torch.float64, torch.float32) for t in (1, 2)]
            times = {c: ([], []) for c in cases}
            errs = {}
            for rep in range(args.reps + 1):
                for dt, t in cases:
                    opts = SolverOptions(threads=t)
                    Hd, Gd = H.to(dt), G.to(dt)
                    Ed = None if E is None else E.to(dt)
                    qq, hh = q.detach().to(dt).clone().requires_grad_(), h.detach().to(dt).clone().requires_grad_()
                    bb = None if b is None else b.detach().to(dt).clone().requires_grad_()
                    c0, t0 = time.process_time(), time.perf_counter()
                    z = solve_qp(Hd, qq, Gd, hh, Ed, bb, options=opts)
                    (z * w.to(dt)).sum().backward()
                    el, cpu = time.perf_counter() - t0, time.process_time() - c0
                    if rep:  # the first round warms up (compiles, fills caches)
                        times[(dt, t)][0].append(el)
                        times[(dt, t)][1].append(cpu)
                    else:
                        errs[(dt, t)] = (_rel(z[:8].detach(), zr), _rel(qq.grad[:8], gqr))
            for dt, t in cases:
                wall = statistics.median(times[(dt, t)][0])
                cpu = statistics.median(times[(dt, t)][1])
                base = statistics.median(times[(dt, 1)][0])
                print(f"| {name} | {M} | {str(dt)[6:]} | {t} | {wall * 1e3:.2f} | {cpu * 1e3:.2f} | "
                      f"{base / wall:.2f} | {errs[(dt, t)][0]:.1e} | {errs[(dt, t)][1]:.1e} |", flush=True)


if __name__ == "__main__":
    main()
