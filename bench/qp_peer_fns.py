"""The solvers of the side-by-side QP benchmark (bench/qp_peers.py), one constructor each.

A constructor takes (data, M, dtype) — data = (H, q, G, h, E, b) of a family with a shared H, G,
E — and returns (f, note): f(q, h, b) -> z is differentiable with respect to the per-member data
q, h, b (b None without equalities); note is printed beside the row (the peer's own solver
choice, qpax's compile time, ...). Every peer is built with the data it needs only, and gets
only q, h, b per call. Rows:

- e2eqp: solve_qp, SolverOptions(threads=1); e2eqp-2t: the same with threads=2 (the compiled
  kernels split the batch) — the row to compare with proxsuite-omp2;
- moreau: moreau.torch.Solver on CPU, its default solver choice for these sizes, enable_grad,
  dense P and A patterns, A = [E; G] (zero cone for E, nonnegative cone for G);
- qpax / qpax-f32: jax.jit(jax.vmap(qpax.solve_qp_primal)) in float64 (solver_tol 1e-8) and
  float32 (solver_tol 1e-5), its default relaxed backward (target_kappa 1e-3); the inputs of
  qpax-f32 are cast to float32 and its answers back, so its errors are float32's; both
  programs (forward, value-and-grad) are compiled ahead of time for the batch's shapes at
  construction (jit(...).lower(shapes).compile(), no solve), reported apart as a note;
- proxsuite: proxsuite.torch.qplayer.QPFunction(eps=1e-9, maxIter=1000), serial;
- proxsuite-omp2: the same proxsuite dense solver, same settings (eps 1e-9, default_rho 5e-5,
  max_iter 1000, max_iter_in 100, backward eps 1e-4, ρ, μ 1e-6), through
  proxsuite.proxqp.dense.BatchQP + solve_in_parallel / solve_backward_in_parallel with
  num_threads = 2. (QPFunction(omp_parallel=True) would use os.cpu_count() // 2 = 1 thread on
  this 2-core machine, and it sets a module-level flag that turns every other QPFunction of the
  process parallel too; so this row drives the batch API itself). solve_in_parallel leaves the
  process's OpenMP thread count at 2 (torch.get_num_threads() reads 2 afterwards, so every
  later 1-thread row would run torch/LAPACK on 2 threads): the row restores torch's count after
  each call;
- qpth: PDIPM_BATCHED, eps 1e-12, maxIter 50;
- cvxpylayers / cvxpylayers-moreau: cvxpylayers.torch.CvxpyLayer on min ½‖Lᵀz‖² + qᵀz,
  G z ≤ h, E z = b with q, h, b as parameters (H = LLᵀ fixed: DPP), the default backend
  (diffcp, with n_jobs_forward = 1: its default -1 runs a thread pool over all cores; cvxpylayers
  does not pass n_jobs_backward on, so its backward keeps diffcp's pool: see the cpu/wall column) and solver="MOREAU" (the Moreau backend that `cvxpylayers[moreau]` installs).
"""

from __future__ import annotations

import time


def _f64(x):
    return None if x is None else x.double()


def ours(threads):
    def build(data, M, dtype):
        from e2eqp_cli.qp import SolverOptions, solve_qp

        H, _, G, _, E, _ = data
        Hd, Gd, Ed = (None if x is None else x.to(dtype) for x in (H, G, E))
        opts = SolverOptions(threads=threads)

        def f(q, h, b):
            return solve_qp(Hd, q, Gd, h, Ed, b, options=opts)

        return f, None if threads == 1 else f"SolverOptions(threads={threads})"

    return build


def moreau_(data, M, dtype):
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
        return s.solve(Pv, Av, _f64(q), _f64(rhs)).x.to(q.dtype)

    return f, str(s._settings.solver)


def qpax_(precision):
    def build(data, M, dtype):
        import jax
        import jax.numpy as jnp
        import qpax
        import torch

        jax.config.update("jax_enable_x64", True)
        H, _, G, _, E, _ = data
        jd = jnp.float64 if precision == "float64" else jnp.float32
        Hj, Gj = jnp.asarray(H.numpy(), dtype=jd), jnp.asarray(G.numpy(), dtype=jd)
        n = H.shape[0]
        Ej = jnp.zeros((0, n), dtype=jd) if E is None else jnp.asarray(E.numpy(), dtype=jd)
        tol = 1e-8 if precision == "float64" else 1e-5

        def one(q, h, b):
            return qpax.solve_qp_primal(Hj, q, Ej, b, Gj, h, solver_tol=tol)

        batched = jax.vmap(one)
        vg_ = jax.value_and_grad(lambda q, h, b, w: jnp.sum(batched(q, h, b) * w), argnums=(0, 1, 2))
        to_j = lambda x: jnp.asarray(x.detach().double().numpy(), dtype=jd)
        # compile both programs ahead of time for the batch's shapes (reported apart); lowering
        # on shapes alone, without a solve: a warm-up solve on made-up data can stall qpax
        t = time.perf_counter()
        sd = lambda k: jax.ShapeDtypeStruct((M, k), jd)
        fwd = jax.jit(batched).lower(sd(n), sd(G.shape[0]), sd(Ej.shape[0])).compile()
        vg = jax.jit(vg_).lower(sd(n), sd(G.shape[0]), sd(Ej.shape[0]), sd(n)).compile()
        t_compile = time.perf_counter() - t

        class QpaxFn(torch.autograd.Function):
            @staticmethod
            def forward(ctx, q, h, b):
                ctx.args = [to_j(x) for x in (q, h, b)]
                return torch.as_tensor(jax.device_get(fwd(*ctx.args))).to(q.dtype)

            @staticmethod
            def backward(ctx, gz):
                _, gr = vg(*ctx.args, to_j(gz))
                out = [torch.as_tensor(jax.device_get(g)).to(gz.dtype) for g in gr]
                return out[0], out[1], out[2]

        def f(q, h, b):
            bb = torch.zeros(q.shape[0], 0, dtype=q.dtype) if b is None else b
            return QpaxFn.apply(q, h, bb)

        return f, f"{precision}, compile {t_compile:.1f} s"

    return build


def proxsuite_(data, M, dtype):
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

    return f, "serial"


def proxsuite_omp(threads):
    def build(data, M, dtype):
        import numpy as np
        import proxsuite
        import torch

        dense = proxsuite.proxqp.dense
        H, _, G, _, E, _ = (None if x is None else x.double() for x in data)
        Hn, Gn = H.numpy(), G.numpy()
        En = None if E is None else E.numpy()
        n, m, p = Hn.shape[0], Gn.shape[0], 0 if En is None else En.shape[0]
        lo = np.full(m, -1e20)

        class OmpFn(torch.autograd.Function):
            @staticmethod
            def forward(ctx, q, h, b):
                qs, hs = q.detach().double().numpy(), h.detach().double().numpy()
                bs = None if b is None else b.detach().double().numpy()
                batch = dense.BatchQP()
                for i in range(qs.shape[0]):
                    qp = batch.init_qp_in_place(n, p, m)
                    st = qp.settings
                    st.primal_infeasibility_solving = False
                    st.max_iter, st.max_iter_in, st.eps_abs = 1000, 100, 1e-9
                    st.default_rho = st.refactor_rho_threshold = 5e-5
                    qp.init(H=Hn, g=qs[i], A=En, b=None if bs is None else bs[i], C=Gn, l=lo, u=hs[i], rho=5e-5)
                keep = torch.get_num_threads()
                dense.solve_in_parallel(num_threads=threads, qps=batch)
                torch.set_num_threads(keep)  # it leaves the OpenMP runtime (torch's too) at `threads`
                ctx.batch, ctx.has_b = batch, b is not None
                return torch.as_tensor(np.stack([batch.get(i).results.x for i in range(qs.shape[0])])).to(q.dtype)

            @staticmethod
            def backward(ctx, gz):
                batch, k = ctx.batch, gz.shape[0]
                lds = dense.VectorLossDerivatives()
                g = gz.detach().double().numpy()
                for i in range(k):
                    lds.append(np.concatenate([g[i], np.zeros(p + m)]))
                keep = torch.get_num_threads()
                dense.solve_backward_in_parallel(num_threads=threads, qps=batch, loss_derivatives=lds,
                                                 eps=1e-4, rho_backward=1e-6, mu_backward=1e-6)
                torch.set_num_threads(keep)
                bd = [batch.get(i).model.backward_data for i in range(k)]
                t = lambda name: torch.as_tensor(np.stack([getattr(d, name) for d in bd])).to(gz.dtype)
                return t("dL_dg"), t("dL_du"), (t("dL_db") if ctx.has_b else None)

        def f(q, h, b):
            return OmpFn.apply(q, h, b)

        return f, f"solve_in_parallel(num_threads={threads})"

    return build


def qpth_(data, M, dtype):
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


def cvxpylayers_(solver):
    def build(data, M, dtype):
        import cvxpy as cp
        import torch
        from cvxpylayers.torch import CvxpyLayer

        H, _, G, _, E, _ = (None if x is None else x.double() for x in data)
        n = H.shape[0]
        x = cp.Variable(n)
        L = torch.linalg.cholesky(H).numpy()  # H is constant: a constant cost keeps DPP
        qp_, hp = cp.Parameter(n), cp.Parameter(G.shape[0])
        cons, params = [G.numpy() @ x <= hp], [qp_, hp]
        if E is not None:
            bp = cp.Parameter(E.shape[0])
            cons.append(E.numpy() @ x == bp)
            params.append(bp)
        prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(L.T @ x) + qp_ @ x), cons)
        one = {"n_jobs_forward": 1} if solver is None else {}  # diffcp: its forward on 1 thread
        layer = CvxpyLayer(prob, parameters=params, variables=[x], solver=solver, solver_args=one)

        def f(q, h, b):
            args = [_f64(q), _f64(h)] + ([_f64(b)] if b is not None else [])
            return layer(*args)[0].to(q.dtype)

        return f, f"backend {solver or 'default (diffcp)'}"

    return build


#: label -> constructor; the default order of the rows
PEERS = {"e2eqp": ours(1), "e2eqp-2t": ours(2), "moreau": moreau_, "qpax": qpax_("float64"),
         "qpax-f32": qpax_("float32"), "proxsuite": proxsuite_, "proxsuite-omp2": proxsuite_omp(2),
         "qpth": qpth_, "cvxpylayers": cvxpylayers_(None), "cvxpylayers-moreau": cvxpylayers_("MOREAU")}
