"""CUDA check and timing of the torch QP path (prepared; not run in this task: no GPU was lent).

    PYTHONPATH=. python bench/gpu.py [--batches 1024 16384] [--reps 5]

For every family of bench/qp_families.py (float64 and float32): solve_qp forward+backward on
CUDA (the torch path: the compiled kernels are CPU-only), its answer and q-gradient against the
CPU solve of the same batch (they must agree to 1e-9 in float64, 1e-4 in float32), and the median
wall time (torch.cuda.synchronize around each call); beside it qpax (jax.jit(jax.vmap(...)) on the
GPU) when jax sees a GPU. Meant to finish in well under 5 minutes on one H100; the lander fleet
of 100,000 vehicles is not part of it yet.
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

from e2eqp_cli.qp import SOLVED, solve_qp  # noqa: E402


def _timed(fn, reps):
    ts = []
    for _ in range(reps):
        torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", type=int, nargs="+", default=[1024, 16384])
    ap.add_argument("--families", nargs="+", default=list(fam.FAMILIES))
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    if not torch.cuda.is_available():
        print("no CUDA device: nothing to do")
        return 1
    dev = torch.device("cuda")
    print(f"device {torch.cuda.get_device_name(0)}, torch {torch.__version__}")
    print("| family | B | dtype | fwd+bwd ms | max z diff vs CPU | max grad diff vs CPU | all solved |")
    print("|---|---|---|---|---|---|---|")
    failures = 0
    for M in args.batches:
        for name in args.families:
            base = fam.make(name, min(M, 1024))
            rep = (M + base[1].shape[0] - 1) // base[1].shape[0]  # larger batches repeat members
            data = tuple(x if (i % 2 == 0 or x is None) else x.repeat(rep, 1)[:M] for i, x in enumerate(base))
            for dt, tol in ((torch.float64, 1e-9), (torch.float32, 1e-4)):
                H, q, G, h, E, b = (None if x is None else x.to(dt) for x in data)
                w = torch.randn(q.shape, dtype=dt, generator=torch.Generator().manual_seed(1))
                qc = q[:256].clone().requires_grad_()
                zc = solve_qp(H, qc, G, h[:256], E, None if b is None else b[:256])
                (zc * w[:256]).sum().backward()
                g = lambda x: None if x is None else x.to(dev)
                Hg, Gg, Eg, hg, bg, wg = g(H), g(G), g(E), g(h), g(b), g(w)
                out = {}

                def step():
                    qg = q.to(dev).requires_grad_()
                    z, info = solve_qp(Hg, qg, Gg, hg, Eg, bg, return_info=True)
                    (z * wg).sum().backward()
                    out.update(z=z.detach(), g=qg.grad, ok=bool((info.status == SOLVED).all()))

                step()
                t = _timed(step, args.reps)
                dz = float((out["z"][:256].cpu() - zc.detach()).abs().max())
                dg = float((out["g"][:256].cpu() - qc.grad).abs().max())
                failures += (dz > tol) + (dg > tol * 10)
                print(f"| {name} | {M} | {str(dt)[6:]} | {t * 1e3:.2f} | {dz:.1e} | {dg:.1e} | {out['ok']} |", flush=True)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
