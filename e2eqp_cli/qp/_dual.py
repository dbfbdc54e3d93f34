"""The general-constraint path in compiled code: a dual active-set method per member (`_dual_kernel`).

Taken for CPU batches whose H, G and E are all shared (2-D) and H positive definite (the rollout
case: G(θ)z ≤ h(θ, x) with a θ-dependent but batch-shared G), float64 or float32. H is factored
once per call (in float64, memoized on the values of H, G, E), C = [G; E]L⁻ᵀ is formed once, and
each member runs the dual method of `_dual_kernel` from the warm start or from the unconstrained
minimizer. Its answer is verified exactly like the torch path's (primal and dual feasibility,
relative KKT residuals, the signs of λ); members it does not verify, or flags as infeasible or
degenerate, go to the torch path (`layer._general`), which keeps the per-member statuses.

The backward pass reuses each member's final QR factors: no refactorization.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from e2eqp_cli.qp import _dual_adjoint as KA
from e2eqp_cli.qp import _dual_kernel as K
from e2eqp_cli.qp import _kernel
from e2eqp_cli.qp._checks import QPData
from e2eqp_cli.qp._result import Adjoint, PathResult
from e2eqp_cli.qp.solver import MAX_ITER, SOLVED, residuals

_NP = {torch.float64: np.float64, torch.float32: np.float32}
_READY: dict = {}


def ready(dtype) -> bool:
    """Compile (or load from numba's cache) the kernels for this numpy dtype; False when that
    fails (the torch path is used instead)."""
    key = np.dtype(dtype).name
    if key not in _READY:
        try:
            _READY[key] = _smoke(np.dtype(dtype))
        except Exception as e:  # pragma: no cover - a broken numba install
            import warnings

            warnings.warn(f"e2eqp: the compiled dual active-set kernel is unavailable "
                          f"({type(e).__name__}: {e}); using the torch path", RuntimeWarning, stacklevel=3)
            _READY[key] = False
    return _READY[key]


class _Factor:
    """L⁻¹ of a shared PD H and C = [G; E]L⁻ᵀ with its row norms (numpy, the call's dtype)."""

    def __init__(self, H, G, E, np_dtype):
        H64 = H.detach().double()
        L, info = torch.linalg.cholesky_ex(H64)
        self.ok = int(info) == 0
        if not self.ok:
            return
        n = H.shape[0]
        Linv = torch.linalg.solve_triangular(L, torch.eye(n, dtype=torch.float64), upper=False)
        rows = [x.detach().double() for x in (G, E) if x is not None]
        A = torch.cat(rows) if rows else torch.zeros(0, n, dtype=torch.float64)
        Ct = A @ Linv.T
        self.Linv = np.ascontiguousarray(Linv.numpy().astype(np_dtype))
        self.Ct = np.ascontiguousarray(Ct.numpy().astype(np_dtype))
        self.cn = np.maximum(np.linalg.norm(Ct.numpy(), axis=1), 1e-300).astype(np_dtype)


class _Cache:
    """The last factor, reused while H, G and E keep their values (a rollout)."""

    def __init__(self):
        self.key, self.value = None, None

    def get(self, H, G, E, np_dtype):
        xs = tuple(None if x is None else x.detach() for x in (H, G, E))
        k = self.key
        if k is not None and k[3] == np_dtype and all(
                (a is None and b is None) or (a is not None and b is not None and a.shape == b.shape
                                              and a.dtype == b.dtype and torch.equal(a, b))
                for a, b in zip(xs, k[:3])):
            return self.value
        self.value = _Factor(H, G, E, np_dtype)
        self.key = tuple(None if x is None else x.clone() for x in xs) + (np_dtype,)
        return self.value


_CACHE = _Cache()


def applies(d: QPData, enabled: bool = True) -> bool:
    """Whether this batch can take the compiled dual path (before factoring H)."""
    if not (enabled and _kernel.HAVE_NUMBA) or d.q.device.type != "cpu" or d.q.dtype not in _NP:
        return False
    if d.H.dim() != 2 or (d.G is not None and d.G.dim() != 2) or (d.E is not None and d.E.dim() != 2):
        return False
    if d.G is None and d.E is None:
        return False
    return d.p <= d.n and ready(_NP[d.q.dtype])


class DualFactor:
    """Per-member QR factors of the final active sets (from the kernel), for the backward pass."""

    def __init__(self, f: _Factor, m, p, Qs, Rs, acts, sgns, kk, eps):
        self.f, self.m, self.p = f, m, p
        self.Qs, self.Rs, self.acts, self.sgns, self.kk, self.eps = Qs, Rs, acts, sgns, kk, eps

    def adjoint(self, gz, active, threads=1):
        """[u; v] = K_A⁻¹[gz; 0] with A the final set plus the rows of `active` (M, m) not in it
        (weakly active rows; added to the factors when independent of it)."""
        M, n = gz.shape
        g = np.ascontiguousarray(gz.detach().numpy())
        u = np.empty((M, n), dtype=g.dtype)
        v = np.empty((M, self.m + self.p), dtype=g.dtype)
        extra = np.ascontiguousarray(active.numpy()) if self.m else np.zeros((M, 0), dtype=np.bool_)
        f = self.f
        args = (f.Ct, f.cn, self.m, f.Linv, self.Qs, self.Rs, self.acts, self.sgns, self.kk, extra,
                g, u, v, self.eps)
        if threads > 1 and M >= 2 * threads:
            KA.adjoint_parallel(*args, threads)
        else:
            KA.adjoint(*args)
        return torch.from_numpy(u), torch.from_numpy(v)


class DualResult(NamedTuple):
    """The compiled dual method's answer for every member."""

    z: torch.Tensor  # (M, n)
    lam: torch.Tensor  # (M, m)
    nu: torch.Tensor  # (M, p)
    active: torch.Tensor  # (M, m) bool, weakly active rows included
    iters: torch.Tensor  # (M,) long: 1 + add/drop steps
    ok: torch.Tensor  # (M,) bool: verified
    kernel_status: torch.Tensor  # (M,) long: the kernel's OK / ITER / INFEASIBLE / DEGENERATE
    fac: DualFactor  # the final QR factors, for the adjoint
    residuals: tuple  # (pres, dres) of (z, λ, ν)


def factor_for(d: QPData):
    """The (memoized) factor of the batch's shared H, G, E, or None when H is not positive definite."""
    f = _CACHE.get(d.H, d.G, d.E, _NP[d.q.dtype])
    return f if f.ok else None


def dual_forward(d: QPData, f: _Factor, warm, tol: float, max_steps: int, threads: int = 1) -> DualResult:
    """Every member through the compiled dual method from the factor `f` (see `factor_for`)."""
    npd = _NP[d.q.dtype]
    M, n, m, p = d.M, d.n, d.m, d.p
    q = np.ascontiguousarray(d.q.detach().numpy())
    parts = [x.detach() for x in (d.h, d.b) if x is not None]
    hh = np.ascontiguousarray(torch.cat(parts, 1).numpy() if len(parts) > 1 else parts[0].contiguous().numpy())
    use_warm = warm is not None and m > 0
    wn = np.ascontiguousarray(warm.numpy()) if use_warm else np.zeros((1, 1), dtype=np.bool_)
    Qs = np.empty((M, n, n), dtype=npd)
    Rs = np.empty((M, n, n), dtype=npd)
    acts = np.zeros((M, n), dtype=np.int64)
    sgns = np.zeros((M, n), dtype=npd)
    kk = np.zeros(M, dtype=np.int64)
    z = np.empty((M, n), dtype=npd)
    lam = np.empty((M, m + p), dtype=npd)
    status = np.empty(M, dtype=np.int64)
    steps = np.empty(M, dtype=np.int64)
    eps = float(np.finfo(npd).eps)
    args = (f.Ct, f.cn, m, p, f.Linv, q, hh, wn, use_warm, max_steps, eps, Qs, Rs, acts, sgns, kk,
            z, lam, status, steps)
    if threads > 1 and M >= 2 * threads:
        K.solve_parallel(*args, threads)
    else:
        K.solve(*args)
    zt, lt = torch.from_numpy(z), torch.from_numpy(lam)
    lam_t, nu_t = lt[:, :m], lt[:, m:]
    st = torch.from_numpy(status)
    pres, dres = residuals(d, zt, lam_t, nu_t)
    ok = (st == K.OK) & (pres <= tol) & (dres <= tol) & torch.isfinite(zt).all(-1)
    active = torch.zeros(M, m, dtype=torch.bool)
    if m:
        held = torch.from_numpy(acts)
        slot = torch.arange(n).expand(M, n) < torch.from_numpy(kk).unsqueeze(1)
        rows = torch.where(slot & (held < m), held, m)  # m: a dummy column
        active = torch.zeros(M, m + 1, dtype=torch.bool).scatter_(1, rows, True)[:, :m]
        active = active | ((zt @ d.G.detach().T - d.h) >= -10 * tol * (1 + d.h.abs()))
    fac = DualFactor(f, m, p, Qs, Rs, acts, sgns, kk, eps)
    # iterations as the other paths count them: the solve on the first set, then one per step
    return DualResult(zt, lam_t, nu_t, active, torch.from_numpy(steps) + 1, ok, st, fac, (pres, dres))


class DualState(NamedTuple):
    fac: DualFactor
    threads: int


class DualKernelPath:
    """General constraints with H, G and E all shared and H positive definite, on CPU in
    float32/64, kernels on: the compiled Goldfarb–Idnani method. Unverified, infeasible or
    degenerate members fall back to the general torch path (which decides their status)."""

    name = "dual-kernel"
    fallback = True

    @staticmethod
    def detect(d: QPData, opts):
        """The factor of H (and C = [G; E]L⁻ᵀ), else None."""
        return factor_for(d) if applies(d, opts.kernel) else None

    @staticmethod
    def forward(d: QPData, f: _Factor, opts, warm) -> PathResult:
        r = dual_forward(d, f, warm, opts.tol, _steps(d, opts), opts.thread_count())
        status = torch.where(r.ok, SOLVED, MAX_ITER)
        return PathResult(r.z, r.lam, r.nu, r.active, r.iters, status, r.residuals,
                          DualState(r.fac, opts.thread_count()))

    @staticmethod
    def adjoint(st: DualState, gz, active, lam) -> Adjoint:
        u, v = st.fac.adjoint(gz, active, st.threads)
        return Adjoint(u, v, torch.ones(gz.shape[0], dtype=torch.bool, device=gz.device))


def _steps(d: QPData, opts) -> int:
    """Add and drop steps of the compiled dual active-set method before a member is handed to
    the torch path (default: each row may enter about three times)."""
    return opts.kernel_steps if opts.kernel_steps is not None else 3 * (d.m + d.p) + 20


def _smoke(dt) -> bool:
    """A two-variable QP with one active inequality and one equality, through both kernels."""
    H = torch.tensor([[2.0, 0.0], [0.0, 2.0]], dtype=torch.float64)
    G = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    E = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
    f = _Factor(H, G, E, dt)
    q = np.array([[-4.0, 0.0]], dtype=dt)
    hh = np.array([[1.0, 0.5]], dtype=dt)  # x ≤ 1, y = 0.5: z = (1, 0.5), λ = 2, ν = −1
    M, n = 1, 2
    Qs, Rs = np.empty((M, n, n), dtype=dt), np.empty((M, n, n), dtype=dt)
    acts, sgns, kk = np.zeros((M, n), dtype=np.int64), np.zeros((M, n), dtype=dt), np.zeros(M, dtype=np.int64)
    z, lam = np.empty((M, n), dtype=dt), np.empty((M, 2), dtype=dt)
    status, steps = np.empty(M, dtype=np.int64), np.empty(M, dtype=np.int64)
    w = np.zeros((1, 1), dtype=np.bool_)
    eps = float(np.finfo(dt).eps)
    K.solve(f.Ct, f.cn, 1, 1, f.Linv, q, hh, w, False, 50, eps, Qs, Rs, acts, sgns, kk, z, lam, status, steps)
    u, v = np.empty((M, n), dtype=dt), np.empty((M, 2), dtype=dt)
    KA.adjoint(f.Ct, f.cn, 1, f.Linv, Qs, Rs, acts, sgns, kk, np.ones((M, 1), dtype=np.bool_),
              np.ones((M, n), dtype=dt), u, v, eps)
    good = (status[0] == K.OK and abs(z[0, 0] - 1) < 1e-5 and abs(z[0, 1] - 0.5) < 1e-5
            and abs(lam[0, 0] - 2) < 1e-4 and abs(lam[0, 1] + 1) < 1e-4 and np.abs(u).max() < 1e-5)
    return bool(good)
