"""The bound-only path in compiled code (`_kernel`, numba): CPU, shared positive-definite H.

Same method and same verification as the torch iteration of `_bounds` (PDAS, then a monotone
primal active-set method for the members PDAS does not settle); the per-member factors of the
final sets stay in numpy arrays for the adjoint (`KernelFactor`).
"""

from __future__ import annotations

import numpy as np
import torch

from e2eqp_cli.qp import _kernel
from e2eqp_cli.qp._bound_factor import BoundFactor
from e2eqp_cli.qp._bounds import BoundResult, BoundStructure, BoundTorchPath, bound_path_result
from e2eqp_cli.qp._checks import QPData

_NP_DTYPE = {torch.float64: np.float64, torch.float32: np.float32}


class KernelFactor(BoundFactor):
    """The per-member factors written by the compiled kernel (`_kernel`), same interface."""

    def __init__(self, bs: BoundStructure, H, Hn, Hinvn, held, useA, kk, idx, L, M):
        super().__init__(bs, H, bs.Hinv, bs.X2, held, M)
        self.useA, self.kk, self.idx, self.L = useA, kk, idx, L
        self.Hn, self.Hinvn = Hn, Hinvn  # numpy views of H and H⁻¹

    def solve(self, r, zb):
        out = torch.empty(r.shape, dtype=r.dtype, device="cpu")
        _kernel.solve_sets(self.Hn, self.Hinvn, self.held.contiguous().numpy(), self.useA.numpy(),
                           self.kk.numpy(), self.idx.numpy(), self.L.numpy(),
                           r.detach().contiguous().numpy(), zb.detach().contiguous().numpy(),
                           out.numpy())
        return out

    def refactor(self, held):
        diff = (held != self.held).any(-1)
        if bool(diff.any()):
            held = held.contiguous()
            rows = torch.nonzero(diff).squeeze(1)
            _kernel.refactor(self.Hn, self.Hinvn, held.numpy(), rows.numpy(), self.useA.numpy(),
                             self.kk.numpy(), self.idx.numpy(), self.L.numpy())
            self.held = held


def bound_kernel(d: QPData, bs: BoundStructure, warm, opts) -> BoundResult:
    """The bound-only iteration in the compiled kernel (CPU, shared positive-definite H): PDAS for
    opts.kernel_pdas_iter iterations, then the monotone primal active-set method
    (opts.kernel_steps set solves at most, default 3n + 20) for members PDAS did not settle;
    members neither settles take the general path."""
    M, n = d.M, d.n
    tol = opts.tol
    pas_iter = opts.kernel_steps if opts.kernel_steps is not None else 3 * n + 20
    dt = d.q.dtype
    k = max(n // 2, 1)  # every factor is at most ⌊n/2⌋ × ⌊n/2⌋ (see `_kernel`)
    cpu = torch.device("cpu")  # explicit: a default-device context must not move the buffers
    z = torch.empty(M, n, dtype=dt, device=cpu)
    a_lo = torch.empty(M, n, dtype=torch.bool, device=cpu)
    a_hi = torch.empty(M, n, dtype=torch.bool, device=cpu)
    iters = torch.zeros(M, dtype=torch.long, device=cpu)
    conv = torch.zeros(M, dtype=torch.bool, device=cpu)
    useA = torch.zeros(M, dtype=torch.bool, device=cpu)
    kk = torch.zeros(M, dtype=torch.long, device=cpu)
    idx = torch.zeros(M, k, dtype=torch.long, device=cpu)
    L = torch.zeros(M, k, k, dtype=dt, device=cpu)
    if warm is not None:
        wlo, whi = (x.contiguous().numpy() for x in bs.vars_from_rows(warm, n))
    else:
        wlo = whi = np.zeros((1, 1), dtype=np.bool_)
    np_ = lambda x: x.detach().contiguous().numpy()
    Hn, Hinvn, qn, eln = np_(d.H), np_(bs.Hinv), np_(d.q), np_(bs.eligible)
    _kernel.bound_forward(Hn, Hinvn, qn, np_(bs.lo), np_(bs.hi),
                          np_(bs.lo_s), np_(bs.hi_s), eln, wlo, whi, warm is not None,
                          100 * torch.finfo(dt).eps, opts.kernel_pdas_iter, pas_iter, z.numpy(),
                          a_lo.numpy(), a_hi.numpy(),
                          iters.numpy(), conv.numpy(), useA.numpy(), kk.numpy(), idx.numpy(), L.numpy())
    fac = KernelFactor(bs, d.H, Hn, Hinvn, a_lo | a_hi, useA, kk, idx, L, M)
    mr = bs.col.shape[0]
    lam = torch.empty(M, mr, dtype=dt, device=cpu)
    active = torch.empty(M, mr, dtype=torch.bool, device=cpu)
    pres, dres = torch.empty(M, dtype=dt, device=cpu), torch.empty(M, dtype=dt, device=cpu)
    ok = torch.empty(M, dtype=torch.bool, device=cpu)
    _kernel.bound_verify(Hn, qn, z.numpy(), a_lo.numpy(), a_hi.numpy(), np_(bs.col),
                         np_(bs.coef), np_(d.h), eln, conv.numpy(), tol, lam.numpy(),
                         active.numpy(), pres.numpy(), dres.numpy(), ok.numpy())
    fac.weak_included = True  # `active` already holds the weakly active rows
    return BoundResult(z, lam, active, iters, ok, fac, (pres, dres))


class BoundKernelPath(BoundTorchPath):
    """The bound-only path in the compiled kernel: taken instead of `BoundTorchPath` for a CPU
    batch with a shared positive-definite H in float32/64 when the kernels are on and compile.
    Unverified members fall back to the general path; the adjoint is BoundTorchPath's (with the
    kernel's factors)."""

    name = "bounds-kernel"

    @staticmethod
    def accepts(d: QPData, bs: BoundStructure, opts) -> bool:
        """Whether a batch with bound structure `bs` takes the kernel (else the torch iteration)."""
        return bool(opts.kernel and _kernel.HAVE_NUMBA and bs.Hinv is not None and d.q.device.type == "cpu"
                    and d.q.dtype in _NP_DTYPE and ready(_NP_DTYPE[d.q.dtype]))

    @staticmethod
    def forward(d: QPData, bs: BoundStructure, opts, warm):
        return bound_path_result(d, bound_kernel(d, bs, warm, opts), opts.tol)


_READY: dict = {}


def ready(dtype) -> bool:
    """Compile (or load from numba's cache) every kernel for this numpy dtype on a tiny problem;
    False, once and for all, when that fails, and the torch path is used instead."""
    key = np.dtype(dtype).name
    if key not in _READY:
        try:
            _READY[key] = _smoke(np.dtype(dtype))
        except Exception as e:  # pragma: no cover - a broken numba install
            import warnings

            warnings.warn(f"e2eqp: the compiled QP kernel is unavailable ({type(e).__name__}: {e}); "
                          "using the torch path", RuntimeWarning, stacklevel=3)
            _READY[key] = False
    return _READY[key]


def _smoke(dt) -> bool:
    H = np.array([[2.0, 0.5], [0.5, 1.0]], dtype=dt)
    Hinv = np.linalg.inv(H).astype(dt)
    q = np.array([[5.0, 0.3]], dtype=dt)
    lo, hi = np.full((1, 2), -1.0, dtype=dt), np.full((1, 2), 1.0, dtype=dt)
    s = np.full((1, 2), 1e-12, dtype=dt)
    b1, b2 = np.ones(1, dtype=np.bool_), np.zeros((1, 1), dtype=np.bool_)
    z = np.zeros((1, 2), dtype=dt)
    alo, ahi = np.zeros((1, 2), dtype=np.bool_), np.zeros((1, 2), dtype=np.bool_)
    iters, conv = np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.bool_)
    useA, kk = np.zeros(1, dtype=np.bool_), np.zeros(1, dtype=np.int64)
    idx, L = np.zeros((1, 1), dtype=np.int64), np.zeros((1, 1, 1), dtype=dt)
    _kernel.bound_forward(H, Hinv, q, lo, hi, s, s, b1, b2, b2, False, 1e-12, 10, 10, z, alo, ahi, iters,
                  conv, useA, kk, idx, L)
    col, coef = np.array([0, 0, 1, 1], dtype=np.int64), np.array([1.0, -1.0, 1.0, -1.0], dtype=dt)
    h = np.ones((1, 4), dtype=dt)
    lam, act = np.zeros((1, 4), dtype=dt), np.zeros((1, 4), dtype=np.bool_)
    pres, dres, ok = np.zeros(1, dtype=dt), np.zeros(1, dtype=dt), np.zeros(1, dtype=np.bool_)
    _kernel.bound_verify(H, q, z, alo, ahi, col, coef, h, b1, conv, 1e-9, lam, act, pres, dres, ok)
    held = alo | ahi
    _kernel.refactor(H, Hinv, held, np.zeros(1, dtype=np.int64), useA, kk, idx, L)
    out = np.zeros((1, 2), dtype=dt)
    _kernel.solve_sets(H, Hinv, held, useA, kk, idx, L, -q, np.zeros((1, 2), dtype=dt), out)
    # z = (−1, 0.2): z_0 on its lower bound, z_1 free (H_11 z_1 = −q_1 − H_10 z_0)
    return bool(ok[0]) and abs(float(z[0, 0]) + 1.0) < 1e-5 and abs(float(z[0, 1]) - 0.2) < 1e-5
