"""The general torch path: any H (PSD, shared or batched), G and E, on any device.

Forward: the primal–dual active-set iteration on the (m+p) Schur complement (`solver.pdas`), the
interior-point method (`_ipm`) for the members it does not verify, polished by `pdas` from the
interior point's active set. Adjoint: the KKT system of the final active set, factored as in the
forward (`solver.ActiveSetKKT`, reused when the forward's last factorization is of that set),
with one step of iterative refinement. It is also the fallback of the compiled and bound paths
for the members they do not verify.

float32 (any device, CUDA included): the iterations run in float64 on the exactly upcast data
and the answer (z, λ, ν, and the adjoint [u; v]) is rounded back to float32, so z and gradients
come back as the float32 rounding of a float64 solve. In float32 itself the Schur complement
C H⁻¹ Cᵀ of an ill-conditioned KKT system (a condensed MPC, a random dense QP with equalities)
loses every digit: its Cholesky failed or the active-set steps stalled, and the interior point
left NaN (measured: 15/16 random-family members unsolved, NaN in z). On a GPU this costs the
float64 rate of the card (no change to the output dtype or to the gradients' dtype).

A member that is not solved keeps its last finite iterate (the interior point's, else the
active set's, else zeros) and finite multipliers: never NaN or inf in z.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from e2eqp_cli.qp._checks import QPData
from e2eqp_cli.qp._ipm import ipm
from e2eqp_cli.qp._result import Adjoint, PathResult
from e2eqp_cli.qp._separable import one_of_opposite_rows
from e2eqp_cli.qp.options import SolverOptions
from e2eqp_cli.qp.solver import (
    DUAL_INFEASIBLE,
    MAX_ITER,
    PRIMAL_INFEASIBLE,
    SOLVED,
    ActiveSetKKT,
    h_is_pd,
    pdas,
    stack_constraints,
    weakly_active,
)


class GeneralState(NamedTuple):
    """What the general adjoint needs: the batch, the forward's last factorization (None when it
    must be rebuilt on the final set) and the regularization ρ of a semidefinite H."""

    d: QPData
    kkt: ActiveSetKKT | None
    rho: float


def _float64(d: QPData) -> QPData:
    """The batch upcast (exactly) to float64, detached (the layer's node owns the gradient)."""
    c = lambda x: None if x is None else x.detach().to(torch.float64)
    return QPData(*(c(x) for x in d.as_args()))


def _finite(x, *alts):
    """x per member (row), or the first alternative whose row is finite there, else zeros."""
    out = x
    for alt in alts + (torch.zeros_like(x),):
        out = torch.where(torch.isfinite(out).all(-1, keepdim=True), out, alt)
    return out


def general_forward(d: QPData, opts: SolverOptions, warm) -> PathResult:
    """PDAS on the (m+p) Schur complement, IPM fallback and polish (float32: in float64, rounded)."""
    dt = d.q.dtype
    if dt == torch.float64:
        return _forward64(d, opts, warm)
    r = _forward64(_float64(d), opts, warm)
    return r._replace(z=r.z.to(dt), lam=r.lam.to(dt), nu=r.nu.to(dt))


def _forward64(d: QPData, opts: SolverOptions, warm) -> PathResult:
    M, m = d.M, d.m
    dev = d.q.device
    tol, max_iter = opts.tol, opts.max_iter
    pd = h_is_pd(d.H)
    rho = 0.0 if bool(pd.all()) else 1.0
    # a copy of the caller's warm start: PDAS returns its guess itself as the set when it settles
    # at once, and the fallback below writes rows of that set
    a0 = warm.clone() if warm is not None else torch.zeros(M, m, dtype=torch.bool, device=dev)
    z, lam, nu, active, iters, ok, kkt = pdas(d, a0, rho, tol, opts.active_set_iter)
    status = torch.where(ok, SOLVED, MAX_ITER)
    fresh_kkt = kkt
    if not bool(ok.all()):
        idx = torch.nonzero(~ok).squeeze(1)
        sub = d.subset(idx)
        r2 = ipm(sub, tol, max_iter)
        z2, lam2, s2, nu2, st2, it2 = r2.z, r2.lam, r2.s, r2.nu, r2.status, r2.iters
        if m:
            a2 = lam2 > s2
            pol = pdas(sub, a2, rho, tol, opts.polish_iter)
            zp, lp, npol, ap, itp = pol.z, pol.lam, pol.nu, pol.active, pol.iters
            okp = pol.ok & (st2 != PRIMAL_INFEASIBLE) & (st2 != DUAL_INFEASIBLE)
        else:
            okp = torch.zeros_like(idx, dtype=torch.bool)
            zp, lp, npol, ap, itp = z2, lam2, nu2, lam2 > s2, it2 * 0
        k = okp[:, None]
        z[idx] = torch.where(k, zp, _finite(z2, z[idx]))
        lam[idx] = torch.where(k, lp, lam2)
        nu[idx] = torch.where(k, npol, nu2)
        active[idx] = torch.where(k, ap, lam2 > s2)
        status[idx] = torch.where(okp, SOLVED, st2)
        iters[idx] = iters[idx] + it2 + itp
        fresh_kkt = None
        # an unsolved member's multipliers, too, stay finite (its z was kept finite above)
        lam, nu = _finite(lam), _finite(nu)
    if m:
        active = active | weakly_active(d, z, tol)
    if fresh_kkt is not None and m and not bool((fresh_kkt.mask[:, :m] == active).all()):
        fresh_kkt = None
    return PathResult(z, lam, nu, active, iters, status, None, GeneralState(d, fresh_kkt, rho))


def general_adjoint(st: GeneralState, gz, active, lam) -> Adjoint:
    """[u; v] on the final set, in the forward's dtype (float64 for float32 input), returned in gz's."""
    dt = gz.dtype
    if st.d.q.dtype != dt:
        u, v, ok = _adjoint(st, gz.to(st.d.q.dtype), active, lam.to(st.d.q.dtype))
        return Adjoint(u.to(dt), v.to(dt), ok)
    return _adjoint(st, gz, active, lam)


def _adjoint(st: GeneralState, gz, active, lam) -> Adjoint:
    d, kkt, rho = st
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
    return Adjoint(u, v, kkt.ok)


class GeneralPath:
    """The general torch path (always applies; the last resort of every other path)."""

    name = "general-torch"
    fallback = False

    @staticmethod
    def detect(d: QPData, opts):
        return ()

    @staticmethod
    def forward(d: QPData, structure, opts: SolverOptions, warm) -> PathResult:
        return general_forward(d, opts, warm)

    @staticmethod
    def adjoint(state: GeneralState, gz, active, lam) -> Adjoint:
        return general_adjoint(state, gz, active, lam)
