"""The fused entry of `solve_qp` for a shared H, G, E batch with general rows: one autograd node.

A CPU call with H, G and E all shared (2-D), float32/64, kernels on, that the general route
would hand to the compiled dual method (`_dual.DualKernelPath`) comes here first. It runs the
same kernel on the same inputs (`_dual.kernel_solve`), so the answer, the info and the gradients
are those of the general route; what that route spends around the kernel is cut (measured at
the random dense QP (10, 20, 2), M = 128: about a third of a warm fwd+bwd):

- validation and the path choice are decided once per value of (H, G, E) (`_Decision`: the
  bytes of a numpy view of each against those of the entries kept, `_checks.value_key`: no
  torch op on a hit): H symmetric and finite, G and E finite, not a bound-only
  G without E (a bound path's), not an E the layer eliminates through untouched variables
  (`_eliminate.plan_for`), not a float64 E-problem whose H is ill-conditioned enough for
  `_refine`, and H positive definite (the factor `_dual._Factor`, kept with the decision);
- no QPData, PathResult, QPInfo unless asked for, or general-path state; one kernel call
  forward, one backward (`_dual.DualFactor.adjoint_np`), then the layer's formulas; Function's C
  apply without its Python wrapper, once_differentiable's only under create_graph (`_fast`).

Anything else declines (returns None) before any work, and the general route takes the call
with its full validation and error messages: also NaN or inf in q, h or b (checked before the
kernel: an infinite h can leave a member that verifies). A member whose infeasibility the kernel
certifies (`_dual_cert`) is PRIMAL_INFEASIBLE here, with a zero gradient, as the general route
would leave it. A batch with a member the kernel does not verify or certify (degenerate, the step
limit, an uncertified infeasibility) goes to the general route with this kernel pass (`Handover`:
`_dual.Solved` as its path), which hands those members to the torch path as it does its own, so
every status flag, fallback and error is its own, without a second kernel pass.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch.autograd.function import once_differentiable

from e2eqp_cli.qp import _dual, _eliminate, _fast_batch, _kernel, _refine
from e2eqp_cli.qp._bounds import _g_structure
from e2eqp_cli.qp._checks import _check_finite, _check_h, value_key
from e2eqp_cli.qp._fast import node_apply, saved_z
from e2eqp_cli.qp.solver import PRIMAL_INFEASIBLE, SOLVED, QPInfo

_FLOATS = (torch.float64, torch.float32)


def _decide(H, G, E, eliminate: bool):
    """The `_dual._Factor` of (H, G, E) when the general route would take the compiled dual
    path with it, else None (then the general route decides, and raises where it must)."""
    try:
        _check_h(H)
        if G is not None:
            _check_finite("G", G)
        if E is not None:
            _check_finite("E", E)
    except ValueError:
        return None
    if E is None and _g_structure(G) is not None:
        return None  # bound-only G: a bound path's (or the clamp's)
    if E is not None:
        if eliminate and _eliminate.plan_for(E, G) is not None:
            return None  # the layer's elimination through untouched variables
        if H.dtype == torch.float64 and _refine._COND_MEMO.get(H, _refine._cond) > _refine.REFINE_COND:
            return None  # `_refine` polishes this one
    f = _dual._Factor(H, G, E)
    return f if f.ok else None


class _Decision:
    """`_decide` for the last few values of (H, G, E) seen (most recent first), reused while calls
    pass the same values (a rollout). More than one: a call the layer eliminates (declined here)
    solves its reduced problem through `solve_qp` again, so a rollout alternates two (H, G, E);
    one entry rebuilt the reduced problem's factor on every call. The keys are the values' bytes,
    so an in-place change is always seen; the list is replaced whole, never edited in place."""

    SIZE = 4

    def __init__(self):
        self.entries = ()  # ((H, G, E value keys, eliminate), decision), most recent first

    def get(self, H, G, E, eliminate: bool):
        key = (value_key(H), value_key(G), value_key(E), eliminate)
        entries = self.entries
        for i, (k, value) in enumerate(entries):
            if k == key:
                if i:
                    self.entries = (entries[i],) + entries[:i] + entries[i + 1:]
                return value
        value = _decide(*(None if x is None else x.detach() for x in (H, G, E)), eliminate)
        self.entries = ((key, value),) + entries[:self.SIZE - 1]
        return value


_DECISION = _Decision()


def _rows(A, rhs, M, n, dt):
    """The row count of a shared (r, n) A with rhs (M, r) or (r,), else None (0 when both None)."""
    T = torch.Tensor
    if A is None and rhs is None:
        return 0
    if not (isinstance(A, T) and isinstance(rhs, T)) or A.dim() != 2 or A.dtype != dt or rhs.dtype != dt:
        return None
    r = A.shape[0]
    if r == 0 or A.shape[1] != n or not (A.is_cpu and rhs.is_cpu) or A.layout is not torch.strided \
            or rhs.layout is not torch.strided:
        return None
    return r if rhs.shape == (M, r) or rhs.shape == (r,) else None


def solve(H, q, G, h, E, b, warm, opts, return_info):
    """z (or (z, info)) of `solve_qp` through the fused dual entry, or None when it does not apply."""
    T = torch.Tensor
    if not (isinstance(q, T) and isinstance(H, T)) or (G is None and E is None):
        return None
    dt = q.dtype
    if (dt not in _FLOATS or q.dim() != 2 or H.dim() != 2 or H.dtype != dt or not (q.is_cpu and H.is_cpu)
            or q.layout is not torch.strided or H.layout is not torch.strided):
        return None
    M, n = q.shape
    if M == 0 or n == 0 or H.shape != (n, n):
        return None
    m, p = _rows(G, h, M, n, dt), _rows(E, b, M, n, dt)
    if m is None or p is None or p > n:
        return None
    if not (opts.kernel and _kernel.HAVE_NUMBA and _dual.ready()):
        return None
    if warm is not None and not (isinstance(warm, T) and warm.dtype == torch.bool and warm.shape == (M, m)
                                 and warm.is_cpu):
        return None
    f = _DECISION.get(H, G, E, opts.eliminate)
    if f is None:
        return None
    tol = opts.tol if dt == torch.float64 or opts.tol >= 1e-5 else 1e-5  # as `layer._forward`
    steps = _dual.step_limit(m, p, opts)
    wn = np.ascontiguousarray(warm.numpy()) if warm is not None and m else None
    threads = opts.thread_count()
    qn, hn, bn = _dual._np64(q, M, n), _dual._np64(h, M, m), _dual._np64(b, M, p)
    if not _fast_batch.sums_finite(qn, hn, bn):
        return None  # NaN or inf (or an overflow of the sum): the general route checks and raises
    outs = _dual.kernel_solve(f, qn, hn, bn, wn, tol, steps, dt == torch.float32, threads, opts.kernel_pdas_iter,
                              opts.dual_bound)
    z, lam, active, status, its, pres, dres, factors = outs
    failed = None
    if _fast_batch.unverified(status, pres, dres, z, tol):
        failed = _certified_only(status, pres, dres, z, tol)
        if failed is None:  # a member not verified: the general route takes the call with this kernel pass
            return Handover((_dual.Solved, _dual.path_result(_dual.kernel_result(f, outs, dt, tol), threads)))
    st = _DualState()
    st.failed = failed
    st.fac, st.threads = _dual.DualFactor(f, factors, dt), threads
    t = torch.from_numpy
    st.z, st.lam = t(z), t(lam)
    if dt != torch.float64:
        st.z, st.lam = st.z.to(dt), st.lam.to(dt)
    st.active, st.m, st.h1, st.b1 = t(active), m, h is not None and h.dim() == 1, b is not None and b.dim() == 1
    tensors = (H, q, G, h, E, b)
    if torch.is_grad_enabled() and any(x is not None and x.requires_grad for x in tensors):
        zt = _APPLY(st, *tensors)
    else:
        zt = st.z.detach()  # not a view (an in-place change of it is the caller's)
    if not return_info:
        return zt
    c = (lambda x: t(x)) if dt == torch.float64 else (lambda x: t(x).to(dt))
    # λ, ν and the active set are copies: the backward reads st's, which the caller cannot reach
    status = torch.zeros(M, dtype=torch.long) if failed is None else t(np.where(failed, PRIMAL_INFEASIBLE, SOLVED))
    info = QPInfo(status, t(its) + 1, c(pres), c(dres), st.lam[:, :m].clone(), st.lam[:, m:].clone(),
                  st.active.clone(), "dual-kernel", torch.zeros(M, dtype=torch.bool))
    return zt, info


def _certified_only(status, pres, dres, z, tol):
    """The members whose infeasibility the kernel certified (`_dual_cert`: PRIMAL_INFEASIBLE, final)
    as a bool array, when every other member is verified; else None (the general route decides)."""
    cert = status == _dual.K.INFEASIBLE
    ok = (status == _dual.K.OK) & (pres <= tol) & (dres <= tol) & np.isfinite(z).all(1)
    return cert if bool((ok | cert).all()) else None


class Handover(NamedTuple):
    """A call for the general route with the kernel pass already made: `chosen` is the (path,
    structure) pair `layer._forward` uses instead of `paths.choose` (`_dual.Solved`)."""

    chosen: tuple


class _DualState:
    """The forward's answer the backward reads: z, [λ ν], the active rows, the final factors, m,
    whether h and b are shared, the thread count, the members certified infeasible (bool numpy, or
    None: none), which get a zero gradient."""

    __slots__ = ("fac", "threads", "z", "lam", "active", "m", "h1", "b1", "failed")


class _FastDual(torch.autograd.Function):
    """One node: forward returns the kernel's z, backward the layer's gradients (`layer.solve_qp`)
    on the compiled adjoint (`_dual.DualFactor.adjoint_np`)."""

    @staticmethod
    def forward(ctx, st, H, q, G, h, E, b):
        ctx.st = st
        # a fresh alias, not held by ctx (ctx → z → grad_fn → ctx would be a cycle, `layer`), and not
        # a view (an in-place change is torch's to track, not forbidden)
        ctx.save_for_backward(st.z)  # shares the returned alias's version counter: `_fast.saved_z`
        return st.z.detach()

    @staticmethod
    def backward(ctx, gz):
        if torch.is_grad_enabled():  # create_graph=True: a second derivative is refused
            return _backward_once(ctx, gz)
        return _backward(ctx, gz)


def _backward(ctx, gz):
    """`_FastDual.backward` with grad mode off (the engine's default, without create_graph)."""
    st = ctx.st
    nu, v = st.fac.adjoint_np(gz, st.active, st.threads)
    bad = _fast_batch.negate(nu, v)  # nu = −u, the gradient in q as it is; members not finite
    t = torch.from_numpy
    nu, v = t(nu), t(v)
    if st.fac.dtype != torch.float64:  # a finite float64 value can overflow float32: check after
        nu, v = nu.to(st.fac.dtype), v.to(st.fac.dtype)
        bad = bad or not bool(torch.isfinite(nu).all() and torch.isfinite(v).all())
    need = ctx.needs_input_grad
    z = saved_z(ctx) if need[1] or need[3] or need[5] else st.z
    lam, m = st.lam, st.m
    if bad or st.failed is not None:  # a member certified infeasible, or whose adjoint overflowed,
        # contributes exactly zero (as the layer)
        keep = torch.isfinite(nu).all(-1) & torch.isfinite(v).all(-1)
        keep = (keep if st.failed is None else keep & ~t(st.failed))[:, None]
        nu, v = torch.where(keep, nu, 0.0), torch.where(keep, v, 0.0)
        z, lam = torch.where(keep, z, 0.0), torch.where(keep, lam, 0.0)
    gH = gq = gG = gh = gE = gb = None
    if need[1]:
        uz = nu.T @ z
        gH = 0.5 * (uz + uz.T)
    if need[2]:
        gq = nu
    vG, vE = v[:, :m], v[:, m:]
    if need[3]:
        gG = lam[:, :m].T @ nu - vG.T @ z
    if need[4]:
        gh = vG.sum(0) if st.h1 else vG
    if need[5]:
        gE = lam[:, m:].T @ nu - vE.T @ z
    if need[6]:
        gb = vE.sum(0) if st.b1 else vE
    return None, gH, gq, gG, gh, gE, gb


_backward_once = once_differentiable(_backward)  # a second derivative raises, as torch documents
_APPLY = node_apply(_FastDual)
