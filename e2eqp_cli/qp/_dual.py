"""The general-constraint path in compiled code: a dual active-set method per member (`_dual_kernel`).

Taken for CPU batches whose H, G and E are all shared (2-D) and H positive definite (the rollout
case: G(θ)z ≤ h(θ, x) with a θ-dependent but batch-shared G), float64 or float32. Once per call
(memoized on the values of H, G, E): H is factored, a shared well-conditioned E is eliminated
(the members then work in n − p variables and never add the p equality rows), and the rows
C = G T of the reduced problem are formed (`_Factor`). Each member runs the dual method of
`_dual_kernel` from the warm start or from the unconstrained minimizer, and is verified in the
same kernel call (`_dual_batch`: primal and dual feasibility, relative KKT residuals, as the
torch path's `solver.residuals`). A member whose infeasibility the kernel certifies (a Farkas
certificate checked in the kernel, `_dual_cert`) is PRIMAL_INFEASIBLE there; members it does not
verify or certify, or flags as degenerate, go to the torch path (`layer._general`), which keeps
the per-member statuses.

float32: the kernel always computes in float64 (the float32 data are upcast exactly) and the
answer is rounded to float32, so its accuracy is the float32 rounding of a float64 solve (z and
gradients to a few float32 ulps); a float32 kernel lost too many members to verification.

The backward pass reuses each member's final QR factors: no refactorization.

With at most r = n − p inequality rows of full rank and no kept equality rows, the dual is a
bound QP in λ ≥ 0 with the shared Hessian C Cᵀ: `_dual_bound` solves it with the bound kernel
first, and its batch takes the Goldfarb–Idnani kernel only when a member is not verified.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from e2eqp_cli.qp import _dual_adjoint as KA
from e2eqp_cli.qp import _dual_batch as KB
from e2eqp_cli.qp import _dual_bound, _kernel
from e2eqp_cli.qp import _dual_kernel as K
from e2eqp_cli.qp._checks import QPData
from e2eqp_cli.qp._pool import POOL
from e2eqp_cli.qp._result import Adjoint, PathResult
from e2eqp_cli.qp._threads import DUAL_PIECES_PER_THREAD, run
from e2eqp_cli.qp.solver import MAX_ITER, PRIMAL_INFEASIBLE, SOLVED

_DTYPES = (torch.float64, torch.float32)
_READY: dict = {}
ELIM_COND = 1e6  # cond(E L⁻ᵀ) up to which the equalities are eliminated once per call


def ready() -> bool:
    """Compile (or load from numba's cache) the kernels; False when that fails (the torch path
    is used instead)."""
    if "f64" not in _READY:
        try:
            _READY["f64"] = _smoke()
        except Exception as e:  # pragma: no cover - a broken numba install
            import warnings

            warnings.warn(f"e2eqp: the compiled dual active-set kernel is unavailable "
                          f"({type(e).__name__}: {e}); using the torch path", RuntimeWarning, stacklevel=3)
            _READY["f64"] = False
    return _READY["f64"]


class _Factor:
    """The batch-shared part of the compiled dual path, in float64 (see `_dual_kernel`).

    H = LLᵀ; with E shared and well conditioned, the equalities are eliminated: E L⁻ᵀ = ReᵀQ₁ᵀ
    (QR of its transpose, [Q₁ Q₂] orthogonal), z = P b + T w with T = L⁻ᵀQ₂ (n × r, r = n − p),
    P = L⁻ᵀQ₁Re⁻ᵀ, S = (Reᵀ Re)⁻¹; the kernel's rows are C = G T (m × r) and h' = h − (GP) b. A
    rank-deficient or ill-conditioned E is kept as rows of C instead (T = L⁻ᵀ, the kernel adds
    them first and flags a dependent one degenerate). `tuple` is what the kernels take."""

    def __init__(self, H, G, E, elim_cond: float = ELIM_COND):
        f64 = torch.float64
        # private copies (`copy=True`): the kernels verify against these, and a float64 caller's
        # tensor changed in place must not change a factor memoized by its old values
        H64 = H.detach().to(f64, copy=True)
        L, info = torch.linalg.cholesky_ex(H64)
        self.ok = int(info) == 0
        if not self.ok:
            return
        n = H.shape[0]
        Linv = torch.linalg.solve_triangular(L, torch.eye(n, dtype=f64), upper=False)
        G64 = G.detach().to(f64, copy=True) if G is not None else torch.zeros(0, n, dtype=f64)
        E64 = E.detach().to(f64, copy=True) if E is not None else torch.zeros(0, n, dtype=f64)
        m, p = G64.shape[0], E64.shape[0]
        T = Linv.T
        P, S = torch.zeros(n, 0, dtype=f64), torch.zeros(0, 0, dtype=f64)
        self.pe, self.pk = 0, p
        if p:
            CE = E64 @ Linv.T
            sv = torch.linalg.svdvals(CE)
            if float(sv[-1]) > float(sv[0]) / elim_cond:
                Qe, Re = torch.linalg.qr(CE.T, mode="complete")
                Re = Re[:p]
                ReiT = torch.linalg.solve_triangular(Re.T, torch.eye(p, dtype=f64), upper=False)
                T = Linv.T @ Qe[:, p:]
                P = Linv.T @ Qe[:, :p] @ ReiT
                S = ReiT.T @ ReiT
                self.pe, self.pk = p, 0
        rows = torch.cat([G64, E64[:self.pk]])
        Ct = rows @ T
        GP = G64 @ P
        c = lambda x: np.ascontiguousarray(x.numpy())
        self.n, self.r, self.m, self.p = n, T.shape[1], m, p
        # how far z = P b + T w stretches the kernel's coordinates w (1/σ_min(T), σ_max(T)/σ_min(T)):
        # the infeasibility certificate's radius in w is one in z only through these (`_dual_cert`)
        sv = torch.linalg.svdvals(T) if T.shape[1] else torch.ones(1, dtype=f64)
        stretch = np.array([1.0 / float(sv[-1]), float(sv[0]) / float(sv[-1])])
        self.tuple = (c(H64), c(G64), c(E64), c(T), c(P), c(GP), c(S), c(Ct), c(Ct[:m].T), c(Ct @ Ct[:m].T), stretch)
        self.cn = np.maximum(np.linalg.norm(self.tuple[7], axis=1), 1e-300) if Ct.shape[0] else np.ones(0)
        self.db = _dual_bound.Dual(self.tuple, self.cn, m, self.r, self.pk)  # m ≤ r: the dual is a bound QP


class _Cache:
    """The last factor, reused while H, G and E keep their values (a rollout)."""

    def __init__(self):
        self.key, self.value = None, None

    def get(self, H, G, E):
        xs = tuple(None if x is None else x.detach() for x in (H, G, E))
        k = self.key
        if k is not None and all(
                (a is None and b is None) or (a is not None and b is not None and a.shape == b.shape
                                              and a.dtype == b.dtype and torch.equal(a, b))
                for a, b in zip(xs, k)):
            return self.value
        self.value = _Factor(H, G, E)
        self.key = tuple(None if x is None else x.clone() for x in xs)
        return self.value


_CACHE = _Cache()


def applies(d: QPData, enabled: bool = True) -> bool:
    """Whether this batch can take the compiled dual path (before factoring H)."""
    if not (enabled and _kernel.HAVE_NUMBA) or d.q.device.type != "cpu" or d.q.dtype not in _DTYPES:
        return False
    if d.H.dim() != 2 or (d.G is not None and d.G.dim() != 2) or (d.E is not None and d.E.dim() != 2):
        return False
    if d.G is None and d.E is None:
        return False
    return d.p <= d.n and ready()


def _np64(x, M, k):
    """(M, k) float64 contiguous numpy of a per-member (M, k) or shared (k,) tensor (or zeros)."""
    if x is None:
        return np.zeros((M, 0))
    a = x.numpy(force=True)  # one call, no torch op (`_fast`: torch ops are dear when caches are cold)
    if a.ndim == 1:  # a copy: a broadcast view is read-only (and a view of the caller's tensor at M = 1)
        return np.array(np.broadcast_to(a, (M, k)), dtype=np.float64)
    return np.ascontiguousarray(a, dtype=np.float64)


class DualFactor:
    """Per-member factors of the final active sets (from the kernel), for the backward pass: the QR
    factors (Qs, Rs, acts, kk) of the Goldfarb–Idnani kernel, or the dual's (`_dual_bound.Factors`)."""

    def __init__(self, f: _Factor, factors, dtype):
        self.f, self.factors, self.dtype = f, factors, dtype
        if not isinstance(factors, _dual_bound.Factors):
            POOL.recycle(self, factors[:3])  # Qs, Rs, acts: to a later kernel_solve once this dies

    def adjoint(self, gz, active, threads=1):
        """[u; v] = K_A⁻¹[gz; 0] with A the final set plus the rows of `active` (M, m) not in it
        (weakly active rows; added to the factors when independent of it)."""
        u, v = self.adjoint_np(gz, active, threads)
        return torch.from_numpy(u).to(self.dtype), torch.from_numpy(v).to(self.dtype)

    def adjoint_np(self, gz, active, threads=1):
        """`adjoint` as float64 numpy arrays (fresh: the caller may write them)."""
        M, n = gz.shape
        f = self.f
        g = _np64(gz, M, n)
        extra = np.ascontiguousarray(active.numpy()) if f.m else np.zeros((M, 0), dtype=np.bool_)
        if isinstance(self.factors, _dual_bound.Factors):
            u, v = _dual_bound.adjoint(self.factors, f.tuple, f.m, f.pe, g, extra, threads)
        else:
            u = np.empty((M, n))
            v = np.empty((M, f.m + f.p))
            Qs, Rs, acts, kk = self.factors
            run(KA.adjoint, KA.adjoint_parallel, (f.tuple, f.cn, f.m, f.pe, Qs, Rs, acts, kk, extra, g, u, v, _EPS),
                threads, M, DUAL_PIECES_PER_THREAD)
        return u, v


_EPS = float(np.finfo(np.float64).eps)


class DualResult(NamedTuple):
    """The compiled dual method's answer for every member."""

    z: torch.Tensor  # (M, n)
    lam: torch.Tensor  # (M, m)
    nu: torch.Tensor  # (M, p)
    active: torch.Tensor  # (M, m) bool, weakly active rows included
    iters: torch.Tensor  # (M,) long: 1 + add/drop steps
    ok: torch.Tensor  # (M,) bool: verified
    kernel_status: torch.Tensor  # (M,) long: the kernel's OK / ITER / INFEASIBLE / UNSURE / DEGENERATE
    fac: DualFactor  # the final QR factors, for the adjoint
    residuals: tuple  # (pres, dres) of (z, λ, ν)


def factor_for(d: QPData):
    """The (memoized) factor of the batch's shared H, G, E, or None when H is not positive definite."""
    f = _CACHE.get(d.H, d.G, d.E)
    return f if f.ok else None


def dual_forward(d: QPData, f: _Factor, warm, tol: float, max_steps: int, threads: int = 1,
                 pdas_iter: int = 10, dual_bound: bool = True) -> DualResult:
    """Every member through the compiled dual method from the factor `f` (see `factor_for`)."""
    return _run(d, f, warm, tol, max_steps, threads, pdas_iter, dual_bound)


def kernel_solve(f: _Factor, q, h, b, warm, tol: float, max_steps: int, round32: bool, threads: int = 1,
                 pdas_iter: int = 10, dual_bound: bool = True):
    """The compiled dual method over a batch of float64 (M, ·) numpy arrays q, h, b (warm: an (M, m)
    bool numpy array or None), in place into fresh buffers: (z, λν, active, status, steps, pres,
    dres, factors), all numpy (factors: what `DualFactor` takes). The one kernel call of both `_run`
    and the fused entry. With `dual_bound` (`SolverOptions.dual_bound`), a factor whose dual is a
    bound QP (`_dual_bound`) solves that first, with the bound kernel (pdas_iter PDAS iterations,
    then at most max_steps set solves); a batch it does not verify whole takes the Goldfarb–Idnani
    kernel."""
    M, n = q.shape
    m, r = f.m, f.r
    if dual_bound and f.db.ok:
        outs = _dual_bound.solve(f.db, f.tuple, m, f.pe, q, h, b, warm, tol, max_steps, pdas_iter, round32,
                                 threads)
        if outs is not None:
            return outs
    use_warm = warm is not None and m > 0
    wn = warm if use_warm else np.zeros((1, 1), dtype=np.bool_)
    Qs, Rs = POOL.empty((M, r, r)), POOL.empty((M, r, r))  # cached after an earlier call's backward (`_pool`)
    acts = POOL.empty((M, max(r, 1)), np.int64)
    kk, status, steps = (np.empty(M, dtype=np.int64) for _ in range(3))
    z, lam = np.empty((M, n)), np.empty((M, m + f.p))
    pres, dres = np.empty(M), np.empty(M)
    active = np.empty((M, m), dtype=np.bool_)
    args = (f.tuple, f.cn, m, f.pe, f.pk, q, h, b, wn, use_warm, max_steps, _EPS, float(tol), round32,
            Qs, Rs, acts, kk, z, lam, status, steps, pres, dres, active)
    run(KB.solve, KB.solve_parallel, args, threads, M, DUAL_PIECES_PER_THREAD)
    return z, lam, active, status, steps, pres, dres, (Qs, Rs, acts, kk)


def _run(d: QPData, f: _Factor, warm, tol: float, max_steps: int, threads: int = 1,
         pdas_iter: int = 10, dual_bound: bool = True) -> DualResult:
    M, n, m, p = d.M, d.n, d.m, d.p
    q, h, b = _np64(d.q, M, n), _np64(d.h, M, m), _np64(d.b, M, p)
    wn = np.ascontiguousarray(warm.numpy()) if warm is not None and m > 0 else None
    outs = kernel_solve(f, q, h, b, wn, tol, max_steps, d.q.dtype == torch.float32, threads, pdas_iter, dual_bound)
    return kernel_result(f, outs, d.q.dtype, tol)


def kernel_result(f: _Factor, outs, dt, tol: float) -> DualResult:
    """The DualResult of `kernel_solve`'s arrays (answers in the batch's dtype)."""
    z, lam, active, status, steps, pres, dres, factors = outs
    m = f.m
    zt, lt = torch.from_numpy(z).to(dt), torch.from_numpy(lam).to(dt)
    st = torch.from_numpy(status)
    pr, dr = torch.from_numpy(pres).to(dt), torch.from_numpy(dres).to(dt)
    ok = (st == K.OK) & (pr <= tol) & (dr <= tol) & torch.isfinite(zt).all(-1)
    fac = DualFactor(f, factors, dt)
    # iterations as the other paths count them: the solve on the first set, then one per step
    return DualResult(zt, lt[:, :m], lt[:, m:], torch.from_numpy(active), torch.from_numpy(steps) + 1,
                      ok, st, fac, (pr, dr))


class DualState(NamedTuple):
    fac: DualFactor
    threads: int


class DualKernelPath:
    """General constraints with H, G and E all shared and H positive definite, on CPU in
    float32/64, kernels on: the compiled Goldfarb–Idnani method. Members whose infeasibility it
    certifies are PRIMAL_INFEASIBLE; other unverified or degenerate members fall back to the general
    torch path (which decides their status)."""

    name = "dual-kernel"
    fallback = True

    @staticmethod
    def detect(d: QPData, opts):
        """The factor of H (and C = [G; E]L⁻ᵀ), else None."""
        return factor_for(d) if applies(d, opts.kernel) else None

    @staticmethod
    def forward(d: QPData, f: _Factor, opts, warm) -> PathResult:
        return path_result(dual_forward(d, f, warm, opts.tol, step_limit(d.m, d.p, opts), opts.thread_count(),
                                        opts.kernel_pdas_iter, opts.dual_bound), opts.thread_count())

    @staticmethod
    def adjoint(st: DualState, gz, active, lam) -> Adjoint:
        u, v = st.fac.adjoint(gz, active, st.threads)
        return Adjoint(u, v, torch.ones(gz.shape[0], dtype=torch.bool, device=gz.device))


def path_result(r: DualResult, threads: int) -> PathResult:
    """The PathResult of a DualResult: members whose infeasibility the kernel certified (`_dual_cert`)
    PRIMAL_INFEASIBLE, final; other unverified members MAX_ITER (the layer hands them over)."""
    status = torch.where(r.ok, SOLVED, torch.where(r.kernel_status == K.INFEASIBLE, PRIMAL_INFEASIBLE, MAX_ITER))
    return PathResult(r.z, r.lam, r.nu, r.active, r.iters, status, r.residuals, DualState(r.fac, threads))


class Solved:
    """`DualKernelPath` with its forward already run (the fused entry's kernel pass, handed to the
    layer with the members it did not verify): the structure is the PathResult itself."""

    name, fallback = DualKernelPath.name, True
    adjoint = DualKernelPath.adjoint

    @staticmethod
    def forward(d: QPData, res: PathResult, opts, warm) -> PathResult:
        return res


def step_limit(m: int, p: int, opts) -> int:
    """Add and drop steps of the compiled dual active-set method before a member is handed to
    the torch path, for m inequality and p equality rows (default: each row may enter about
    three times)."""
    return opts.kernel_steps if opts.kernel_steps is not None else 3 * (m + p) + 20


def _smoke() -> bool:
    """A two-variable QP with one active inequality and one equality, forward and adjoint, through
    the Goldfarb–Idnani kernel and through the bound-QP dual (`_dual_bound`)."""
    H = torch.tensor([[2.0, 0.0], [0.0, 2.0]], dtype=torch.float64)
    G = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    E = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
    d = QPData(H, torch.tensor([[-4.0, 0.0]], dtype=torch.float64), G,
               torch.tensor([[1.0]], dtype=torch.float64), E, torch.tensor([[0.5]], dtype=torch.float64))
    f = _Factor(H, G, E)
    good = True
    for db in (False, True) if f.db.ok else (False,):  # the dual only where the bound kernel is ready
        r = _run(d, f, None, 1e-9, 50, 1, 10, db)  # x ≤ 1, y = 0.5: z = (1, 0.5), λ = 2, ν = −1
        u, _ = r.fac.adjoint(torch.ones(1, 2, dtype=torch.float64), r.active)
        good = good and (isinstance(r.fac.factors, _dual_bound.Factors) == db
                         and bool(r.ok[0]) and abs(float(r.z[0, 0]) - 1) < 1e-9
                         and abs(float(r.z[0, 1]) - 0.5) < 1e-9 and abs(float(r.lam[0, 0]) - 2) < 1e-8
                         and abs(float(r.nu[0, 0]) + 1) < 1e-8 and float(u.abs().max()) < 1e-9)
    return bool(good)
