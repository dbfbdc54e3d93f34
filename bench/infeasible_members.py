"""What infeasible members cost a state-bounded batch (run by hand, under bench-lock).

    PYTHONPATH=. python bench/infeasible_members.py [--batches 128 1024] [--bad 0 1 8] [--reps 20]
        [--families chain_hard di_state] [--out FILE]

Each family is a shared-H, G batch of general rows (qp_families' chain_hard: the six-state spring
chain, N = 20, |u| ≤ 1 and |position| ≤ 1.2 on every step; di_state: the condensed double
integrator, N = 10, |u| ≤ 1 and |position| ≤ 1, x0 = 0.5·randn: a few members of each batch are
infeasible on their own, starts from which no |u| ≤ 1 keeps |position| ≤ 1). `bad` members more
are made infeasible by lowering, in member i, the bound of a row's opposite below what its own
bound allows (the pair g z ≤ h_j, −g z ≤ h_k with h_k = −h_j − 0.5: no point). fwd+bwd medians (L = Σ wᵢᵀzᵢ, gradients in
q and h), the batches interleaved call by call in one process, 1 thread, float64; per row the
statuses and how many members went to the torch path (info.fallback). Only the public API is
used, so the same script times an older checkout (PYTHONPATH=<checkout>) for an A/B.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _di_state(M, seed=0, N=10):
    import qp_families as fam
    import torch

    f64 = torch.float64
    A, B = fam.double_integrator()
    H, F, Phi, Gam = fam._condensed_cost(A, B, N, torch.eye(2, dtype=f64), 0.1 * torch.eye(1, dtype=f64))
    x0 = 0.5 * torch.randn(M, 2, generator=torch.Generator().manual_seed(seed), dtype=f64)
    P, free = Gam[0::2], (x0 @ Phi.T)[:, 0::2]  # the predicted positions: P u + free, (N, N) and (M, N)
    I = torch.eye(N, dtype=f64)
    G = torch.cat([I, -I, P, -P])
    one = torch.ones(M, N, dtype=f64)
    h = torch.cat([one, one, one - free, one + free], 1)
    return H, x0 @ F.T, G, h


def _problem(name, M):
    import qp_families as fam

    if name == "chain_hard":
        H, q, G, h, _, _ = fam.make("chain_hard", M, seed=0)
        return H, q, G, h
    if name == "di_state":
        return _di_state(M)
    raise ValueError(f"unknown family {name!r}; known: chain_hard, di_state")


def _opposite_pair(G):
    """(j, k, ratio) of two rows with G_k = −ratio·G_j."""
    Gn = G / G.norm(dim=1, keepdim=True)
    for j in range(G.shape[0]):
        d = (Gn @ Gn[j] + 1).abs()
        k = int(d.argmin())
        if float(d[k]) < 1e-12:
            return j, k, float(G[k].norm() / G[j].norm())
    raise ValueError("no pair of opposite rows")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--families", nargs="+", default=["chain_hard", "di_state"], choices=["chain_hard", "di_state"])
    ap.add_argument("--batches", type=int, nargs="+", default=[128, 1024])
    ap.add_argument("--bad", type=int, nargs="+", default=[0, 1, 8])
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    import torch

    from e2eqp_cli.qp import SolverOptions, solve_qp

    torch.set_num_threads(1)
    opts = SolverOptions(threads=1)
    lines = ["| family | B | infeasible members | fwd+bwd ms | statuses | to the torch path | path |",
             "|---|---|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    for fam_name in args.families:
        for M in args.batches:
            H, q, G, h = _problem(fam_name, M)
            j, k, ratio = _opposite_pair(G)
            w = torch.randn(q.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
            hs = {}
            for nb in args.bad:
                hb = h.clone()
                for i in range(nb):
                    mi = (7 + 131 * i) % M
                    hb[mi, k] = -hb[mi, j] * ratio - 0.5
                hs[nb] = hb

            def call(hb):
                qq, hx = q.clone().requires_grad_(), hb.clone().requires_grad_()
                t = time.perf_counter()
                z = solve_qp(H, qq, G, hx, options=opts)
                (z * w).sum().backward()
                del z
                return time.perf_counter() - t

            for nb in args.bad:
                call(hs[nb])
            times = {nb: [] for nb in args.bad}
            for _ in range(args.reps):
                for nb in args.bad:
                    times[nb].append(call(hs[nb]))
            for nb in args.bad:
                _, info = solve_qp(H, q, G, hs[nb], return_info=True, options=opts)
                st = {int(s): int((info.status == s).sum()) for s in info.status.unique()}
                fb = 0 if info.fallback is None else int(info.fallback.sum())
                line = (f"| {fam_name} | {M} | {nb} | {statistics.median(times[nb]) * 1e3:.2f} | {st} | {fb} |"
                        f" {info.path} |")
                lines.append(line)
                print(line, flush=True)
    if args.out is not None:
        args.out.write_text("fwd+bwd medians, 1 thread, float64; statuses {code: count} (0 SOLVED, 1 MAX_ITER, 2 "
                            "PRIMAL_INFEASIBLE)\n\n" + "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
