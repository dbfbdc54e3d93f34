"""1 vs 2 threads on the compiled paths, timed in blocks (run by hand, under a quiet machine).

    PYTHONPATH=. python bench/qp_thread_scaling.py [--batch 1024] [--reps 9] [--rounds 2]
        [--families random chain_hard chain_soft di_mpc sparse_mpc projection] [--dtype float64]

For every family of bench/qp_families.py: the median wall time of solve_qp forward+backward
(L = Σ wᵢᵀzᵢ, gradients with respect to q and h) with SolverOptions(threads=1) and threads=2,
torch at 1 thread. Unlike `bench/qp.py --peers` (every row interleaved call by call) and
`bench/qp_threads.py` (float32/float64 alternated call by call, which misses the solver's
single-entry caches), each thread count runs `--reps` calls in a row (a block), and the blocks
alternate `--rounds` times; the speed-up is 1-thread median / 2-thread median per round. A
2-thread number is only meaningful with both cores free: bench-lock keeps the other benchmarks
and heavy jobs off, not every short command, so each round also gives the CPU time the rest of
the machine used meanwhile ("others", in cores, from /proc/stat less this process). A round where
it exceeds `--quiet` (0.1 core) is marked "busy"; the summary gives the median over all rounds
and over the quiet ones (bench/thread_profile.py splits the time further; bench/thread_noise.py
compares 2 threads with two processes, to tell the solver's share of a slow round from the
machine's).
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


def _cpu():
    """(jiffies busy on the machine, jiffies of this process)."""
    f = [int(x) for x in open("/proc/stat").readline().split()[1:]]
    me = open("/proc/self/stat").read().rsplit(")", 1)[1].split()
    return f[0] + f[1] + f[2] + f[5] + f[6], int(me[11]) + int(me[12])


def _block(data, w, threads, reps):
    """(median ms of `reps` calls, the cores the rest of the machine used meanwhile)."""
    H, q, G, h, E, b = data
    ts = []
    c0, t0 = _cpu(), time.perf_counter()
    for _ in range(reps + 1):
        qq, hh = q.clone().requires_grad_(), h.clone().requires_grad_()
        t = time.perf_counter()
        z = solve_qp(H, qq, G, hh, E, b, options=SolverOptions(threads=threads))
        (z * w).sum().backward()
        ts.append(time.perf_counter() - t)
    (b1, m1), wall = _cpu(), time.perf_counter() - t0
    return statistics.median(ts[1:]) * 1e3, ((b1 - c0[0]) - (m1 - c0[1])) / 100 / wall


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--reps", type=int, default=9)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--min-block", type=float, default=0.5,
                    help="seconds a block lasts at least (more calls than --reps for a fast family), so"
                         " that /proc/stat's 10 ms ticks resolve the others' CPU time")
    ap.add_argument("--quiet", type=float, default=0.1,
                    help="a round is busy when the rest of the machine used more cores than this")
    ap.add_argument("--families", nargs="+", default=list(fam.FAMILIES))
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    dt = getattr(torch, args.dtype)
    print(f"B = {args.batch}, {args.dtype}, torch 1 thread, medians of ≥ {args.reps} calls per block"
          f" (≥ {args.min_block} s)")
    print("| family | path | round | 1 thread ms | 2 threads ms | speed-up | others (cores) 1t / 2t |")
    print("|---|---|---|---|---|---|---|")
    summary = []
    for name in args.families:
        data = tuple(None if x is None else x.to(dt) for x in fam.make(name, args.batch))
        w = torch.randn(data[1].shape, dtype=dt, generator=torch.Generator().manual_seed(1))
        _, info = solve_qp(*data, options=SolverOptions(threads=2), return_info=True)
        t = time.perf_counter()
        _block(data, w, 1, 1)
        reps = max(args.reps, int(args.min_block / (time.perf_counter() - t) * 2))  # ≥ min_block s a block
        sp, quiet = [], []
        for r in range(args.rounds):
            (t1, o1), (t2, o2) = _block(data, w, 1, reps), _block(data, w, 2, reps)
            busy = max(o1, o2) > args.quiet
            sp.append(t1 / t2)
            if not busy:
                quiet.append(t1 / t2)
            print(f"| {name} | {info.path} | {r + 1} | {t1:.2f} | {t2:.2f} | {t1 / t2:.2f} |"
                  f" {o1:.2f} / {o2:.2f}{' busy' if busy else ''} |", flush=True)
        assert torch.get_num_threads() == 1
        med_q = f"{statistics.median(quiet):.2f} [{min(quiet):.2f}, {max(quiet):.2f}]" if quiet else "-"
        summary.append(f"| {name} | {statistics.median(sp):.2f} [{min(sp):.2f}, {max(sp):.2f}] |"
                       f" {len(quiet)} of {len(sp)} | {med_q} |")
    print("\n| family | speed-up, median [min, max] over all rounds | quiet rounds | over the quiet rounds |")
    print("|---|---|---|---|")
    print("\n".join(summary))


if __name__ == "__main__":
    main()
