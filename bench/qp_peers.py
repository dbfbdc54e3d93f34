"""e2eqp against its peers, side by side in one process, interleaved (bench/qp.py --peers).

    PYTHONPATH=. python bench/qp.py --peers [--batches 128 1024]
        [--families projection di_mpc ...] [--solvers e2eqp moreau qpax proxsuite qpth]
        [--reps 5] [--threads 1] [--dtype float64]

Every repetition runs every solver once forward and once forward+backward (L = Σ wᵢᵀzᵢ,
gradients with respect to q, h and b, the per-member data), in turn, so machine drift hits all
of them alike; the table gives medians. z error: max over the first K members of
‖z − z_ref‖∞ / (1 + ‖z_ref‖∞); gradient error: the same for (∂L/∂q, ∂L/∂h, ∂L/∂b) against the
exact implicit gradient on the reference active set (`qp_families.reference`). Peers:

- moreau (moreau.torch.Solver, CPU, its default solver choice for these sizes: the dual
  active-set method; enable_grad; dense P and A patterns, A = [E; G]);
- qpax (jax.jit(jax.vmap(qpax.solve_qp_primal)), float64 via jax_enable_x64, solver_tol 1e-8,
  its default target_kappa 1e-3 for the relaxed backward; compile time reported apart, not in
  the medians);
- proxsuite (proxsuite.torch.qplayer.QPFunction, eps 1e-9, serial);
- qpth (PDIPM_BATCHED, eps 1e-12, B ≤ 128 only: it is slow).

One thread everywhere: torch.set_num_threads, OMP/MKL/RAYON_NUM_THREADS and XLA's CPU flags
are set before any peer is imported (--threads changes them all).
"""

from __future__ import annotations

import os
import statistics
import time


def set_threads(n: int):
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = str(n)
    os.environ["RAYON_NUM_THREADS"] = str(n)
    os.environ["NUMBA_NUM_THREADS"] = os.environ.get("NUMBA_NUM_THREADS", str(max(n, 2)))
    os.environ["XLA_FLAGS"] = (f"--xla_cpu_multi_thread_eigen={'true' if n > 1 else 'false'} "
                               f"intra_op_parallelism_threads={n}")


def _peer_ours(data, M, dtype):

    from e2eqp_cli.qp import solve_qp

    H, _, G, _, E, _ = data
    Hd, Gd, Ed = (None if x is None else x.to(dtype) for x in (H, G, E))

    def f(q, h, b):
        return solve_qp(Hd, q, Gd, h, Ed, b)

    return f, None


def _peer_moreau(data, M, dtype):
    import moreau
    import torch
    from moreau.torch import Solver

    H, _, G, _, E, _ = data
    n = H.shape[0]
    A = G if E is None else torch.cat([E, G])
    m, p = A.shape[0], 0 if E is None else E.shape[0]
    ro = lambda r, c: torch.arange(0, r * c + 1, c)
    ci = lambda r, c: torch.arange(c).repeat(r)
    s = Solver(n, m, ro(n, n), ci(n, n), ro(m, n), ci(m, n),
               moreau.Cones(num_zero_cones=p, num_nonneg_cones=G.shape[0]),
               settings=moreau.Settings(device="cpu", batch_size=M, enable_grad=True))
    Pv, Av = H.reshape(-1).contiguous(), A.reshape(-1).contiguous()

    def f(q, h, b):
        rhs = h if b is None else torch.cat([b, h], 1)
        return s.solve(Pv, Av, q, rhs).x

    return f, str(s._settings.solver)


def _peer_qpax(data, M, dtype):
    import jax
    import jax.numpy as jnp
    import qpax
    import torch

    jax.config.update("jax_enable_x64", True)
    H, _, G, _, E, _ = data
    jd = jnp.float64 if dtype == torch.float64 else jnp.float32
    Hj, Gj = jnp.asarray(H.numpy(), dtype=jd), jnp.asarray(G.numpy(), dtype=jd)
    n = H.shape[0]
    Ej = jnp.zeros((0, n), dtype=jd) if E is None else jnp.asarray(E.numpy(), dtype=jd)
    tol = 1e-8 if dtype == torch.float64 else 1e-5

    def one(q, h, b):
        return qpax.solve_qp_primal(Hj, q, Ej, b, Gj, h, solver_tol=tol)

    batched = jax.vmap(one)
    fwd = jax.jit(batched)
    vg = jax.jit(jax.value_and_grad(lambda q, h, b, w: jnp.sum(batched(q, h, b) * w), argnums=(0, 1, 2)))

    class QpaxFn(torch.autograd.Function):
        @staticmethod
        def forward(ctx, q, h, b):
            ctx.args = [jnp.asarray(x.detach().numpy(), dtype=jd) for x in (q, h, b)]
            return torch.as_tensor(jax.device_get(fwd(*ctx.args))).to(q.dtype)

        @staticmethod
        def backward(ctx, gz):
            _, gr = vg(*ctx.args, jnp.asarray(gz.numpy(), dtype=jd))
            out = [torch.as_tensor(jax.device_get(g)).to(gz.dtype) for g in gr]
            return out[0], out[1], out[2]

    def f(q, h, b):
        bb = torch.zeros(q.shape[0], 0, dtype=q.dtype) if b is None else b
        return QpaxFn.apply(q, h, bb)

    # compile both programs once here (reported apart)
    t = time.perf_counter()
    zq = torch.zeros(M, n, dtype=dtype)
    zh = torch.ones(M, G.shape[0], dtype=dtype)
    zb = torch.zeros(M, Ej.shape[0], dtype=dtype)
    a = [jnp.asarray(x.numpy(), dtype=jd) for x in (zq, zh, zb)]
    jax.block_until_ready(fwd(*a))
    jax.block_until_ready(vg(*a, jnp.ones((M, n), dtype=jd)))
    return f, f"compile {time.perf_counter() - t:.1f} s"


def _peer_proxsuite(data, M, dtype):
    import torch
    from proxsuite.torch.qplayer import QPFunction

    H, _, G, _, E, _ = data
    layer = QPFunction(eps=1e-9, maxIter=1000)
    empty = torch.empty(0, dtype=dtype)
    Hd, Gd = H.to(dtype), G.to(dtype)
    Ed = None if E is None else E.to(dtype)

    def f(q, h, b):
        return layer(Hd, q, empty if Ed is None else Ed, empty if b is None else b, Gd,
                     torch.full_like(h, -1e20), h)[0]

    return f, None


def _peer_qpth(data, M, dtype):
    import torch
    from qpth.qp import QPFunction, QPSolvers

    H, _, G, _, E, _ = data
    layer = QPFunction(verbose=-1, eps=1e-12, maxIter=50, solver=QPSolvers.PDIPM_BATCHED)
    empty = torch.empty(0, dtype=dtype)
    Hd, Gd = H.to(dtype), G.to(dtype)
    Ed = None if E is None else E.to(dtype)

    def f(q, h, b):
        return layer(Hd, q, Gd, h, empty if Ed is None else Ed, empty if b is None else b)

    return f, None


PEERS = {"e2eqp": _peer_ours, "moreau": _peer_moreau, "qpax": _peer_qpax,
         "proxsuite": _peer_proxsuite, "qpth": _peer_qpth}


def _rel(a, b):

    a, b = a.double(), b.double()
    return float(((a - b).abs().amax(-1) / (1 + b.abs().amax(-1))).max())


def run(args):
    set_threads(args.threads)
    import qp_families as fam
    import torch

    torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    K = args.check
    print(f"torch {torch.__version__}, {args.dtype}, {args.threads} thread(s), medians of {args.reps} "
          f"interleaved repetitions; errors over the first {K} members", flush=True)
    summary = []
    for M in args.batches:
        for name in args.families:
            data = fam.make(name, M, seed=args.seed)
            H, q, G, h, E, b = data
            w = torch.randn(M, q.shape[1], dtype=torch.float64, generator=torch.Generator().manual_seed(1))
            zr, gqr, ghr, gbr, frac = fam.reference(data, K, w)
            peers = {}
            for lbl in args.solvers:
                if lbl == "qpth" and M > 128:
                    continue
                try:
                    peers[lbl] = PEERS[lbl](data, M, dtype)
                except Exception as e:
                    print(f"  {lbl}: not built ({type(e).__name__}: {str(e)[:120]})")
            qd, hd = q.to(dtype), h.to(dtype)
            bd = None if b is None else b.to(dtype)
            wd = w.to(dtype)
            times = {lbl: ([], []) for lbl in peers}
            errs = {}
            for lbl, (f, _) in list(peers.items()):  # warm-up (a first call builds caches)
                try:
                    f(qd[:M], hd, bd)
                except Exception as e:
                    print(f"  {lbl}: failed ({type(e).__name__}: {str(e)[:160]})")
                    peers.pop(lbl)
            for rep in range(args.reps):
                for lbl, (f, _) in peers.items():
                    with torch.no_grad():
                        t = time.perf_counter()
                        z = f(qd, hd, bd)
                        times[lbl][0].append(time.perf_counter() - t)
                    qq, hh = qd.clone().requires_grad_(), hd.clone().requires_grad_()
                    bb = None if bd is None else bd.clone().requires_grad_()
                    t = time.perf_counter()
                    z2 = f(qq, hh, bb)
                    (z2 * wd).sum().backward()
                    times[lbl][1].append(time.perf_counter() - t)
                    if rep == 0:
                        g = [qq.grad[:K], hh.grad[:K]] + ([bb.grad[:K]] if bb is not None else [])
                        gr = [gqr, ghr] + ([gbr] if bb is not None else [])
                        ze = _rel(z[:K], zr)
                        ge = max(_rel(a, c) for a, c in zip(g, gr))
                        errs[lbl] = (ze, ge)
            med = {lbl: (statistics.median(a), statistics.median(b_)) for lbl, (a, b_) in times.items()}
            print(f"\n### {name}, B = {M}: n = {q.shape[1]}, m = {G.shape[0]}, p = {0 if E is None else E.shape[0]}, "
                  f"mean fraction of inequalities active {frac:.2f}")
            print("| solver | fwd ms | fwd+bwd ms | peer/e2eqp (fwd+bwd) | z err | grad err | note |")
            print("|---|---|---|---|---|---|---|")
            ours = med.get("e2eqp")
            for lbl in peers:
                tf, tb = med[lbl]
                ratio = f"{tb / ours[1]:.2f}" if ours else "n/a"
                ze, ge = errs[lbl]
                print(f"| {lbl} | {tf * 1e3:.2f} | {tb * 1e3:.2f} | {ratio} | {ze:.1e} | {ge:.1e} | {peers[lbl][1] or ''} |")
                summary.append((name, M, lbl, tf, tb, ze, ge))
            sys_flush()
    return summary


def sys_flush():
    import sys

    sys.stdout.flush()
