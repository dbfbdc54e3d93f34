"""What one small call costs warm and after something else ran (run by hand, nothing else running).

    PYTHONPATH=. python bench/cold_calls.py [--cases di:5 proj:5 dual:10,20,2] [--batch 128] [--reps 60]

For each case, e2eqp's fwd+bwd (L = Σ wᵢᵀzᵢ, gradients in q and h; `bench/bound_sizes.py`'s
problems, or `bench/dual_sizes.py`'s random dense QP for dual:n,m,p) timed right after each of:
nothing (back-to-back calls: warm caches), one moreau call on the same problem (what the
interleaved benchmark does), a pass over 32 MB (the caches evicted), a 5 ms sleep (the core idle);
and the harness alone (clone, a product, sum, backward: no solver) after a moreau call. Medians.
The interleaved tables of bench/RESULTS.md time every call in the second situation; at batch 128
and n ≤ 10 that is where our small-size ratios are lost (Round 11).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import qp_peers  # noqa: E402


def _problem(case, M):
    import bound_sizes
    import dual_sizes

    if case.startswith("dual:"):
        n, m, p = map(int, case[5:].split(","))
        return dual_sizes.problem(M, n, m, p, 1.0, seed=3)
    return bound_sizes.problem(case, M)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", nargs="+", default=["di:5", "proj:5", "dual:10,20,2"])
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--reps", type=int, default=60)
    args = ap.parse_args()
    qp_peers.set_threads(1)
    import qp_peer_fns
    import torch

    from e2eqp_cli.qp import SolverOptions, solve_qp

    torch.set_num_threads(1)
    opts = SolverOptions(threads=1)
    big = torch.randn(4_000_000, dtype=torch.float64)
    print(f"fwd+bwd µs, median of {args.reps} calls, B = {args.batch}, 1 thread, float64")
    print("| case | e2eqp warm | after moreau | after 32 MB pass | after 5 ms sleep | harness alone after moreau "
          "| moreau warm |")
    print("|---|---|---|---|---|---|---|")
    for case in args.cases:
        data = _problem(case, args.batch)
        H, q, G, h, E, b = data
        w = torch.randn(q.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        mo = qp_peer_fns.moreau_(data, args.batch, torch.float64)[0]

        def leaves():
            return (q.clone().requires_grad_(), h.clone().requires_grad_(),
                    None if b is None else b.clone().requires_grad_())

        def ours():
            qq, hh, bb = leaves()
            (solve_qp(H, qq, G, hh, E, bb, options=opts) * w).sum().backward()

        def moreau():
            qq, hh, bb = leaves()
            (mo(qq, hh, bb) * w).sum().backward()

        def harness():
            qq, hh, _ = leaves()
            ((qq + hh[:, : q.shape[1]]) * w).sum().backward()

        before = {"warm": lambda: None, "moreau": moreau, "pass": lambda: big.mul_(1.0), "sleep": lambda: time.sleep(0.005)}
        res = {}
        for key, (pre, timed) in {**{k: (f, ours) for k, f in before.items()}, "harness": (moreau, harness),
                                  "moreau warm": (lambda: None, moreau)}.items():
            ts = []
            for i in range(args.reps + 5):
                pre()
                t = time.perf_counter()
                timed()
                if i >= 5:
                    ts.append(time.perf_counter() - t)
            res[key] = 1e6 * statistics.median(ts)
        print(f"| {case} | {res['warm']:.0f} | {res['moreau']:.0f} | {res['pass']:.0f} | {res['sleep']:.0f} | "
              f"{res['harness']:.0f} | {res['moreau warm']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
