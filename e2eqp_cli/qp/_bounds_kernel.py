"""The bound-only path in compiled code (`_kernel`, numba): CPU, shared positive-definite H.

Same method and same verification as the torch iteration of `_bounds` (PDAS, then a monotone
primal active-set method for the members PDAS does not settle); the per-member factors of the
final sets stay in numpy arrays for the adjoint (`KernelFactor`).
"""

from __future__ import annotations

import numpy as np
import torch

from e2eqp_cli.qp import _bound_batch as _batch
from e2eqp_cli.qp import _kernel
from e2eqp_cli.qp._bound_factor import BoundFactor
from e2eqp_cli.qp._bounds import BoundResult, BoundStructure, BoundTorchPath, bound_path_result
from e2eqp_cli.qp._checks import QPData
from e2eqp_cli.qp._result import Adjoint
from e2eqp_cli.qp._threads import run

_NP_DTYPE = {torch.float64: np.float64, torch.float32: np.float32}


class KernelFactor(BoundFactor):
    """The per-member factors written by the compiled kernel (`_kernel`) in numpy arrays; the
    adjoint runs in compiled code too (`_bound_batch.adjoint`), and refactors there the members
    whose set the weakly active rows changed."""

    def __init__(self, bs: BoundStructure, H, Hn, Hinvn, held, useA, kk, idx, L, M, threads=1):
        super().__init__(bs, H, bs.Hinv, bs.X2, torch.from_numpy(held), M)
        self.useA, self.kk, self.idx, self.L = useA, kk, idx, L  # numpy arrays
        self.heldn = held  # the same memory as self.held
        self.Hn, self.Hinvn, self.threads = Hn, Hinvn, threads  # numpy views of H and H⁻¹

    def adjoint(self, gz, active, lam):
        """[u; v] on the row set `active` (M, m) in compiled code, and ok (M,): the set's factor
        exists; λ picks the row of a variable held by two rows (see `_bound_batch`)."""
        bs = self.bs
        g = gz.detach().contiguous().numpy()
        M, n = g.shape
        u = np.empty((M, n), dtype=g.dtype)
        v = np.empty((M, bs.col.shape[0]), dtype=g.dtype)
        ok = np.empty(M, dtype=np.bool_)
        args = (self.Hn, self.Hinvn, self.heldn, self.useA, self.kk, self.idx, self.L,
                active.contiguous().numpy(), lam.detach().contiguous().numpy(), bs.col.numpy(),
                bs.coef.detach().numpy(), g, u, v, ok)
        run(_batch.adjoint, _batch.adjoint_parallel, args, self.threads, M)
        return torch.from_numpy(u), torch.from_numpy(v), torch.from_numpy(ok)


def bound_kernel(d: QPData, bs: BoundStructure, warm, opts) -> BoundResult:
    """The bound-only iteration in the compiled kernel (CPU, shared positive-definite H): PDAS for
    opts.kernel_pdas_iter iterations, then the monotone primal active-set method
    (opts.kernel_steps set solves at most, default 3n + 20) for members PDAS did not settle;
    members neither settles take the general path. Split over opts.thread_count() threads."""
    M, n = d.M, d.n
    pas_iter = opts.kernel_steps if opts.kernel_steps is not None else 3 * n + 20
    npd = _NP_DTYPE[d.q.dtype]
    k = max(n // 2, 1)  # every factor is at most ⌊n/2⌋ × ⌊n/2⌋ (see `_kernel`)
    mr = bs.col.shape[0]
    z, lam = np.empty((M, n), npd), np.empty((M, mr), npd)
    a_lo, a_hi, held = (np.empty((M, n), np.bool_) for _ in range(3))
    iters, kk = np.empty(M, np.int64), np.zeros(M, np.int64)
    conv, useA, ok = np.empty(M, np.bool_), np.zeros(M, np.bool_), np.empty(M, np.bool_)
    # written before read (a set's factor fills idx[:kk], L's lower [:kk, :kk]): np.empty, not
    # zeros, whose fresh pages (13 MB at n = 40, M = 4096) fault in, serially, on first touch
    idx, L = np.empty((M, k), np.int64), np.empty((M, k, k), npd)
    active = np.empty((M, mr), np.bool_)
    pres, dres = np.empty(M, npd), np.empty(M, npd)
    if warm is not None:
        wlo, whi = (x.contiguous().numpy() for x in bs.vars_from_rows(warm, n))
    else:
        wlo = whi = _NO_WARM
    np_ = lambda x: x.detach().contiguous().numpy()
    Hn, Hinvn = np_(d.H), bs.Hinv.numpy()
    lo_s, hi_s, noise = bs.lo_s, bs.hi_s, 100 * float(np.finfo(npd).eps)
    if noise > _MARGIN * opts.tol:
        # float32: 100 eps (1.2e-5) is above the tolerance the answer is verified at (1e-5): a
        # bound kept within that margin fails the verification and the member goes to the
        # general path; the margins are cut to a tenth of the tolerance
        c = _MARGIN * opts.tol / noise
        lo_s, hi_s, noise = lo_s * c, hi_s * c, noise * c
    args = (Hn, Hinvn, np_(d.q), np_(bs.lo), np_(bs.hi), np_(lo_s), np_(hi_s), np_(bs.eligible),
            wlo, whi, warm is not None, noise, opts.kernel_pdas_iter, pas_iter, bs.col.numpy(),
            np_(bs.coef), np_(d.h), opts.tol, z, a_lo, a_hi, iters, conv, useA, kk, idx, L, held,
            lam, active, pres, dres, ok)
    threads = opts.thread_count()
    run(_batch.solve, _batch.solve_parallel, args, threads, M)
    fac = KernelFactor(bs, d.H, Hn, Hinvn, held, useA, kk, idx, L, M, threads)
    fac.weak_included = True  # `active` already holds the weakly active rows
    t = torch.from_numpy
    return BoundResult(t(z), t(lam), t(active), t(iters), t(ok), fac, (t(pres), t(dres)))


_NO_WARM = np.zeros((1, 1), dtype=np.bool_)
_MARGIN = 0.1  # the noise margins' largest fraction of tol


class BoundKernelPath(BoundTorchPath):
    """The bound-only path in the compiled kernel: taken instead of `BoundTorchPath` for a CPU
    batch with a shared positive-definite H in float32/64 when the kernels are on and compile.
    Unverified members fall back to the general path; the adjoint is compiled too, on the
    kernel's factors (`KernelFactor.adjoint`)."""

    name = "bounds-kernel"

    @staticmethod
    def accepts(d: QPData, bs: BoundStructure, opts) -> bool:
        """Whether a batch with bound structure `bs` takes the kernel (else the torch iteration)."""
        return bool(opts.kernel and _kernel.HAVE_NUMBA and bs.Hinv is not None and d.q.device.type == "cpu"
                    and d.q.dtype in _NP_DTYPE and ready(_NP_DTYPE[d.q.dtype]))

    @staticmethod
    def forward(d: QPData, bs: BoundStructure, opts, warm):
        return bound_path_result(d, bound_kernel(d, bs, warm, opts), opts.tol)

    @staticmethod
    def adjoint(fac: KernelFactor, gz, active, lam) -> Adjoint:
        return Adjoint(*fac.adjoint(gz, active, lam))


_READY: dict = {}


def ready(dtype) -> bool:
    """Compile (or load from numba's cache) every kernel for this numpy dtype on a tiny problem;
    False, once and for all, when that fails, and the torch path is used instead."""
    r = _READY.get(dtype)  # keyed on the dtype object as given (np.dtype(...).name costs 8 µs)
    if r is not None:
        return r
    key = np.dtype(dtype).name
    if key not in _READY:
        try:
            _READY[key] = _smoke(np.dtype(dtype))
        except Exception as e:  # pragma: no cover - a broken numba install
            import warnings

            warnings.warn(f"e2eqp: the compiled QP kernel is unavailable ({type(e).__name__}: {e}); "
                          "using the torch path", RuntimeWarning, stacklevel=3)
            _READY[key] = False
    _READY[dtype] = _READY[key]
    return _READY[key]


def _smoke(dt) -> bool:
    """The serial drivers on two copies of a 2-variable box QP, checked (the parallel ones run
    the same member code; they compile on their first use, `_run`)."""
    H = np.array([[2.0, 0.5], [0.5, 1.0]], dtype=dt)
    Hinv = np.linalg.inv(H).astype(dt)
    q = np.array([[5.0, 0.3], [5.0, 0.3]], dtype=dt)
    lo, hi = np.full((2, 2), -1.0, dtype=dt), np.full((2, 2), 1.0, dtype=dt)
    s = np.full((2, 2), 1e-12, dtype=dt)
    col, coef = np.array([0, 0, 1, 1], dtype=np.int64), np.array([1.0, -1.0, 1.0, -1.0], dtype=dt)
    h = np.ones((2, 4), dtype=dt)
    b = lambda *shape: np.zeros(shape, dtype=np.bool_)
    z, lam, pres, dres = np.zeros((2, 2), dt), np.zeros((2, 4), dt), np.zeros(2, dt), np.zeros(2, dt)
    alo, ahi, held, act = b(2, 2), b(2, 2), b(2, 2), b(2, 4)
    iters, kk, idx = np.zeros(2, np.int64), np.zeros(2, np.int64), np.zeros((2, 1), np.int64)
    conv, useA, ok, L = b(2), b(2), b(2), np.zeros((2, 1, 1), dt)
    _batch.solve(H, Hinv, q, lo, hi, s, s, np.ones(2, np.bool_), b(1, 1), b(1, 1), False, 1e-12, 10,
                 10, col, coef, h, 1e-9, z, alo, ahi, iters, conv, useA, kk, idx, L, held, lam, act,
                 pres, dres, ok)
    u, v, aok = np.zeros((2, 2), dt), np.zeros((2, 4), dt), b(2)
    _batch.adjoint(H, Hinv, held, useA, kk, idx, L, act, lam, col, coef, np.ones((2, 2), dt), u, v, aok)
    # z = (−1, 0.2): z_0 on its lower bound, z_1 free (H_11 z_1 = −q_1 − H_10 z_0); for g = (1, 1):
    # u = (0, 1), and v on the lower row of z_0 = −(1 − 0.5·1) = −0.5
    return bool(ok.all() and aok.all() and abs(z[:, 0] + 1.0).max() < 1e-5 and abs(z[:, 1] - 0.2).max() < 1e-5
                and abs(u[:, 1] - 1.0).max() < 1e-5 and abs(v[:, 1] + 0.5).max() < 1e-5)
