"""Degenerate and infeasible members on the compiled dual path (run by hand, under a quiet machine).

    PYTHONPATH=. python bench/degenerate.py [--sizes 5,20,0 10,60,2 8,40,0 15,60,5 20,100,0]
        [--densities 1.0 0.3] [--seeds 0 1] [--batch 2048] [--dtypes float64 float32] [--reps 3]
        [--infeasible-batches 128 1024]   (the defaults; --infeasible-batches with no value skips part 2)

Part 1, over-determined vertices: bench/dual_sizes.py's random QPs put z0 on ~30 % of the rows,
so many optima are vertices with more active rows than variables (and float32 rounding moves
those rows apart by ~1e-7). For each size, density, seed and dtype: how many members the kernel
hands to the torch path (`info.fallback`), the statuses, the median fwd time of `--reps` calls,
and the largest relative KKT residual of the answer (stationarity, violation, complementarity,
λ ≥ 0; float64 only: in float32 it is the data's rounding).

Part 2, one infeasible member: the hard-bounded chain of bench/qp_families.py with one member's
position bound moved past its opposite (lo > hi): fwd+bwd median of 15 calls, all feasible
against one infeasible, at each `--infeasible-batches` size, and where that member went.
1 thread, torch at 1 thread.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _kkt(H, q, G, h, E, b, z, info):
    """The largest relative KKT residual over the batch (float64)."""
    r = z @ H + q + info.lam @ G + (info.nu @ E if E is not None else 0.0)
    sc = 1 + (z @ H).abs().amax(1) + q.abs().amax(1)
    slack = h - z @ G.T
    hs = 1 + h.abs().amax(1)
    out = [r.abs().amax(1) / sc, (-slack).clamp(min=0).amax(1) / hs, (info.lam * slack.clamp(min=0)).amax(1) / hs,
           (-info.lam).clamp(min=0).amax(1)]
    if E is not None:
        out.append((z @ E.T - b).abs().amax(1) / (1 + b.abs().amax(1)))
    return max(float(x.max()) for x in out)


def vertices(args):
    import dual_sizes
    import torch

    from e2eqp_cli.qp import solve_qp

    print("| n, m, p | density | seed | dtype | B | to the torch path | statuses (solved, max-iter, infeasible) |"
          " fwd ms | max rel KKT residual |")
    print("|---|---|---|---|---|---|---|---|---|")
    for size in args.sizes:
        n, m, p = (int(x) for x in size.split(","))
        for dens in args.densities:
            for seed in args.seeds:
                data = dual_sizes.problem(args.batch, n, m, p, dens, seed)
                for dname in args.dtypes:
                    dt = getattr(torch, dname)
                    H, q, G, h, E, b = (None if x is None else x.to(dt) for x in data)
                    E, b = (E, b) if p else (None, None)
                    ts = []
                    for _ in range(args.reps + 1):
                        t = time.perf_counter()
                        z, info = solve_qp(H, q, G, h, E, b, return_info=True)
                        ts.append(time.perf_counter() - t)
                    st = torch.bincount(info.status, minlength=3).tolist()[:3]
                    kkt = _kkt(H, q, G, h, E, b, z, info) if dt == torch.float64 else float("nan")
                    print(f"| {n}, {m}, {p} | {dens} | {seed} | {dname} | {args.batch} | {int(info.fallback.sum())} |"
                          f" {st} | {statistics.median(ts[1:]) * 1e3:.1f} | {kkt:.1e} |", flush=True)


def infeasible(args):
    import qp_families as fam
    import torch

    from e2eqp_cli.qp import solve_qp

    print("\n| B | all feasible ms | one infeasible ms | that member: status, to the torch path |")
    print("|---|---|---|---|")
    for M in args.infeasible_batches:
        H, q, G, h, E, b = fam.make("chain_hard", M)
        i = int(torch.nonzero(G.abs().sum(1) > 0)[-1])  # a state row, and its opposite below
        j = int(torch.nonzero((G + G[i]).abs().sum(1) < 1e-12).flatten()[0])
        hb = h.clone()
        hb[0, i] = -hb[0, j] - 0.5
        w = torch.randn(q.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))

        def call(hh):
            qq = q.clone().requires_grad_()
            t = time.perf_counter()
            z, info = solve_qp(H, qq, G, hh, E, b, return_info=True)
            (z * w).sum().backward()
            return time.perf_counter() - t, info

        times = {0: [], 1: []}
        for r in range(16):  # interleaved
            for k, hh in ((0, h), (1, hb)):
                el, info = call(hh)
                if r:
                    times[k].append(el)
        med = [statistics.median(times[k]) * 1e3 for k in (0, 1)]
        print(f"| {M} | {med[0]:.2f} | {med[1]:.2f} | {int(info.status[0])}, {bool(info.fallback[0])} |", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", nargs="+", default=["5,20,0", "10,60,2", "8,40,0", "15,60,5", "20,100,0"])
    ap.add_argument("--densities", type=float, nargs="+", default=[1.0, 0.3])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--batch", type=int, default=2048)
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"], choices=["float64", "float32"])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--infeasible-batches", type=int, nargs="*", default=[128, 1024])
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    vertices(args)
    if args.infeasible_batches:
        infeasible(args)


if __name__ == "__main__":
    main()
