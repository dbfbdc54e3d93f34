"""The compiled dual path beyond the bench families: random dense or sparse QPs of other sizes,
e2eqp against moreau and proxsuite side by side (run by hand, under bench-lock).

    PYTHONPATH=. python bench/dual_sizes.py [--sizes 20,40,4 60,150,10 40,80,0] [--density 1.0]
        [--batches 256 4096] [--reps 3] [--threads 1] [--peers moreau proxsuite] [--seed 0]

Each problem is qp_families' random family with the given n, m, p (H, G, E shared; q, h, b per
member; feasible by construction) and, with --density < 1, G with that fraction of nonzeros.
fwd+bwd medians (L = Σ wᵢᵀzᵢ, gradients in q, h, b), interleaved, one process; e2eqp's z and
gradient errors against the exact reference on the first 4 members. The peers are those of
bench/qp_peer_fns.py (same settings as bench/qp.py --peers).

Each repetition calls every solver twice in a row, the blocks in alternating order (e e m m p p |
p p m m e e | …), and a ratio is given three ways: pooled (all calls), each solver right after
another solver's call, and each right after its own (as a rollout calls its solver). Until round
13 the order was fixed (e m p every repetition), so e2eqp's calls always came right after
proxsuite's (tens of ms, caches evicted) and moreau's right after e2eqp's (a light call):
bench/RESULTS.md, Round 18.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import qp_peers  # noqa: E402


def problem(M, n, m, p, density, seed=0):
    import torch

    f64 = torch.float64
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(n, n, generator=g, dtype=f64)
    H = X @ X.T / n + 0.1 * torch.eye(n, dtype=f64)
    G = torch.randn(m, n, generator=g, dtype=f64)
    if density < 1:
        G = G * (torch.rand(m, n, generator=g) < density)
        G[G.abs().sum(1) == 0, 0] = 1.0
    E = torch.randn(p, n, generator=g, dtype=f64)
    z0 = torch.randn(M, n, generator=g, dtype=f64)
    h = z0 @ G.T + torch.rand(M, m, generator=g, dtype=f64) * (torch.rand(M, m, generator=g) > 0.3)
    q = 3 * torch.randn(M, n, generator=g, dtype=f64)
    return H, q, G, h, (E if p else None), (z0 @ E.T if p else None)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", nargs="+", default=["20,40,4", "60,150,10", "40,80,0"])
    ap.add_argument("--density", type=float, default=1.0)
    ap.add_argument("--batches", type=int, nargs="+", default=[256, 4096])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--peers", nargs="*", default=["moreau", "proxsuite"])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    qp_peers.set_threads(args.threads)
    import qp_families as fam
    import torch
    from qp_peer_fns import PEERS

    import e2eqp_cli
    from e2eqp_cli.qp import solve_qp

    torch.set_num_threads(args.threads)
    pkg = Path(e2eqp_cli.__file__).resolve().parent  # which checkout, without the machine's own paths
    root = Path(__file__).resolve().parent.parent
    print(f"e2eqp from {pkg.relative_to(root) if pkg.is_relative_to(root) else pkg.name + ' (another checkout)'}")
    cols = "".join(f" {x} fwd+bwd ms | {x}/e2eqp | each after another | each after itself |" for x in args.peers)
    print(f"| n, m, p | density | B | e2eqp fwd+bwd ms |{cols} e2eqp z err | e2eqp grad err | path |")
    print("|---|---|---|---|" + "---|---|---|---|" * len(args.peers) + "---|---|---|")
    for size in args.sizes:
        n, m, p = (int(x) for x in size.split(","))
        for M in args.batches:
            data = problem(M, n, m, p, args.density, args.seed)
            H, q, G, h, E, b = data
            w = torch.randn(M, n, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
            sm = []  # per checked member: whether its gradient exists (no degenerate or weakly active row)
            try:
                zr, gqr, ghr, gbr, _ = fam.reference(data, 4, w, smooth_out=sm)
            except np.linalg.LinAlgError:  # a degenerate member (more active rows than n − p)
                zr = None
            peers = {lbl: PEERS[lbl](data, M, torch.float64)[0] for lbl in ["e2eqp"] + args.peers}
            times = {k: {True: [], False: []} for k in peers}  # by whether the call came after another solver
            errs, last = (float("nan"), float("nan"), 0), None
            for rep in range(args.reps + 1):
                # each solver twice in a row, the blocks in alternating order (e e m m p p | p p m m e e
                # | …): every solver measured right after another solver and right after itself
                for lbl in (list(peers) if rep % 2 == 0 else list(peers)[::-1]):
                    for twice in range(2):
                        el, _, z, (qq, hh, bb) = qp_peers._call(peers[lbl], q, h, b, w, backward=True)
                        if rep:
                            times[lbl][last != lbl].append(el)
                        last = lbl
                        if not rep and not twice and lbl == "e2eqp" and zr is not None:
                            # gradients compared where they exist (as bench/qp.py): a degenerate member's
                            # gradient in h is not unique (e.g. (8, 16, 0), B = 1024: 11 active rows of 8
                            # variables, 3 of them at λ = 0, 0.8 apart from the reference's choice)
                            keep = torch.tensor(sm, dtype=torch.bool)
                            g = [qq.grad[:4], hh.grad[:4]] + ([bb.grad[:4]] if bb is not None else [])
                            gr = [gqr, ghr] + ([gbr] if bb is not None else [])
                            ge = max(qp_peers._rel(a[keep], c[keep]) for a, c in zip(g, gr)) if keep.any() else float("nan")
                            errs = (qp_peers._rel(z[:4], zr), ge, int((~keep).sum()))
            _, info = solve_qp(H, q, G, h, E, b, return_info=True)
            fb = 0 if info.fallback is None else int(info.fallback.sum())
            med = lambda lbl, *ks: statistics.median([t for k in ks for t in times[lbl][k]])
            te = med("e2eqp", True, False)
            cells = "".join(f" {med(x, True, False) * 1e3:.2f} | {med(x, True, False) / te:.2f} |"
                            f" {med(x, True) / med('e2eqp', True):.2f} | {med(x, False) / med('e2eqp', False):.2f} |"
                            for x in args.peers)
            print(f"| {n}, {m}, {p} | {args.density} | {M} | {te * 1e3:.2f} |{cells} "
                  f"{errs[0]:.1e} | {errs[1]:.1e}{f' ({errs[2]} of 4 without one)' if errs[2] else ''} | "
                  f"{info.path} ({fb} to fallback) |", flush=True)


if __name__ == "__main__":
    main()
