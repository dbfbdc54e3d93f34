"""The dual kernel's infeasibility certificate against independent verdicts (run by hand).

    PYTHONPATH=. python bench/certificate_check.py [--seeds 11 12 21 22 41 42] [--batches 50] [--float32]

Adversarial batches (tests/qp/test_dual_cert.py's generator: shared H, G, E with four extra rows
that are −(a combination of G's rows) + δ·noise, δ = 1e-14 … 1e-2, row scales 1e-2 … 1e2, ~60 % of
the members made infeasible by 1e-10 … 10, so that rows meeting far away, nearly, or not at all are
all present), 16 members a batch. For every member the kernel certifies (PRIMAL_INFEASIBLE, not
handed to the torch path): the torch path's verdict on the same member (SolverOptions(kernel=False):
what the member got before the certificate) and HiGHS's smallest uniform violation t* over |z|∞ ≤
1e6 (t* > 0: no point there). Counts per seed; each certified member the torch path does not call
infeasible is printed with t* (MAX_ITER there with t* > 0 is the torch path not concluding).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "qp"))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[11, 12, 21, 22, 41, 42])
    ap.add_argument("--batches", type=int, default=50, help="batches of 16 members per seed")
    ap.add_argument("--float32", action="store_true", help="the batches rounded to float32 (the LP on the rounded data)")
    args = ap.parse_args()
    import numpy as np
    import torch
    from test_dual_cert import _min_violation, _nearly_dependent_batch

    from e2eqp_cli.qp import PRIMAL_INFEASIBLE, SOLVED, SolverOptions, solve_qp

    dt = torch.float32 if args.float32 else torch.float64
    kern, ref = SolverOptions(threads=1), SolverOptions(threads=1, kernel=False)
    total = dict(members=0, solved=0, handed=0, certified=0, lp_feasible=0, torch_other=0)
    for seed in args.seeds:
        rng = np.random.default_rng(seed)
        c = dict.fromkeys(total, 0)
        for trial in range(args.batches):
            data = _nearly_dependent_batch(rng)
            t = [torch.from_numpy(x).to(dt) for x in data]
            H, q, G, h, E, b = (x.double().numpy() for x in t)  # the data as solved
            p = E.shape[0]
            ins = t[:4] + (t[4:] if p else [None, None])
            _, info = solve_qp(*ins, return_info=True, options=kern)
            _, iref = solve_qp(*ins, return_info=True, options=ref)
            for i in range(q.shape[0]):
                c["members"] += 1
                c["solved"] += int(info.status[i]) == SOLVED
                c["handed"] += bool(info.fallback[i])
                if int(info.status[i]) != PRIMAL_INFEASIBLE or bool(info.fallback[i]):
                    continue
                c["certified"] += 1
                tv = _min_violation(G, h[i], E if p else None, b[i] if p else None, 1e6)
                c["lp_feasible"] += tv <= 0
                if int(iref.status[i]) != PRIMAL_INFEASIBLE:
                    c["torch_other"] += 1
                    print(f"  seed {seed} batch {trial} member {i}: torch path status {int(iref.status[i])},"
                          f" HiGHS t* = {tv:.3g}")
        print(f"seed {seed}: {c}", flush=True)
        for k in total:
            total[k] += c[k]
    print(f"all: {total}  (lp_feasible: certified members with a point within |z| <= 1e6)")


if __name__ == "__main__":
    main()
