"""`solve_qp`: the differentiable batched QP layer (one autograd node per call)."""

from __future__ import annotations

import math
import os

import torch
from torch.autograd.function import once_differentiable

from e2eqp_cli.qp import _eliminate, _fast, _fast_dual, _refine, _scope
from e2eqp_cli.qp._checks import QPData, validate
from e2eqp_cli.qp._general import GeneralPath
from e2eqp_cli.qp.options import SolverOptions
from e2eqp_cli.qp.paths import choose
from e2eqp_cli.qp.solver import (
    DUAL_INFEASIBLE,
    MAX_ITER,
    PRIMAL_INFEASIBLE,
    SOLVED,
    QPInfo,
    residuals,
)


class _State:
    """What the backward pass needs from the forward pass: the batch, the final (z, λ, ν, active
    set), the path and its state, and the members handed to the general path (idx, its state)."""

    __slots__ = ("d", "z", "lam", "nu", "active", "solved", "all_solved", "path", "state", "rest")


def _forward(d: QPData, opts: SolverOptions, warm, chosen=None):
    """One path for the batch (`paths.choose`, or `chosen`: a (path, structure) decided before),
    its unverified members through the general path."""
    if d.q.dtype != torch.float64 and opts.tol < 1e-5:
        opts = opts.replace(tol=1e-5)
    path, structure = chosen if chosen is not None else choose(d, opts)
    r = path.forward(d, structure, opts, warm)
    z, lam, nu, active, iters, status = r.z, r.lam, r.nu, r.active, r.iters, r.status
    res, rest, fallback, failed = r.residuals, None, None, True
    if path.fallback:
        # unverified or degenerate: the torch path decides; an infeasibility a kernel certified is final
        fallback = (status != SOLVED) & (status != PRIMAL_INFEASIBLE)
        failed = bool((status != SOLVED).any())
        if bool(fallback.any()):
            idx = torch.nonzero(fallback).squeeze(1)
            sub = d.subset(idx)
            g = GeneralPath.forward(sub, None, opts, None if warm is None else warm[idx])
            z[idx], lam[idx], nu[idx], active[idx], status[idx] = g.z, g.lam, g.nu, g.active, g.status
            iters[idx] = iters[idx] + g.iters
            rest, res = (idx, g.state), None
    if path.name != "separable" and _refine.needs_refinement(d):
        z, lam, nu = _refine.refine(d, z, lam, nu, active, status == SOLVED, opts.tol)
        res = None
    pres, dres = residuals(d, z, lam, nu) if res is None else res
    # λ, ν and the active set are copies: the backward reads st's, which the caller cannot reach
    info = QPInfo(status, iters, pres, dres, lam.clone(), nu.clone(), active.clone(), path.name, fallback)
    st = _State()
    st.d, st.path, st.state, st.rest = d, path, r.state, rest
    st.z, st.lam, st.nu, st.active, st.solved = z, lam, nu, active, status == SOLVED
    st.all_solved = not failed or bool(st.solved.all())  # no member handed over: all solved
    return z, info, st


def _all_finite(x) -> bool:
    """Whether every entry of x is finite: a finite sum says so at once (a NaN or inf entry makes
    the sum NaN or inf); a non-finite sum (an entry, or an overflow) takes the entrywise check."""
    return math.isfinite(float(x.sum())) or bool(torch.isfinite(x).all())


def _adjoint(st: _State, gz):
    """[u; v] = K⁻¹ [gz; 0] for the KKT matrix K of the final active set, and where it is valid."""
    u, v, ok = st.path.adjoint(st.state, gz, st.active, st.lam)
    if st.rest is not None:
        idx, gstate = st.rest
        u2, v2, ok2 = GeneralPath.adjoint(gstate, gz[idx], st.active[idx], st.lam[idx])
        u, v, ok = u.clone(), v.clone(), ok.clone()
        u[idx], v[idx], ok[idx] = u2, v2, ok2
    return u, v, ok


class _QPFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, box, H, q, G, h, E, b):
        d, opts, warm, chosen = box["args"]
        z, info, st = _forward(d, opts, warm, chosen)
        box["info"] = info
        ctx.st = st
        ctx.shapes = tuple(None if x is None else x.shape for x in (H, q, G, h, E, b))
        ctx.mark_non_differentiable()
        # a fresh alias: autograd gives the *returned* object our grad_fn; if ctx.st held that same
        # object, node → ctx → st → z → node would be a cycle through C++ that Python's gc
        # cannot break (measured: ~300 MB leaked per DeePC training run in one process); not a view
        # (an in-place change is torch's to track, not forbidden)
        ctx.save_for_backward(z)  # shares the returned alias's version counter: `_fast.saved_z`
        return z.detach()

    @staticmethod
    @once_differentiable
    def backward(ctx, gz):
        st = ctx.st
        d = st.d
        gH = gq = gG = gh = gE = gb = None
        if gz is None:
            return (None,) * 7
        u, v, ok = _adjoint(st, gz.contiguous())
        need = ctx.needs_input_grad
        z = _fast.saved_z(ctx) if need[1] or need[3] or need[5] else st.z
        lam, nu = st.lam, st.nu
        if not (st.all_solved and bool(ok.all()) and _all_finite(u) and _all_finite(v)):
            keep = st.solved & ok & torch.isfinite(u).all(-1) & torch.isfinite(v).all(-1)
        else:
            keep = None  # every member kept: no masking
        if keep is not None and not bool(keep.all()):
            # a failed member contributes exactly zero, also to a shared H, G or E (its u, v, z,
            # λ may hold NaN or inf: masked by selection, since NaN·0 is NaN)
            keep = keep[:, None]
            u, v, z = torch.where(keep, u, 0.0), torch.where(keep, v, 0.0), torch.where(keep, z, 0.0)
            lam, nu = torch.where(keep, lam, 0.0), torch.where(keep, nu, 0.0)
        sH, sq, sG, sh, sE, sb = ctx.shapes
        if need[1]:
            if len(sH) == 2:
                uz = u.T @ z
                gH = -0.5 * (uz + uz.T)
            else:
                uz = u.unsqueeze(-1) * z.unsqueeze(-2)
                gH = -0.5 * (uz + uz.transpose(-1, -2))
        if need[2]:
            gq = -u
        m = d.m
        vG, vE = v[:, :m], v[:, m:]
        if need[3] and d.G is not None:
            gG = -(lam.T @ u + vG.T @ z) if len(sG) == 2 else -(lam.unsqueeze(-1) * u.unsqueeze(-2) + vG.unsqueeze(-1) * z.unsqueeze(-2))
        if need[4] and d.G is not None:
            gh = vG.sum(0) if len(sh) == 1 else vG
        if need[5] and d.E is not None:
            gE = -(nu.T @ u + vE.T @ z) if len(sE) == 2 else -(nu.unsqueeze(-1) * u.unsqueeze(-2) + vE.unsqueeze(-1) * z.unsqueeze(-2))
        if need[6] and d.E is not None:
            gb = vE.sum(0) if len(sb) == 1 else vE
        # a constraint block given with zero rows gets a zero gradient of its own shape
        if need[3] and gG is None and sG is not None:
            gG = torch.zeros(sG, dtype=gz.dtype, device=gz.device)
        if need[4] and gh is None and sh is not None:
            gh = torch.zeros(sh, dtype=gz.dtype, device=gz.device)
        if need[5] and gE is None and sE is not None:
            gE = torch.zeros(sE, dtype=gz.dtype, device=gz.device)
        if need[6] and gb is None and sb is not None:
            gb = torch.zeros(sb, dtype=gz.dtype, device=gz.device)
        return None, gH, gq, gG, gh, gE, gb


def solve_qp(H, q, G=None, h=None, E=None, b=None, *, tol=None, max_iter=None, warm_start=None,
             return_info=False, options: SolverOptions | None = None):
    r"""Solve a batch of convex QPs and differentiate through the solutions.

    For every batch member i = 1..M::

        z_i* = argmin_z  ½ zᵀ H_i z + q_iᵀ z   s.t.   G_i z ≤ h_i,   E_i z = b_i

    with KKT conditions  H z + q + Gᵀλ + Eᵀν = 0,  Gz ≤ h,  Ez = b,  λ ≥ 0,  λ ∘ (h − Gz) = 0.

    Forward: a shared, full-rank E is first eliminated through variables that no inequality
    touches (z = Z y + Y b; the sparse MPC form becomes the condensed one, see `_eliminate`).
    Separable problems (diagonal H, bound-only G, no E) are a clamp; bound-only G with a
    positive-definite H takes a primal active-set fast path (on CPU with a shared H, a compiled
    kernel: `_kernel`); general constraints with H, G and E all shared and H positive definite
    take, on CPU, a compiled dual active-set method (Goldfarb–Idnani, `_dual`), whose
    unverified members continue below (``SolverOptions(kernel=False)`` or ``E2EQP_KERNEL=torch``
    switches both kernels off); otherwise a primal–dual
    active-set iteration (exact KKT solves on a guessed active set, first guess ``warm_start``
    or the empty set, Schur complement over the active rows only) whose answer is verified,
    with a batched Mehrotra interior-point method as fallback for unverified members, polished
    by an exact solve on its active set. A positive-definite H shared by the batch is factored
    once per call. On CPU, a shared H with a shared bound-only G (kernels on) takes one fused
    entry first (`_fast`: the compiled bound kernel or clamp, one autograd node, H's and G's
    checks and factors memoized by value); a batch it does not verify comes here whole. A shared H, G, E
    batch with general rows that would take the compiled dual path takes its fused entry
    likewise (`_fast_dual`).
    float32 input on that general torch path (CUDA, a batched H, kernels off) is solved in
    float64 and rounded: z and the gradients come back in float32, at float32 accuracy.

    Backward (one autograd node per call): implicit differentiation of the KKT conditions at
    the solution (OptNet), i.e. of the equality-constrained KKT system on the final active set
    A. With [u; v] = K_A⁻¹ [∂L/∂z; 0]: ∂L/∂q = −u, ∂L/∂H = −½(uzᵀ + zuᵀ), ∂L/∂G_A = −(λuᵀ + v zᵀ),
    ∂L/∂h_A = v, and likewise for (E, ν, b); rows outside A get λ = v = 0. A shared unbatched
    H, G, E, h or b receives the sum over the batch.

    Weakly active constraints (G_j z = h_j with λ_j = 0, detected within 10·tol relative)
    are treated as active: the gradient holds them at equality. This is one element of the
    generalized (Clarke) Jacobian, the derivative for perturbations that keep them binding;
    for the projection QP it gives ∂relu(v)/∂v = 0 at v = 0, torch's relu convention. A
    variable held by both of its bounds (a box narrower than the tolerance) is held by the one
    with the larger multiplier, the bound the solution rests on.

    Args:
        H: (n, n) shared or (M, n, n), symmetric positive semidefinite.
        q: (M, n).
        G: (m, n) shared or (M, m, n), or None (no inequalities).
        h: (M, m) or (m,) shared; required with G.
        E: (p, n) shared or (M, p, n), or None (no equalities).
        b: (M, p) or (p,) shared; required with E.
        tol: relative tolerance on the KKT residuals (float32 uses at least 1e-5); overrides
            ``options.tol`` (default 1e-9).
        max_iter: iteration limit of the interior-point fallback; overrides
            ``options.max_iter`` (default 50).
        warm_start: (M, m) bool, a guessed active set (e.g. the previous call's
            ``info.active``); verified, never trusted.
        return_info: also return a :class:`QPInfo`.
        options: a :class:`SolverOptions` (paths, limits, kernels, threads); default options
            when None.

    Returns:
        z: (M, n) solutions, or (z, info) with ``return_info=True``. Members whose status is not
        SOLVED hold the last iterate and receive a zero gradient; nothing raises inside a batch.

    Raises:
        ShapeError: malformed shapes, dtypes or devices (the message names the argument, the
            expected and the received shape).
        ValueError: non-symmetric H, NaN or inf in any input, bad tol or max_iter.

    An empty batch (q of shape (0, n)) returns an empty (0, n) z (and an empty info).
    """
    opts = options if options is not None else _default_options()
    if not isinstance(opts, SolverOptions):
        raise TypeError(f"options: expected a SolverOptions, got {type(opts).__name__}")
    if tol is not None or max_iter is not None:
        opts = opts.replace(**{k: v for k, v in (("tol", tol), ("max_iter", max_iter)) if v is not None})
    fast = _fast.solve(H, q, G, h, E, b, warm_start, opts, return_info)  # a shared-H bound batch
    chosen = None
    if fast is None:  # a shared H, G, E batch with general rows
        fast = _fast_dual.solve(H, q, G, h, E, b, warm_start, opts, return_info)
        if isinstance(fast, _fast_dual.Handover):  # its kernel pass, with members it did not verify
            chosen, fast = fast.chosen, None
    if fast is not None:
        return fast
    k = opts.threads
    if k is not None and k > torch.get_num_threads() and isinstance(q, torch.Tensor) and q.is_cpu:
        # the torch ops of this call on `threads` threads too, forward and backward (`_scope`)
        z, info = _scope.scoped(k, lambda *t: _route(*t, warm_start, opts, return_info, chosen),
                                (H, q, G, h, E, b))
    else:
        z, info = _route(H, q, G, h, E, b, warm_start, opts, return_info, chosen)
    return (z, info) if return_info else z


def _route(H, q, G, h, E, b, warm_start, opts, return_info, chosen=None):
    """(z, info) of `solve_qp` past the fast entry: validation, then a path (info None unless
    return_info; `chosen`: the path and structure a fused entry already decided, and ran)."""
    d = validate(H, q, G, h, E, b, warm_start)
    if d.M == 0:
        return _empty(d, return_info)
    if d.G is None:
        warm_start = None
    elim = EliminatedPath.detect(d, opts) if chosen is None else None
    if elim is not None:
        if d.q.dtype == torch.float32:
            return _in_float64(H, q, G, h, E, b, warm_start, opts, return_info)
        return EliminatedPath.forward(d, elim, opts, warm_start, return_info)
    tensors = (H, q, G, h, E, b)
    if torch.is_grad_enabled() and any(isinstance(x, torch.Tensor) and x.requires_grad for x in tensors):
        box = {"args": (d, opts, warm_start, chosen)}
        z = _QPFunction.apply(box, *tensors)
        info = box["info"]
    else:
        with torch.no_grad():
            z, info, _ = _forward(d, opts, warm_start, chosen)
    return z, info


def _in_float64(H, q, G, h, E, b, warm_start, opts, return_info):
    """A float32 batch that the layer eliminates, solved in float64 and rounded (on the autograd
    graph through the casts): the reduction's products and the map back z = Z y + Y b in float32
    lost up to 2e-2 of z (relative) on well-conditioned (35, 85, 22) batches, with residuals above
    the tolerance while the inner solve said SOLVED (a fuzz run; the kernels themselves compute in
    float64). Verified at the options' tol (float64 arithmetic reaches it; at float32's 1e-5 the
    eliminated torch path accepted members with a dual residual of 2e-4 in the original coordinates
    and z off by 1.7e-2, a second fuzz run); the info's floats come back in float32."""
    up = [None if x is None else x.double() for x in (H, q, G, h, E, b)]
    z, info = _route(*up, warm_start, opts, return_info)
    f = torch.float32
    if info is not None:
        info = QPInfo(info.status, info.iterations, info.primal_residual.to(f), info.dual_residual.to(f),
                      info.lam.to(f), info.nu.to(f), info.active, info.path, info.fallback)
    return z.to(f), info


_DEFAULTS: dict = {}


def _default_options() -> SolverOptions:
    """SolverOptions(), built once per value of E2EQP_KERNEL (read on every call, as before)."""
    key = os.environ.get("E2EQP_KERNEL")
    opts = _DEFAULTS.get(key)
    if opts is None:
        opts = _DEFAULTS[key] = SolverOptions()
    return opts


def _empty(d: QPData, return_info):
    """M = 0: an empty z (on the autograd graph of q, so a backward gives empty gradients)."""
    z = d.q * 0.0
    if not return_info:
        return z, None
    e = lambda k, dt=d.q.dtype: torch.zeros(0, k, dtype=dt, device=d.q.device)
    v = lambda dt: torch.zeros(0, dtype=dt, device=d.q.device)
    return z, QPInfo(v(torch.long), v(torch.long), v(d.q.dtype), v(d.q.dtype), e(d.m), e(d.p),
                     e(d.m, torch.bool))


class EliminatedPath:
    """A shared, full-rank E eliminated through variables no inequality touches (`_eliminate`):
    the reduced QP in y is solved by `solve_qp` (so through one of `paths.PATHS`), z = Z y + Y b.
    The reduction and the map back are torch ops outside the solver's autograd node, so the
    adjoint is autograd's chain rule through them around the inner path's adjoint."""

    name = "eliminated"

    @staticmethod
    def detect(d: QPData, opts: SolverOptions):
        """(plan, reduced problem), else None."""
        plan = _eliminate.plan_for(d.E, d.G) if d.E is not None and opts.eliminate else None
        reduced = None if plan is None else _eliminate.reduce(plan, d.H, d.q, d.G, d.h, d.b)
        return None if reduced is None else (plan, reduced)

    @staticmethod
    def forward(d: QPData, found, opts: SolverOptions, warm_start, return_info):
        plan, red = found
        y, iy = solve_qp(red.H, red.q, red.G, red.h, warm_start=warm_start, return_info=True, options=opts)
        z = y @ plan.Z.T + red.v
        solved = iy.status == SOLVED
        if z.requires_grad and not bool(solved.all()):
            z = torch.where(solved.unsqueeze(-1), z, z.detach())  # failed members: zero gradient
        dd = QPData(*(None if x is None else x.detach() for x in (d.H, d.q, d.G, d.h, d.E, d.b)))
        if _refine.needs_refinement(dd) and bool(solved.any()):
            # an ill-conditioned H: one LU refinement step on the full KKT system (detached:
            # the gradient stays the chain rule through the reduction)
            with torch.no_grad():
                nu0 = _eliminate.equality_multipliers(plan, d.H, d.q, d.G, z, iy.lam)
                zr = _refine.refine(dd, z.detach(), iy.lam, nu0, iy.active, solved, opts.tol)[0]
            z = z + (zr - z.detach()) if z.requires_grad else zr
        if not return_info:
            return z, None
        with torch.no_grad():
            nu = _eliminate.equality_multipliers(plan, d.H, d.q, d.G, z, iy.lam)
            pres, dres = residuals(dd, z.detach(), iy.lam, nu)
        return z, QPInfo(iy.status, iy.iterations, pres, dres, iy.lam, nu, iy.active,
                         "eliminated/" + iy.path, iy.fallback)


__all__ = ["solve_qp", "SolverOptions", "QPInfo", "SOLVED", "MAX_ITER", "PRIMAL_INFEASIBLE", "DUAL_INFEASIBLE"]
