"""The fast entry of `solve_qp` for a shared-H bound batch: one autograd node, few Python/torch calls.

A call with a shared positive-definite H (n, n), a shared bound-only G (m, n)
(`_separable.bound_rows`), h (M, m) or (m,), no E, on CPU in float32/64 with the kernels on,
is the bound-kernel path (`_bounds_kernel`: the same member code, verification and adjoint,
answers equal to rounding, `_fast_batch`), or, for a positive diagonal H, the clamp of
`_separable` in compiled code (`_fast_batch.separable`: the same numbers, one pass per member
instead of ~30 batched torch ops). What the general route spends around the kernel on such a
call (measured at the double-integrator MPC, n = 10, M = 128: ~0.15 ms of a 0.57 ms fwd+bwd)
is cut:

- validation: the shape, dtype and device checks are a few attribute reads; what depends on the
  values of H or G alone (the symmetry and finiteness checks, the diagonal test that sends a
  separable H to the clamp, H's Cholesky factor and inverse, G's bound structure) is one memo
  each, hit by comparing the bytes of a numpy view with those of the last miss (values only: an
  in-place change, also through .data, is seen); the finiteness of q and h is checked inside the
  kernel;
- the boxes, their noise margins and the warm start's variable sets are built per member inside
  the compiled driver (`_fast_batch`) from the raw h, instead of ~20 torch ops;
- one compiled call forward, one backward, each (on one thread) allocating its outputs and counting
  the members that need a look (`_fast_batch.bound_batch`, `adjoint_batch`; the parallel kernels
  write into buffers allocated here); no QPData, path choice, PathResult
  or general-path state; the backward is the layer's formulas on the adjoint (−u as it comes).

Few Python, numpy and torch calls matter here more than their warm cost says: when this box's
caches are cold (after another solver's call of a few ms, as in bench/qp.py's interleaved
timing) each torch op costs 20–50 µs and each numpy or numba call a few, against ~1 µs warm
(bench/RESULTS.md, Round 14). Hence no torch op on a memo hit, one numpy(force=True) per input,
Function's C apply without its Python wrapper, and once_differentiable's wrapper only where a
graph of the backward is asked for (create_graph, which it refuses).

Anything else declines (returns None) before any work, and the general route takes the call,
with its full validation and error messages. A call whose batch has a member that is not
verified (unsettled, an empty box, NaN or inf in q or h) is also handed over, whole, after the
kernel: the general route solves it again from scratch, so every status flag, fallback and error
is exactly its own (at the price of one wasted kernel pass on such a call).
"""

from __future__ import annotations

import numpy as np
import torch
from torch.autograd.function import once_differentiable

from e2eqp_cli.qp import _bound_batch, _fast_batch, _kernel
from e2eqp_cli.qp._bounds import _g_structure, _h_factor
from e2eqp_cli.qp._bounds_kernel import _MARGIN, _NP_DTYPE, ready
from e2eqp_cli.qp._checks import _check_finite, _check_h, value_key
from e2eqp_cli.qp._separable import _positive_diagonal
from e2eqp_cli.qp._threads import launch, serial
from e2eqp_cli.qp.solver import QPInfo


class _ValueMemo:
    """make(x) of the last tensor seen here, hit by value (`_checks.value_key`): like
    `_checks._Memo(values_only=True)` an in-place change, also through .data, is seen; unlike it,
    no torch op is called on a hit."""

    __slots__ = ("key", "value")

    def __init__(self):
        self.key, self.value = None, None

    def get(self, x, make):
        key = value_key(x)
        if key != self.key:
            self.value, self.key = make(x.detach()), key
        return self.value


_H_MEMO, _G_MEMO = _ValueMemo(), _ValueMemo()
_DENSE = torch.strided
_NO_WARM = np.zeros((1, 1), dtype=np.bool_)


def _h_entry(H):
    """(diag(H), None) for a positive diagonal H (the clamp), (H, H⁻¹) for another positive-definite
    one, as private numpy arrays; None for an H that is not symmetric, finite and positive definite
    (the general route then raises, or takes the torch path)."""
    try:
        _check_h(H)
    except ValueError:
        return None
    if _positive_diagonal(H):
        return torch.diagonal(H).clone().numpy(), None
    f = _h_factor(H)
    return None if f is None else (H.clone().numpy(), f[1].contiguous().numpy())


def _g_entry(G):
    """(col, coef) as numpy arrays for a finite bound-only G, else None."""
    try:
        _check_finite("G", G)
    except ValueError:
        return None
    gs = _g_structure(G)
    return None if gs is None else (gs[0].contiguous().numpy(), gs[1].contiguous().numpy())


def _arr(x):
    a = x.numpy(force=True)  # one call for detach + numpy: a view, no copy
    return a if a.flags.c_contiguous else np.ascontiguousarray(a)


def solve(H, q, G, h, E, b, warm, opts, return_info):
    """z (or (z, info)) of `solve_qp` through the fast entry, or None when it does not apply."""
    T = torch.Tensor
    if E is not None or b is not None or not (isinstance(q, T) and isinstance(H, T) and isinstance(G, T)
                                              and isinstance(h, T)):
        return None
    dt = q.dtype
    npd = _NP_DTYPE.get(dt)
    if (npd is None or q.dim() != 2 or H.dim() != 2 or G.dim() != 2 or not 1 <= h.dim() <= 2
            or H.dtype != dt or G.dtype != dt or h.dtype != dt
            or not (q.is_cpu and H.is_cpu and G.is_cpu and h.is_cpu)
            or not (q.layout is _DENSE and H.layout is _DENSE and G.layout is _DENSE and h.layout is _DENSE)):
        return None  # (a sparse tensor: the general route's validation names it)
    M, n = q.shape
    m = G.shape[0]
    if (M == 0 or n == 0 or m == 0 or H.shape != (n, n) or G.shape[1] != n
            or h.shape != ((M, m) if h.dim() == 2 else (m,))):
        return None
    if not (opts.kernel and opts.bounds_fast_path and _kernel.HAVE_NUMBA and ready(npd)):
        return None
    if warm is not None and not (isinstance(warm, T) and warm.dtype == torch.bool and warm.shape == (M, m)
                                 and warm.is_cpu):
        return None
    he = _H_MEMO.get(H, _h_entry)
    if he is None:
        return None
    ge = _G_MEMO.get(G, _g_entry)
    if ge is None:
        return None
    Hn, Hinvn = he
    col, coef = ge
    tol = opts.tol if dt == torch.float64 or opts.tol >= 1e-5 else 1e-5  # as `layer._forward`
    noise, cut = 100 * float(np.finfo(npd).eps), 1.0
    if noise > _MARGIN * tol:  # float32: the margins cut to a tenth of tol (`_bounds_kernel`)
        cut = _MARGIN * tol / noise
    hn = _arr(h) if h.dim() == 2 else np.broadcast_to(_arr(h), (M, m)).copy()  # writable, never a view
    qn = _arr(q)
    st = _FastState()
    st.H, st.Hinv, st.col, st.coef, st.h1 = Hn, Hinvn, col, coef, h.dim() == 1
    st.threads = k = opts.thread_count()
    one = serial(k, M)
    if Hinvn is None:  # diagonal H: the clamp (which ignores a warm start, as `_separable`)
        if one:
            st.z, st.lam, st.active, pres, dres, bad = _fast_batch.separable_batch(Hn, qn, hn, col, coef, tol)
        else:
            st.z, st.lam, st.active = np.empty((M, n), npd), np.empty((M, m), npd), np.empty((M, m), np.bool_)
            pres, dres = np.empty(M, npd), np.empty(M, npd)
            bad = launch(_fast_batch.separable_parallel, (Hn, qn, hn, col, coef, tol, st.z, st.lam,
                                                          st.active, pres, dres), k, M)
        if bad:
            return None  # an empty box or an overflow: the general route flags it
        return _finish(st, H, q, G, h, np.ones(M, np.int64), pres, dres, return_info)
    wn = _NO_WARM if warm is None else warm.contiguous().numpy()
    steps = opts.kernel_steps if opts.kernel_steps is not None else 3 * n + 20
    args = (Hn, Hinvn, qn, hn, wn, warm is not None, col, coef, noise, cut, opts.kernel_pdas_iter, steps, tol)
    if one:
        out = _fast_batch.bound_batch(*args)
    else:
        out = _fast_batch.outputs(qn, m)
        launch(_fast_batch.solve_parallel, args + out, k, M)
        out = out + (_fast_batch.count_false(out[-1]),)
    st.z, st.lam, st.active, st.held, st.useA, st.kk, st.idx, st.L, iters, pres, dres, _, bad = out
    if bad:
        return None  # a member not verified: the general route decides the whole call
    return _finish(st, H, q, G, h, iters, pres, dres, return_info)


class _FastState:
    """The forward's numpy arrays the backward reads: z, λ, the active rows, H (its diagonal d
    for the clamp, Hinv None) and H⁻¹, G's rows (col, coef), whether h is shared; for the kernel
    path also the final sets' factors (held, useA, kk, idx, L) and the thread count."""

    __slots__ = ("z", "lam", "active", "H", "Hinv", "col", "coef", "h1", "held", "useA", "kk", "idx",
                 "L", "threads")


def _finish(st, H, q, G, h, iters, pres, dres, return_info):
    """z on the autograd graph (one `_FastBound` node) when a gradient is wanted, and the info."""
    if torch.is_grad_enabled() and (q.requires_grad or h.requires_grad or H.requires_grad or G.requires_grad):
        zt = _APPLY(st, H, q, G, h)
    else:
        zt = torch.from_numpy(st.z)
    if not return_info:
        return zt
    M = st.z.shape[0]
    t = torch.from_numpy
    sep = st.Hinv is None  # every member SOLVED; the clamp has no fallback (None), the kernel path does
    # λ and the active set are copies: the backward reads st's, which the caller cannot reach
    info = QPInfo(torch.zeros(M, dtype=torch.long), t(iters), t(pres), t(dres), t(st.lam.copy()),
                  torch.zeros(M, 0, dtype=q.dtype), t(st.active.copy()), "separable" if sep else "bounds-kernel",
                  None if sep else torch.zeros(M, dtype=torch.bool))
    return zt, info


class _FastBound(torch.autograd.Function):
    """One node: forward returns the fast entry's z, backward the layer's gradients (see
    `layer.solve_qp`) on the compiled adjoint (`_bound_batch.adjoint`, or the clamp's,
    `_fast_batch.separable_adjoint`)."""

    @staticmethod
    def forward(ctx, st, H, q, G, h):
        ctx.st = st
        # a fresh tensor, not held by ctx (ctx → z → grad_fn → ctx would be a cycle, `layer`)
        out = torch.from_numpy(st.z)
        ctx.save_for_backward(out.detach())  # an alias of z with its version counter: `saved_z`
        return out

    @staticmethod
    def backward(ctx, gz):
        if torch.is_grad_enabled():  # create_graph=True: a second derivative is refused (below)
            return _backward_once(ctx, gz)
        return _backward(ctx, gz)


def _backward(ctx, gz):
    """`_FastBound.backward` with grad mode off (the engine's default, without create_graph)."""
    st = ctx.st
    g = _arr(gz)
    M, n = g.shape
    need = ctx.needs_input_grad
    z = _arr(saved_z(ctx)) if need[1] or need[3] else st.z
    lam = st.lam
    ok = None
    if serial(st.threads, M):
        if st.Hinv is None:
            nu, v, bad = _fast_batch.separable_adjoint_batch(st.H, st.active, lam, st.col, st.coef, g)
        else:
            nu, v, ok, bad = _fast_batch.adjoint_batch(st.H, st.Hinv, st.held, st.useA, st.kk, st.idx,
                                                       st.L, st.active, lam, st.col, st.coef, g)
    else:
        nu, v = np.empty((M, n), g.dtype), np.empty((M, st.col.shape[0]), g.dtype)
        if st.Hinv is None:
            launch(_fast_batch.separable_adjoint_parallel, (st.H, st.active, lam, st.col, st.coef, g, nu, v),
                   st.threads, M)
        else:
            ok = np.empty(M, np.bool_)
            launch(_bound_batch.adjoint_parallel, (st.H, st.Hinv, st.held, st.useA, st.kk, st.idx, st.L,
                                                   st.active, lam, st.col, st.coef, g, nu, v, ok), st.threads, M)
        bad = _fast_batch.negate(nu, v) + (0 if ok is None else _fast_batch.count_false(ok))
    # nu = −u: the gradient in q as it is
    if bad:  # a member whose set's factor failed (or overflowed) contributes exactly zero
        keep = np.isfinite(nu).all(1) & np.isfinite(v).all(1)
        keep = (keep if ok is None else ok & keep)[:, None]
        nu, v = np.where(keep, nu, 0.0), np.where(keep, v, 0.0)
        z, lam = np.where(keep, z, 0.0), np.where(keep, lam, 0.0)
    t = torch.from_numpy
    gH = gq = gG = gh = None
    if need[1]:
        uz = t(nu).T @ t(z)
        gH = 0.5 * (uz + uz.T)
    if need[2]:
        gq = t(nu)
    if need[3]:
        gG = t(lam).T @ t(nu) - t(v).T @ t(z)
    if need[4]:
        gh = t(v.sum(0)) if st.h1 else t(v)
    return None, gH, gq, gG, gh


_backward_once = once_differentiable(_backward)  # a second derivative raises, as torch documents


def saved_z(ctx):
    """The z a gradient in H, G or E reads, from the node's one saved tensor: an alias of the
    returned z with its version counter, so torch raises its in-place error if z was changed
    since the forward (and under a saved-tensor hook that copies, the copy is the one read). The
    alias, not the returned tensor itself: a hook that packs a tensor as itself (save_on_cpu() on
    CPU) would hold the output with its grad_fn, a cycle through the node that gc cannot free."""
    return ctx.saved_tensors[0]


def node_apply(cls):
    """cls.apply (an autograd Function without setup_context) without its Python wrapper, which is
    half its cost when caches are cold: the C apply on the unwrapped tensors, as that wrapper does
    when no functorch transform is active; cls.apply itself under a transform, or always where
    this torch lacks the pieces."""
    unwrap = getattr(getattr(torch, "_functorch", None) and torch._functorch.utils, "unwrap_dead_wrappers", None)
    active = getattr(torch._C, "_are_functorch_transforms_active", None)
    if unwrap is None or active is None:
        return cls.apply
    c_apply = super(torch.autograd.Function, cls).apply

    def apply(st, *tensors):
        return cls.apply(st, *tensors) if active() else c_apply(st, *unwrap(tensors))

    return apply


_APPLY = node_apply(_FastBound)
