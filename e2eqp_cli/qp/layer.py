"""`solve_qp`: the differentiable batched QP layer (one autograd node per call)."""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from e2eqp_cli.qp import _dual, _eliminate
from e2eqp_cli.qp._bounds import bound_pdas, bound_structure
from e2eqp_cli.qp._checks import QPData, validate
from e2eqp_cli.qp._ipm import ipm
from e2eqp_cli.qp.options import SolverOptions
from e2eqp_cli.qp.solver import (
    DUAL_INFEASIBLE,
    MAX_ITER,
    PRIMAL_INFEASIBLE,
    SOLVED,
    ActiveSetKKT,
    QPInfo,
    h_is_pd,
    mv,
    one_of_opposite_rows,
    owning_rows,
    pdas,
    residuals,
    separable_solve,
    separable_structure,
    stack_constraints,
)


class _State:
    """What the backward pass needs from the forward pass."""

    __slots__ = ("d", "z", "lam", "nu", "active", "solved", "kkt", "rho", "sep", "bfac", "dfac", "rest",
                 "threads")


def _weakly_active(d: QPData, z, tol):
    return (mv(d.G, z) - d.h) >= -10 * tol * (1 + d.h.abs())


def _general(d: QPData, opts: SolverOptions, warm):
    """PDAS on the (m+p) Schur complement, IPM fallback and polish. Returns
    z, lam, nu, active, iters, status, kkt (None when the backward must rebuild it), rho."""
    M, m = d.M, d.m
    dev = d.q.device
    tol, max_iter = opts.tol, opts.max_iter
    pd = h_is_pd(d.H)
    rho = 0.0 if bool(pd.all()) else 1.0
    a0 = warm if warm is not None else torch.zeros(M, m, dtype=torch.bool, device=dev)
    z, lam, nu, active, iters, ok, kkt = pdas(d, a0, rho, tol, opts.active_set_iter)
    status = torch.where(ok, SOLVED, MAX_ITER)
    fresh_kkt = kkt
    if not bool(ok.all()):
        idx = torch.nonzero(~ok).squeeze(1)
        sub = d.subset(idx)
        z2, lam2, s2, nu2, st2, it2 = ipm(sub, tol, max_iter)
        if m:
            a2 = lam2 > s2
            zp, lp, npol, ap, itp, okp, _ = pdas(sub, a2, rho, tol, opts.polish_iter)
            okp = okp & (st2 != PRIMAL_INFEASIBLE) & (st2 != DUAL_INFEASIBLE)
        else:
            okp = torch.zeros_like(idx, dtype=torch.bool)
            zp, lp, npol, ap, itp = z2, lam2, nu2, lam2 > s2, it2 * 0
        k = okp[:, None]
        z[idx] = torch.where(k, zp, z2)
        lam[idx] = torch.where(k, lp, lam2)
        nu[idx] = torch.where(k, npol, nu2)
        active[idx] = torch.where(k, ap, lam2 > s2)
        status[idx] = torch.where(okp, SOLVED, st2)
        iters[idx] = iters[idx] + it2 + itp
        fresh_kkt = None
    if m:
        active = active | _weakly_active(d, z, tol)
    if fresh_kkt is not None and m and not bool((fresh_kkt.mask[:, :m] == active).all()):
        fresh_kkt = None
    return z, lam, nu, active, iters, status, fresh_kkt, rho


def _forward(d: QPData, opts: SolverOptions, warm):
    M = d.M
    dev, dt = d.q.device, d.q.dtype
    if dt != torch.float64 and opts.tol < 1e-5:
        opts = opts.replace(tol=1e-5)
    tol = opts.tol
    st = _State()
    st.d, st.sep, st.kkt, st.bfac, st.rest, st.rho = d, None, None, None, None, 0.0
    st.dfac = None
    pres_dres = None

    sep = separable_structure(d)
    bs = bound_structure(d) if sep is None and opts.bounds_fast_path else None
    if sep is not None:
        z, lam, active, status = separable_solve(d, sep, tol)
        nu = z.new_zeros(M, 0)
        iters = torch.ones(M, dtype=torch.long, device=dev)
        st.sep = sep
    elif bs is not None:
        # bounds on variables only: primal active set on the n×n masked system
        z, lam, active, iters, ok, bfac, res = bound_pdas(d, bs, warm, opts)
        nu = z.new_zeros(M, 0)
        if not bfac.weak_included:
            active = active | _weakly_active(d, z, tol)
        status = torch.where(ok, SOLVED, MAX_ITER)
        st.bfac = bfac
        if bool(ok.all()):
            pres_dres = res  # residuals of the answer, computed by the verification
        else:
            idx = torch.nonzero(~ok).squeeze(1)
            sub = d.subset(idx)
            z2, lam2, _, act2, it2, st2, kkt2, rho2 = _general(sub, opts, None if warm is None else warm[idx])
            z[idx], lam[idx], active[idx], status[idx] = z2, lam2, act2, st2
            iters[idx] = iters[idx] + it2
            st.rest = (idx, sub, kkt2, rho2)
    else:
        dual = (_dual.dual_forward(d, warm, tol, _dual_steps(d, opts), opts.thread_count())
                if _dual.applies(d, opts.kernel) else None)
        if dual is not None:
            z, lam, nu, active, iters, ok, _, st.dfac, res = dual
            status = torch.where(ok, SOLVED, MAX_ITER)
            if bool(ok.all()):
                pres_dres = res
            else:  # unverified, infeasible or degenerate members: the torch path decides
                idx = torch.nonzero(~ok).squeeze(1)
                sub = d.subset(idx)
                z2, lam2, nu2, act2, it2, st2, kkt2, rho2 = _general(sub, opts, None if warm is None else warm[idx])
                z[idx], lam[idx], nu[idx], active[idx], status[idx] = z2, lam2, nu2, act2, st2
                iters[idx] = iters[idx] + it2
                st.rest = (idx, sub, kkt2, rho2)
        else:
            z, lam, nu, active, iters, status, st.kkt, st.rho = _general(d, opts, warm)
    pres, dres = residuals(d, z, lam, nu) if pres_dres is None else pres_dres
    info = QPInfo(status, iters, pres, dres, lam, nu, active)
    st.z, st.lam, st.nu, st.active, st.solved = z, lam, nu, active, status == SOLVED
    st.threads = opts.thread_count()
    return z, info, st


def _dual_steps(d: QPData, opts: SolverOptions) -> int:
    """Add and drop steps of the compiled dual active-set method before a member is handed to
    the torch path (default: each row may enter about three times)."""
    return opts.kernel_steps if opts.kernel_steps is not None else 3 * (d.m + d.p) + 20


def _general_adjoint(d: QPData, kkt, active, rho, gz, lam):
    C, dvec = stack_constraints(d)
    held = one_of_opposite_rows(d.G, active, lam)
    if held is not active:
        active, kkt = held, None
    if kkt is None:
        mask = active
        if d.p:
            mask = torch.cat([mask, torch.ones(d.M, d.p, dtype=torch.bool, device=gz.device)], 1)
        if C is None:
            mask = torch.zeros(d.M, 0, dtype=torch.bool, device=gz.device)
        kkt = ActiveSetKKT(d, C, dvec, mask, rho)
    zero = torch.zeros_like(kkt.fm)
    u, v = kkt.solve(gz, zero)
    # one refinement step: the factorization carries a tiny diagonal shift on the active rows,
    # which an ill-conditioned active set amplifies (measured 2e-6 relative at cond(K) ≈ 1e6)
    u, v = kkt.refine(u, v, gz, zero)
    return u, v, kkt.ok


def _adjoint(st: _State, gz):
    """[u; v] = K⁻¹ [gz; 0] for the KKT matrix K of the final active set."""
    d = st.d
    if st.sep is not None:
        Hd, col, coef = st.sep
        act = st.active
        cnt = torch.zeros_like(gz).index_add_(1, col, act.to(gz.dtype))
        # a variable held by two bounds: the row with the larger λ takes the whole adjoint
        own = owning_rows(act, st.lam, col, coef > 0, gz.shape[1])
        u = torch.where(cnt > 0, torch.zeros_like(gz), gz / Hd)
        v = own * gz[:, col] / coef
        return u, v, torch.ones_like(st.solved)
    if st.bfac is not None or st.dfac is not None:
        if st.bfac is not None:
            u, v = st.bfac.adjoint(gz, st.active, st.lam)
        else:
            u, v = st.dfac.adjoint(gz, st.active, st.threads)
        ok = torch.ones_like(st.solved)
        if st.rest is not None:
            idx, sub, kkt2, rho2 = st.rest
            u2, v2, ok2 = _general_adjoint(sub, kkt2, st.active[idx], rho2, gz[idx], st.lam[idx])
            u, v, ok = u.clone(), v.clone(), ok.clone()
            u[idx], v[idx], ok[idx] = u2, v2, ok2
        return u, v, ok
    return _general_adjoint(d, st.kkt, st.active, st.rho, gz, st.lam)


class _QPFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, box, H, q, G, h, E, b):
        d, opts, warm = box["args"]
        z, info, st = _forward(d, opts, warm)
        box["info"] = info
        ctx.st = st
        ctx.shapes = tuple(None if x is None else x.shape for x in (H, q, G, h, E, b))
        ctx.mark_non_differentiable()
        # a fresh alias: autograd gives the *returned* object our grad_fn; if ctx.st held that same
        # object, node → ctx → st → z → node would be a cycle through C++ that Python's gc
        # cannot break (measured: ~300 MB leaked per DeePC training run in one process)
        return z.view_as(z)

    @staticmethod
    @once_differentiable
    def backward(ctx, gz):
        st = ctx.st
        d = st.d
        gH = gq = gG = gh = gE = gb = None
        if gz is None:
            return (None,) * 7
        u, v, ok = _adjoint(st, gz.contiguous())
        keep = (st.solved & ok & torch.isfinite(u).all(-1) & torch.isfinite(v).all(-1))[:, None]
        # a failed member contributes exactly zero, also to a shared H, G or E (its u, v, z, λ
        # may hold NaN or inf: masked by selection, since NaN·0 is NaN)
        u, v = torch.where(keep, u, 0.0), torch.where(keep, v, 0.0)
        z = torch.where(keep, st.z, 0.0)
        need = ctx.needs_input_grad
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
        lam, nu = torch.where(keep, st.lam, 0.0), torch.where(keep, st.nu, 0.0)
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
    once per call.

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
    opts = options if options is not None else SolverOptions()
    if not isinstance(opts, SolverOptions):
        raise TypeError(f"options: expected a SolverOptions, got {type(opts).__name__}")
    if tol is not None or max_iter is not None:
        opts = opts.replace(**{k: v for k, v in (("tol", tol), ("max_iter", max_iter)) if v is not None})
    d = validate(H, q, G, h, E, b, warm_start)
    if d.M == 0:
        return _empty(d, return_info)
    if d.G is None:
        warm_start = None
    plan = _eliminate.plan_for(d.E, d.G) if d.E is not None and opts.eliminate else None
    reduced = None if plan is None else _eliminate.reduce(plan, d.H, d.q, d.G, d.h, d.b)
    if reduced is not None:
        return _solve_eliminated(plan, reduced, d, opts, warm_start, return_info)
    tensors = (H, q, G, h, E, b)
    if torch.is_grad_enabled() and any(isinstance(x, torch.Tensor) and x.requires_grad for x in tensors):
        box = {"args": (d, opts, warm_start)}
        z = _QPFunction.apply(box, *tensors)
        info = box["info"]
    else:
        with torch.no_grad():
            z, info, _ = _forward(d, opts, warm_start)
    return (z, info) if return_info else z


def _empty(d: QPData, return_info):
    """M = 0: an empty z (on the autograd graph of q, so a backward gives empty gradients)."""
    z = d.q * 0.0
    if not return_info:
        return z
    e = lambda k, dt=d.q.dtype: torch.zeros(0, k, dtype=dt, device=d.q.device)
    v = lambda dt: torch.zeros(0, dtype=dt, device=d.q.device)
    return z, QPInfo(v(torch.long), v(torch.long), v(d.q.dtype), v(d.q.dtype), e(d.m), e(d.p),
                     e(d.m, torch.bool))


def _solve_eliminated(plan, reduced, d: QPData, opts: SolverOptions, warm_start, return_info):
    """The shared equalities eliminated (see `_eliminate`): solve the QP in y, map back."""
    Hy, qy, Gy, hy, v = reduced
    y, iy = solve_qp(Hy, qy, Gy, hy, warm_start=warm_start, return_info=True, options=opts)
    z = y @ plan.Z.T + v
    solved = iy.status == SOLVED
    if z.requires_grad and not bool(solved.all()):
        z = torch.where(solved.unsqueeze(-1), z, z.detach())  # failed members: zero gradient
    if not return_info:
        return z
    with torch.no_grad():
        nu = _eliminate.equality_multipliers(plan, d.H, d.q, d.G, z, iy.lam)
        dd = QPData(*(None if x is None else x.detach() for x in (d.H, d.q, d.G, d.h, d.E, d.b)))
        pres, dres = residuals(dd, z.detach(), iy.lam, nu)
    return z, QPInfo(iy.status, iy.iterations, pres, dres, iy.lam, nu, iy.active)


__all__ = ["solve_qp", "SolverOptions", "QPInfo", "SOLVED", "MAX_ITER", "PRIMAL_INFEASIBLE", "DUAL_INFEASIBLE"]
