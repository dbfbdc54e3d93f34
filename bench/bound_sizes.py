"""The bound-only compiled path beyond the bench families: condensed input-bounded MPCs of other
plants and horizons, and projections of other n, e2eqp against moreau side by side (run by hand,
under bench-lock).

    PYTHONPATH=. python bench/bound_sizes.py [--cases di:5 di:10 di:20 di:40 six:10 p4:20 proj:50]
        [--batches 32 128 1024] [--reps 14] [--threads 1]

A case is plant:N (di: the double integrator, 1 input; p4: two masses and a spring, 4 states,
2 inputs; six: qp_families' six-state plant, 2 inputs; |u| ≤ 1 on every step, x0 = 3·randn) or
proj:n (qp_families' projection onto the nonnegative orthant, the separable clamp path).
fwd+bwd medians (L = Σ wᵢᵀzᵢ, gradients in q and h), e2eqp and moreau interleaved call by
call in one process; e2eqp's z and gradient errors against the exact active-set reference on the
first 4 members, and its z against moreau's on all members.

The order alternates, e2eqp then moreau, moreau then e2eqp (e m | m e | e m | …), so that each
solver's calls come half right after the other solver's call and half right after its own. The
two halves are reported apart. On this box a call of a few hundred µs costs up to 2× more right
after a call of a few ms of another solver (its caches evicted: bench/RESULTS.md, Round 14), and
the fixed order of Rounds 9–15 (e2eqp always after moreau, moreau always after e2eqp) measured
e2eqp only in that state and moreau never: "after the other" is that state for both, "after
itself" is a loop that calls the same solver back to back, as a rollout does.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import qp_peers  # noqa: E402


def _plant(name):
    import qp_families as fam
    import torch

    f64 = torch.float64
    if name == "di":
        return fam.double_integrator()
    if name == "six":
        return fam.six_state()
    if name == "p4":  # two unit masses joined by a spring (k = 2), light damping, a force on each
        dt, k = 0.1, 2.0
        Ac = torch.tensor([[0, 1, 0, 0], [-k, -0.1, k, 0], [0, 0, 0, 1], [k, 0, -k, -0.1]], dtype=f64)
        B = dt * torch.tensor([[0, 0], [1, 0], [0, 0], [0, 1]], dtype=f64)
        return torch.eye(4, dtype=f64) + dt * Ac, B
    raise ValueError(f"unknown plant {name!r}; known: di, p4, six")


def problem(case, M, seed=3):
    """(H, q, G, h, None, None) of one case (module docstring)."""
    import qp_families as fam
    import torch

    f64 = torch.float64
    kind, size = case.split(":")
    if kind == "proj":
        return fam.make("projection", M, seed=seed, proj_n=int(size))
    A, B = _plant(kind)
    nx, nu = B.shape
    N = int(size)
    H, F, _, _ = fam._condensed_cost(A, B, N, torch.eye(nx, dtype=f64), 0.1 * torch.eye(nu, dtype=f64))
    x0 = 3.0 * torch.randn(M, nx, generator=torch.Generator().manual_seed(seed), dtype=f64)
    I = torch.eye(N * nu, dtype=f64)
    return H, x0 @ F.T, torch.cat([I, -I]), torch.ones(M, 2 * N * nu, dtype=f64), None, None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", nargs="+", default=["di:5", "di:10", "di:20", "di:40", "six:10", "p4:20", "proj:50"])
    ap.add_argument("--batches", type=int, nargs="+", default=[32, 128, 1024])
    ap.add_argument("--reps", type=int, default=14, help="timed calls per solver (half in each order)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    qp_peers.set_threads(args.threads)
    import qp_families as fam
    import qp_peer_fns
    import torch

    from e2eqp_cli.qp import SolverOptions, solve_qp

    torch.set_num_threads(args.threads)
    print("| case | n | B | e2eqp fwd+bwd ms | moreau fwd+bwd ms | moreau/e2eqp | each after the other | each after"
          " itself | z err | grad err | z vs moreau | path |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for case in args.cases:
        for M in args.batches:
            data = problem(case, M)
            H, q, G, h, _, _ = data
            w = torch.randn(q.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
            zr, gqr, ghr, _, _ = fam.reference(data, 4, w)
            peers = {"e2eqp": qp_peer_fns.ours(args.threads)(data, M, torch.float64)[0],
                     "moreau": qp_peer_fns.moreau_(data, M, torch.float64)[0]}
            times = {k: {True: [], False: []} for k in peers}  # by whether the call came after the other solver
            zs, errs, last = {}, None, None
            for rep in range(args.reps + 1):
                for lbl in (list(peers) if rep % 2 == 0 else list(peers)[::-1]):
                    el, _, z, (qq, hh, _) = qp_peers._call(peers[lbl], q, h, None, w, backward=True)
                    if rep:
                        times[lbl][last != lbl].append(el)
                    last = lbl
                    if not rep:
                        zs[lbl] = z
                        if lbl == "e2eqp":
                            errs = (qp_peers._rel(z[:4], zr),
                                    max(qp_peers._rel(qq.grad[:4], gqr), qp_peers._rel(hh.grad[:4], ghr)))
            _, info = solve_qp(H, q, G, h, return_info=True, options=SolverOptions(threads=args.threads))
            fb = 0 if info.fallback is None else int(info.fallback.sum())
            med = lambda lbl, *ks: statistics.median([t for k in ks for t in times[lbl][k]])
            te, tm = med("e2eqp", True, False), med("moreau", True, False)
            other, own = med("moreau", True) / med("e2eqp", True), med("moreau", False) / med("e2eqp", False)
            print(f"| {case} | {q.shape[1]} | {M} | {te * 1e3:.3f} | {tm * 1e3:.2f} | {tm / te:.1f} | {other:.1f} | {own:.1f} |"
                  f" {errs[0]:.1e} | "
                  f"{errs[1]:.1e} | {qp_peers._rel(zs['e2eqp'], zs['moreau']):.1e} | {info.path} ({fb} to fallback) |",
                  flush=True)


if __name__ == "__main__":
    main()
