"""Minor page faults per solve_qp call, and what one costs on this machine (run by hand).

    PYTHONPATH=. python bench/page_faults.py [--batch 1024] [--calls 20]
        [--families projection di_mpc sparse_mpc chain_hard chain_soft random]

For every family of bench/qp_families.py at 1 and 2 threads: the minor faults per forward+backward
call (getrusage, after 5 warm calls) and the call's mean time; then the cost of one fault, timed by
touching each page of a fresh 8 MB anonymous mapping. glibc hands large arrays back to the
kernel when they are freed (mmap above its threshold, trimming at the top of the heap), so the
next call faults them in again; `MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=1073741824`
in the environment keeps them (bench/RESULTS.md, Round 16, for what that changed).
"""

from __future__ import annotations

import argparse
import mmap
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import qp_families as fam  # noqa: E402

from e2eqp_cli.qp import SolverOptions, solve_qp  # noqa: E402


def _faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def fault_cost(pages: int = 2048) -> float:
    """Seconds per minor fault: touch one byte of each page of a fresh anonymous mapping."""
    m = mmap.mmap(-1, pages * mmap.PAGESIZE)
    a = np.frombuffer(m, dtype=np.uint8)
    f0, t = _faults(), time.perf_counter()
    a[:: mmap.PAGESIZE] = 1
    dt, n = time.perf_counter() - t, _faults() - f0
    del a
    m.close()
    return dt / max(n, 1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--families", nargs="+", default=list(fam.FAMILIES))
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"B = {args.batch}, float64, mean of {args.calls} calls after 5 warm ones")
    print("| family | threads | minor faults per call | ms per call |")
    print("|---|---|---|---|")
    for name in args.families:
        H, q, G, h, E, b = fam.make(name, args.batch)
        w = torch.randn(q.shape, dtype=q.dtype, generator=torch.Generator().manual_seed(1))
        for threads in (1, 2):
            opts = SolverOptions(threads=threads)

            def call():
                qq, hh = q.clone().requires_grad_(), h.clone().requires_grad_()
                z = solve_qp(H, qq, G, hh, E, b, options=opts)
                (z * w).sum().backward()

            for _ in range(5):
                call()
            f0, t = _faults(), time.perf_counter()
            for _ in range(args.calls):
                call()
            dt = (time.perf_counter() - t) / args.calls
            print(f"| {name} | {threads} | {(_faults() - f0) / args.calls:.0f} | {dt * 1e3:.2f} |", flush=True)
    costs = sorted(fault_cost() for _ in range(3))
    print(f"\none minor fault: {costs[1] * 1e6:.2f} µs (median of 3 runs of 2048 pages)")


if __name__ == "__main__":
    main()
