"""Benchmark: bound-only QPs with an ill-conditioned H, kernel vs torch path (run by hand).

    PYTHONPATH=. python bench/ill_conditioned.py

256 random box QPs per row, H = U diag(logspace(0, log10 cond)) Uᵀ, q scaled by √cond,
|z| ≤ 1, float64, 1 thread. Reports the members each path hands to the general path, mean
iterations, wall time of one call, the two paths' largest difference, and the first 8 members'
error against the exact reference (tests/qp/reference.py).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "qp"))
from reference import batch_reference  # noqa: E402

from e2eqp_cli.qp import SolverOptions, solve_qp  # noqa: E402

CASES = [(20, 1e2), (20, 1e6), (60, 1e4), (60, 1e8), (100, 1e6), (30, 1e10)]


def main():
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    g = torch.Generator().manual_seed(0)
    print("| n | cond(H) | to the general path, kernel / torch | mean iterations, kernel / torch "
          "| time ms, kernel / torch | max |z_k − z_t| | max rel err vs reference (8 members) |")
    print("|---|---|---|---|---|---|---|")
    for n, cond in CASES:
        U, _ = torch.linalg.qr(torch.randn(n, n, generator=g))
        H = U @ torch.diag(torch.logspace(0, float(torch.log10(torch.tensor(cond))), n)) @ U.T
        H = 0.5 * (H + H.T)
        q = torch.randn(256, n, generator=g) * cond ** 0.5
        G, h = torch.cat([torch.eye(n), -torch.eye(n)]), torch.ones(2 * n)
        row = {}
        for enabled in (True, False):
            opts = SolverOptions(kernel=enabled)
            solve_qp(H, q[:2], G, h, options=opts)  # warm-up (compile, memos)
            t = time.perf_counter()
            z, info = solve_qp(H, q, G, h, options=opts, return_info=True)
            ms = (time.perf_counter() - t) * 1e3
            # the members the bound path handed to the general path, and the bound path's mean
            # iterations (theirs included: they are the sum over both paths)
            row[enabled] = (z, int(info.fallback.sum()), float(info.iterations.double().mean()), ms)
        zr, _ = batch_reference(H, q[:8], G, h)
        zk, zt = row[True][0], row[False][0]
        err = float(((zk[:8] - zr).norm(dim=1) / (1 + zr.norm(dim=1))).max())
        print(f"| {n} | {cond:.0e} | {row[True][1]} / {row[False][1]} | {row[True][2]:.1f} / {row[False][2]:.1f} "
              f"| {row[True][3]:.1f} / {row[False][3]:.1f} | {float((zk - zt).abs().max()):.1e} | {err:.1e} |", flush=True)


if __name__ == "__main__":
    main()
