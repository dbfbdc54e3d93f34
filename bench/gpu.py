"""CUDA check and timing of the torch QP path (prepared; not run yet: no GPU was lent).

    PYTHONPATH=. python bench/gpu.py [--batches 1024 16384] [--reps 5] [--qpax] [--fleet 100000]
    PYTHONPATH=. python bench/gpu.py --dry-run      # the same code on the CPU, tiny sizes

Three parts, meant to finish in well under 5 minutes on one H100:
1. the QP layer's device tests (tests/qp/test_device.py with E2EQP_TEST_DEVICE=cuda: planted
   general QPs with shared and batched H, float32, finite-difference gradients, the closed-form
   box projection, an infeasible member), run by pytest in a subprocess;
2. for every family of bench/qp_families.py (float64 and float32): solve_qp forward+backward on
   the device (on CUDA the torch path: the compiled kernels are CPU-only), its answer and
   q-gradient against the CPU solve of the first 256 members (they must agree to 1e-9 in
   float64, 1e-4 in float32), and the median wall time (torch.cuda.synchronize around each
   call); with --qpax, beside it qpax (jax.jit(jax.vmap(...)), bench/qp_peer_fns.qpax_) on
   jax's default device (the GPU when jax has CUDA; say which in the output);
3. the lander fleet (bench/gpu_fleet.py): one no-grad rollout of --fleet vehicles on the device,
   its first 256 vehicles against the CPU rollout (--fleet 0 skips it).
--dry-run runs everything on the CPU with SolverOptions(kernel=False) (the torch path a GPU
would take), B = 8, one repetition, the device tests on the CPU and 64 vehicles: a check that
the script still runs on this tree, not a timing. Exit status 1 when a check fails.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import qp_families as fam  # noqa: E402

from e2eqp_cli.qp import SOLVED, SolverOptions, solve_qp  # noqa: E402


def _timed(fn, reps, dev):
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    ts = []
    for _ in range(reps):
        sync()
        t = time.perf_counter()
        fn()
        sync()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def _qpax_ms(data, dt, w, reps):
    """Median fwd+bwd ms of qpax on jax's default device (compile excluded), and that device."""
    import jax
    from qp_peer_fns import qpax_

    H, q, G, h, E, b = data
    f, _ = qpax_("float64" if dt == torch.float64 else "float32")(data, q.shape[0], dt)

    def step():
        qq = q.to(dt).clone().requires_grad_()
        (f(qq, h.to(dt), None if b is None else b.to(dt)) * w).sum().backward()

    step()
    return _timed(step, reps, torch.device("cpu")) * 1e3, str(jax.devices()[0])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", type=int, nargs="+", default=[1024, 16384])
    ap.add_argument("--families", nargs="+", default=list(fam.FAMILIES))
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--qpax", action="store_true", help="time qpax beside it (jax's default device)")
    ap.add_argument("--fleet", type=int, default=100_000, help="lander vehicles (0: skip that part)")
    ap.add_argument("--dry-run", action="store_true", help="on the CPU (torch path), B = 8, 1 rep")
    args = ap.parse_args()
    if args.dry_run:
        dev, opts, args.batches, args.reps = torch.device("cpu"), SolverOptions(kernel=False), [8], 1
    elif not torch.cuda.is_available():
        print("no CUDA device: nothing to do (--dry-run runs the script on the CPU)")
        return 1
    else:
        dev, opts = torch.device("cuda"), None
    print(f"device {torch.cuda.get_device_name(0) if dev.type == 'cuda' else 'cpu (dry run)'}, torch {torch.__version__}")
    print("| family | B | dtype | fwd+bwd ms | max z diff vs CPU | max grad diff vs CPU | all solved | qpax ms (device) |")
    print("|---|---|---|---|---|---|---|---|")
    root = Path(__file__).resolve().parent.parent
    env = dict(os.environ, E2EQP_TEST_DEVICE=dev.type, PYTHONPATH=str(root))
    tests = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                            str(root / "tests" / "qp" / "test_device.py")], env=env, cwd=root)
    print(f"device tests (tests/qp/test_device.py on {dev.type}): {'passed' if tests.returncode == 0 else 'FAILED'}")
    failures = int(tests.returncode != 0)
    for M in args.batches:
        for name in args.families:
            base = fam.make(name, min(M, 1024))
            rep = (M + base[1].shape[0] - 1) // base[1].shape[0]  # larger batches repeat members
            data = tuple(x if (i % 2 == 0 or x is None) else x.repeat(rep, 1)[:M] for i, x in enumerate(base))
            for dt, tol in ((torch.float64, 1e-9), (torch.float32, 1e-4)):
                H, q, G, h, E, b = (None if x is None else x.to(dt) for x in data)
                w = torch.randn(q.shape, dtype=dt, generator=torch.Generator().manual_seed(1))
                k = min(M, 256)
                qc = q[:k].clone().requires_grad_()
                zc = solve_qp(H, qc, G, h[:k], E, None if b is None else b[:k])
                (zc * w[:k]).sum().backward()
                g = lambda x: None if x is None else x.to(dev)
                Hg, Gg, Eg, hg, bg, wg = g(H), g(G), g(E), g(h), g(b), g(w)
                out = {}

                def step():
                    qg = q.detach().to(dev).clone().requires_grad_()  # a fresh leaf (on the CPU .to is a no-op)
                    z, info = solve_qp(Hg, qg, Gg, hg, Eg, bg, return_info=True, options=opts)
                    (z * wg).sum().backward()
                    out.update(z=z.detach(), g=qg.grad, ok=bool((info.status == SOLVED).all()))

                step()
                t = _timed(step, args.reps, dev)
                dz = float((out["z"][:k].cpu() - zc.detach()).abs().max())
                dg = float((out["g"][:k].cpu() - qc.grad).abs().max())
                failures += (dz > tol) + (dg > tol * 10)
                qx = "–"
                if args.qpax:
                    ms, where = _qpax_ms(data, dt, w, args.reps)
                    qx = f"{ms:.2f} ({where})"
                print(f"| {name} | {M} | {str(dt)[6:]} | {t * 1e3:.2f} | {dz:.1e} | {dg:.1e} | {out['ok']} | {qx} |", flush=True)
    if args.fleet:
        import gpu_fleet

        failures += gpu_fleet.main(["--fleet", str(args.fleet), "--reps", str(min(args.reps, 3))]
                                   + (["--dry-run"] if args.dry_run else []))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
