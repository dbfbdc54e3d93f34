"""Shared pieces of the solver for ``min ½zᵀHz + qᵀz  s.t.  Gz ≤ h, Ez = b``: the statuses,
`QPInfo`, residuals, the active-set KKT factorization and the torch PDAS iteration. The paths that
use them are listed in `paths`; the general torch path (`_general`) runs, per batch member:

1. A primal–dual active-set (PDAS) iteration: guess the active set A, solve the
   equality-constrained KKT system on A exactly (Schur complement on C_A = [G_A; E],
   batched Cholesky), update A from the signs of λ and of the violations, stop when A repeats.
   Every accepted answer is verified (primal and dual feasibility, relative KKT residuals).
2. A batched Mehrotra predictor–corrector interior-point method (IPM, `_ipm`) for the members the
   active-set iteration did not verify; its answer is then polished by PDAS started from the
   IPM's active set, and the polish is kept only when it verifies.

All members advance together; per-member masks decide what is accepted.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from e2eqp_cli.qp._checks import QPData

SOLVED = 0
MAX_ITER = 1
PRIMAL_INFEASIBLE = 2
DUAL_INFEASIBLE = 3


@dataclass
class QPInfo:
    """Per-member solver report; every field has the batch size M as its first dimension.

    Attributes:
        status: (M,) int64, one of SOLVED, MAX_ITER, PRIMAL_INFEASIBLE, DUAL_INFEASIBLE.
        iterations: (M,) int64, active-set plus interior-point iterations.
        primal_residual: (M,) relative max violation of Gz ≤ h and Ez = b.
        dual_residual: (M,) relative stationarity residual ‖Hz + q + Gᵀλ + Eᵀν‖∞.
        lam: (M, m) inequality multipliers λ ≥ 0.
        nu: (M, p) equality multipliers ν.
        active: (M, m) bool, the final active set (weakly active constraints included);
            pass it back as ``warm_start`` to the next, similar call.
        path: the path that took the call (`e2eqp_cli.qp.paths`: "separable", "bounds-torch",
            "bounds-kernel", "general-torch", "dual-kernel"; "eliminated/" + the path of the
            reduced problem).
        fallback: (M,) bool, members that path did not verify, handed to the general torch path
            (None for a path without a fallback).
    """

    status: torch.Tensor
    iterations: torch.Tensor
    primal_residual: torch.Tensor
    dual_residual: torch.Tensor
    lam: torch.Tensor
    nu: torch.Tensor
    active: torch.Tensor
    path: str = ""
    fallback: torch.Tensor | None = None


# ----------------------------------------------------------------------------- small helpers
def mv(A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """A x for a batch of vectors x (M, c); A is (r, c) shared or (M, r, c)."""
    if A.dim() == 2:
        return x @ A.T
    return torch.matmul(A, x.unsqueeze(-1)).squeeze(-1)


def rmv(A: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Aᵀ y for a batch of vectors y (M, r); A is (r, c) shared or (M, r, c)."""
    if A.dim() == 2:
        return y @ A
    return torch.matmul(y.unsqueeze(-2), A).squeeze(-2)


def _amax(x: torch.Tensor) -> torch.Tensor:
    """Per-member max |x| over the last dim (0 for an empty last dim)."""
    if x.shape[-1] == 0:
        return x.new_zeros(x.shape[:-1])
    return x.abs().amax(-1)


def _mat_amax(A: torch.Tensor | None, M: int, like: torch.Tensor) -> torch.Tensor:
    if A is None:
        return like.new_zeros(M)
    if A.dim() == 2:
        return A.abs().amax().expand(M)
    return A.abs().flatten(1).amax(1)


def stack_constraints(d: QPData):
    """C = [G; E] and its right-hand side [h; b]; C stays shared when G and E both are."""
    if d.G is None and d.E is None:
        return None, None
    if d.E is None:
        return d.G, d.h
    if d.G is None:
        return d.E, d.b
    if d.G.dim() == 2 and d.E.dim() == 2:
        C = torch.cat([d.G, d.E], 0)
    else:
        C = torch.cat([d.G.expand(d.M, -1, -1), d.E.expand(d.M, -1, -1)], 1)
    return C, torch.cat([d.h, d.b], 1)


def residuals(d: QPData, z, lam, nu):
    """Relative primal and dual residuals of (z, λ, ν) for every member."""
    Hz = mv(d.H, z)
    r_d = Hz + d.q
    den_d = torch.maximum(_amax(Hz), _amax(d.q))
    pres = z.new_zeros(d.M)
    if d.G is not None:
        Gz = mv(d.G, z)
        Gl = rmv(d.G, lam)
        r_d = r_d + Gl
        den_d = torch.maximum(den_d, _amax(Gl))
        pres = torch.maximum(pres, (Gz - d.h).clamp(min=0).amax(-1) / (1 + torch.maximum(_amax(Gz), _amax(d.h))))
    if d.E is not None:
        Ez = mv(d.E, z)
        En = rmv(d.E, nu)
        r_d = r_d + En
        den_d = torch.maximum(den_d, _amax(En))
        pres = torch.maximum(pres, _amax(Ez - d.b) / (1 + torch.maximum(_amax(Ez), _amax(d.b))))
    dres = _amax(r_d) / (1 + den_d)
    return pres, dres


# ----------------------------------------------------------------------------- KKT on an active set
class ActiveSetKKT:
    """Factorization of the KKT matrix of one active set per member.

    Solves  [Hk  Cᵀ_a] [u]   [r1]
            [C_a  0  ] [v] = [r2]   (rows of C outside the active set: v_i = 0),
    with Hk = H + ρ C_aᵀC_a (ρ = 0 when H is positive definite), through the Schur complement
    S = C_a Hk⁻¹ C_aᵀ (identity on inactive rows). The same object serves the forward solve,
    its refinement, and the backward pass (the matrix is symmetric).
    """

    def __init__(self, d: QPData, C, dvec, mask: torch.Tensor, rho: float, base=None):
        self.d, self.C, self.dvec, self.mask, self.rho = d, C, dvec, mask, rho
        M, k = mask.shape
        fm = mask.to(d.q.dtype)
        self.fm = fm
        if C is None:
            self.base = base if base is not None else _HBase(d.H, None)
            self.ok = self.base.ok.expand(M)
            return
        if rho == 0.0:
            # H is PD: factor it once per call; W = H⁻¹Cᵀ and Q = C H⁻¹ Cᵀ do not depend on A.
            if base is None:
                base = _HBase(d.H, C)
            self.base = base
            Q = base.Q
            self.W = base.W
        else:
            Ca = C * fm.unsqueeze(-1)
            Hk = d.H + rho * Ca.transpose(-1, -2) @ Ca
            L, info = torch.linalg.cholesky_ex(Hk)
            self.base = None
            self.L_H, self.ok_H = L, info == 0
            self.W = torch.cholesky_solve(C.transpose(-1, -2).expand(M, -1, -1), L)
            Q = C @ self.W
        diag = torch.diagonal(Q, dim1=-2, dim2=-1)
        eps = torch.finfo(d.q.dtype).eps
        # a tiny diagonal shift keeps degenerate (dependent) active rows factorable
        dshift = (1e3 * eps) * (1 + diag.abs().amax(-1, keepdim=True))
        self.idx = None
        cnt = mask.sum(-1)
        kk = int(cnt.max()) if M else 0
        if rho == 0.0 and kk < k:
            # only the active rows enter S: gather them (padded to the largest count, identity on
            # padded slots), so the factorization is kk×kk, not (m+p)×(m+p)
            self.idx = idx = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[:, :kk]
            vf = (torch.arange(kk, device=mask.device) < cnt.unsqueeze(-1)).to(d.q.dtype)
            self.vf = vf
            if kk == 0:
                self.L_S, self.ok = None, torch.ones(M, dtype=torch.bool, device=mask.device)
                self.ok = self.ok & self.base.ok
                return
            if Q.dim() == 2:
                P = Q[idx.unsqueeze(-1), idx.unsqueeze(-2)]
            else:
                P = torch.gather(torch.gather(Q, 1, idx.unsqueeze(-1).expand(-1, -1, k)), 2,
                                 idx.unsqueeze(-2).expand(-1, kk, -1))
            S = P * (vf.unsqueeze(-1) * vf.unsqueeze(-2)) + torch.diag_embed((1.0 - vf) + vf * dshift)
        else:
            S = Q * (fm.unsqueeze(-1) * fm.unsqueeze(-2)) + torch.diag_embed((1.0 - fm) + fm * dshift)
        self.L_S, info_S = torch.linalg.cholesky_ex(S)
        self.ok = info_S == 0
        if rho != 0.0:
            self.ok = self.ok & self.ok_H

    def hinv(self, r):
        if self.base is not None:
            return self.base.hinv(r)
        return torch.cholesky_solve(r.unsqueeze(-1), self.L_H).squeeze(-1)

    def solve(self, r1, r2):
        t = self.hinv(r1)
        if self.C is None:
            return t, t.new_zeros(t.shape[0], 0)
        rhs = mv(self.C, t) - r2
        if self.idx is None:
            v = torch.cholesky_solve((rhs * self.fm).unsqueeze(-1), self.L_S).squeeze(-1)
        elif self.L_S is None:  # no active row
            v = torch.zeros_like(rhs)
        else:
            vc = torch.cholesky_solve((rhs.gather(1, self.idx) * self.vf).unsqueeze(-1), self.L_S)
            v = torch.zeros_like(rhs).scatter_(1, self.idx, vc.squeeze(-1) * self.vf)
        u = t - mv(self.W, v)
        return u, v

    def primal_rhs(self):
        """The right-hand side (r1, r2) whose solution is the QP optimum on the active set."""
        r1 = -self.d.q
        if self.rho != 0.0 and self.C is not None:
            r1 = r1 + self.rho * rmv(self.C, self.dvec * self.fm)
        return r1, self.dvec

    def refine(self, z, y, t1=None, t2=None):
        """One step of iterative refinement of a solution (z, y) of K [z; y] = [t1; t2] against
        the unregularized KKT system (default right-hand side: the QP's, −q and the active rows'
        bounds; the backward pass refines its adjoint system [gz; 0] the same way)."""
        d = self.d
        t1 = -d.q if t1 is None else t1
        t2 = self.dvec if t2 is None else t2
        if self.C is None:
            return z + self.hinv(t1 - mv(d.H, z)), y
        r1 = t1 - mv(d.H, z) - rmv(self.C, y)
        r2 = (t2 - mv(self.C, z)) * self.fm
        if self.rho != 0.0:
            r1 = r1 + self.rho * rmv(self.C, r2)
        du, dv = self.solve(r1, r2)
        return z + du, y + dv


class _HBase:
    """A positive-definite H factored once: H⁻¹ (shared H: explicit), W = H⁻¹Cᵀ, Q = CW."""

    def __init__(self, H, C):
        L, info = torch.linalg.cholesky_ex(H)
        self.ok = info == 0
        self.shared = H.dim() == 2
        self.W = self.Q = None
        if self.shared:
            eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device)
            self.Hinv = torch.cholesky_solve(eye, L)
            if C is not None:
                self.W = self.Hinv @ C.transpose(-1, -2)
        else:
            self.L = L
            if C is not None:
                self.W = torch.cholesky_solve(C.transpose(-1, -2).expand(H.shape[0], -1, -1), L)
        if C is not None:
            self.Q = C @ self.W

    def hinv(self, r):
        if self.shared:
            return r @ self.Hinv
        return torch.cholesky_solve(r.unsqueeze(-1), self.L).squeeze(-1)


def h_is_pd(H: torch.Tensor) -> torch.Tensor:
    """Per-member (or shared) positive definiteness of H, by a Cholesky attempt."""
    return torch.linalg.cholesky_ex(H)[1] == 0


# ----------------------------------------------------------------------------- PDAS
class PDASResult(NamedTuple):
    """The primal–dual active-set iteration's answer (see `pdas`)."""

    z: torch.Tensor  # (M, n)
    lam: torch.Tensor  # (M, m), clamped at 0
    nu: torch.Tensor  # (M, p)
    active: torch.Tensor  # (M, m) bool: the last set
    iters: torch.Tensor  # (M,) long
    ok: torch.Tensor  # (M,) bool: verified
    kkt: ActiveSetKKT  # the last factorization


def pdas(d: QPData, a0: torch.Tensor, rho: float, tol: float, max_iter: int, base=None):
    """Primal–dual active-set iteration from the guess a0 (M, m).

    Returns a `PDASResult`.
    """
    M, m, p = d.M, d.m, d.p
    C, dvec = stack_constraints(d)
    dt = d.q.dtype
    noise = 100 * torch.finfo(dt).eps
    ones_p = torch.ones(M, p, dtype=torch.bool, device=d.q.device)
    a = a0
    iters = torch.zeros(M, dtype=torch.long, device=d.q.device)
    done = torch.zeros(M, dtype=torch.bool, device=d.q.device)
    hscale = (1 + d.h.abs()) if m else None
    for _it in range(max_iter):
        mask = torch.cat([a, ones_p], 1) if p else a
        kkt = ActiveSetKKT(d, C, dvec, mask, rho, base)
        if rho == 0.0:
            base = kkt.base
        z, y = kkt.solve(*kkt.primal_rhs())
        iters = iters + (~done).long()
        if m == 0:
            done = kkt.ok
            break
        lam = y[:, :m]
        viol = mv(d.G, z) - d.h
        lscale = noise * (1 + lam.abs().amax(-1, keepdim=True) + d.q.abs().amax(-1, keepdim=True))
        a_new = torch.where(a, lam > -lscale, viol > noise * hscale)
        done = kkt.ok & (a_new == a).all(-1)
        if bool(done.all()):
            break
        a = a_new
    z, y = kkt.refine(z, y)
    lam = y[:, :m] if m else z.new_zeros(M, 0)
    nu = y[:, m:] if p else z.new_zeros(M, 0)
    # verify: feasibility, sign of λ, and relative KKT residuals
    pres, dres = residuals(d, z, lam.clamp(min=0), nu)
    ok = done & (pres <= tol) & (dres <= tol) & torch.isfinite(z).all(-1)
    if m:
        ok = ok & (lam >= -tol * (1 + lam.abs().amax(-1, keepdim=True))).all(-1)
    return PDASResult(z, lam.clamp(min=0), nu, a, iters, ok, kkt)


def weakly_active(d: QPData, z, tol):
    """(M, m) rows with G_j z ≥ h_j − 10·tol·(1 + |h_j|): active or weakly active at z."""
    return (mv(d.G, z) - d.h) >= -10 * tol * (1 + d.h.abs())
