"""Fast path for QPs whose only constraints are bounds on variables: lo ≤ z ≤ hi.

Detected when E is absent, G is shared (2-D) and every row of G is a nonzero multiple of a unit
vector, with at most one upper and one lower row per variable, and H is positive definite.

Forward: a primal–dual active-set iteration in the primal space (Hintermüller–Ito–Kunisch).
For a guessed set A = A_lo ∪ A_hi of variables held at a bound and the free set F,

    z_A = bound,   H_FF z_F = −(q_F + H_FA z_A),

solved for every member at once through the masked n×n system M = D_F H D_F + D_A (D_F, D_A
the 0/1 diagonals of F and A), factored by a batched Cholesky (a member with A empty and a
shared H reuses the one factor of H). The multipliers follow from stationarity, μ = −(Hz + q)
on A; A is updated from the signs of μ and the bound violations; a member stops when its set
repeats. Only members still iterating are factored again. The answer is verified on the same
residuals as the general path; unverified members go to the general path.

Backward: on the final set A (weakly active rows included), the KKT system
[H Bᵀ; B 0][u; v] = [g; 0] with B the rows of A gives u_A = 0, H_FF u_F = g_F, i.e.
u = M⁻¹ D_F g with the same factor, and per variable w = g − H u, the row multiplier adjoint
v_j = w_i / c_j for the row j = c_j e_iᵀ that holds variable i.
"""

from __future__ import annotations

import torch

from e2eqp_cli.qp._checks import QPData
from e2eqp_cli.qp.solver import residuals


class BoundStructure:
    """Rows of a shared G that are c_j e_{col_j}ᵀ; per-member bounds lo, hi (M, n) from h."""

    def __init__(self, d: QPData, col, coef, LH):
        self.col, self.coef = col, coef
        M, n = d.M, d.n
        dt, dev = d.q.dtype, d.q.device
        self.up = coef > 0
        bnd = d.h / coef
        self.lo = torch.full((M, n), float("-inf"), dtype=dt, device=dev)
        self.hi = torch.full((M, n), float("inf"), dtype=dt, device=dev)
        self.hi[:, col[self.up]] = bnd[:, self.up]
        self.lo[:, col[~self.up]] = bnd[:, ~self.up]
        self.LH = LH  # Cholesky factor of a shared H, or None
        self.shared = d.H.dim() == 2
        # members whose box is not strictly nonempty (lo ≥ hi) take the general path
        self.eligible = (self.lo < self.hi).all(-1)

    def rows_from_vars(self, a_lo, a_hi):
        """(M, m) row activity from variable-level sets."""
        return torch.where(self.up, a_hi[:, self.col], a_lo[:, self.col])

    def vars_from_rows(self, rows, n):
        a_hi = torch.zeros(rows.shape[0], n, dtype=torch.bool, device=rows.device)
        a_lo = torch.zeros_like(a_hi)
        a_hi[:, self.col[self.up]] = rows[:, self.up]
        a_lo[:, self.col[~self.up]] = rows[:, ~self.up]
        return a_lo, a_hi


def bound_structure(d: QPData):
    """A BoundStructure for bound-only QPs with positive-definite H, else None."""
    if d.E is not None or d.G is None or d.G.dim() != 2:
        return None
    G = d.G
    nz = G != 0
    if not bool((nz.sum(1) == 1).all()):
        return None
    col = nz.to(torch.int64).argmax(1)
    coef = G.gather(1, col[:, None]).squeeze(1)
    n = d.n
    if bool((torch.bincount(col[coef > 0], minlength=n) > 1).any()) or bool((torch.bincount(col[coef < 0], minlength=n) > 1).any()):
        return None
    L, info = torch.linalg.cholesky_ex(d.H)
    if not bool((info == 0).all()):
        return None
    return BoundStructure(d, col, coef, L if d.H.dim() == 2 else None)


def _hmv(H, x):
    return x @ H if H.dim() == 2 else torch.matmul(H, x.unsqueeze(-1)).squeeze(-1)


def _masked_factor(H, held):
    """Cholesky of M = D_F H D_F + D_A for each member (held = A as a bool (k, n))."""
    f = (~held).to(H.dtype)
    Hb = H if H.dim() == 3 else H.expand(held.shape[0], -1, -1)
    Mm = Hb * (f.unsqueeze(-1) * f.unsqueeze(-2)) + torch.diag_embed(1.0 - f)
    L, info = torch.linalg.cholesky_ex(Mm)
    return L, info == 0


def _csolve(L, r):
    if L.dim() == 2:
        return torch.cholesky_solve(r.T, L).T
    return torch.cholesky_solve(r.unsqueeze(-1), L).squeeze(-1)


class BoundFactor:
    """Per-member factors of the masked system on the final set `held` (M, n)."""

    def __init__(self, bs: BoundStructure, H, held, L, use_shared):
        self.bs, self.H, self.held, self.L, self.use_shared = bs, H, held, L, use_shared

    def refactor(self, held):
        """Re-factor the members whose set differs from `held` (weakly active rows added)."""
        diff = (held != self.held).any(-1)
        if bool(diff.any()):
            idx = torch.nonzero(diff).squeeze(1)
            Hs = self.H if self.H.dim() == 2 else self.H[idx]
            L, _ = _masked_factor(Hs, held[idx])
            self.L = self.L.clone()
            self.L[idx] = L
            self.use_shared = self.use_shared & ~diff
            self.held = held

    def solve_free(self, r):
        """u = M⁻¹ D_F r for every member."""
        f = (~self.held).to(r.dtype)
        rf = r * f
        u = _csolve(self.L, rf)
        if self.bs.shared and bool(self.use_shared.any()):
            us = _csolve(self.bs.LH, rf)
            u = torch.where(self.use_shared[:, None], us, u)
        return u * f

    def adjoint(self, gz, active):
        """[u; v] for the KKT system on the row set `active` (M, m)."""
        bs = self.bs
        n = gz.shape[1]
        a_lo, a_hi = bs.vars_from_rows(active, n)
        held = a_lo | a_hi
        self.refactor(held)
        u = self.solve_free(gz)
        w = gz - _hmv(self.H, u)
        # a variable held by two rows (both weakly active): the upper row takes the adjoint
        both = a_lo & a_hi
        own = active & (~both[:, bs.col] | bs.up)
        v = own * w[:, bs.col] / bs.coef
        return u, v


def bound_pdas(d: QPData, bs: BoundStructure, warm, tol: float, max_iter: int):
    """Returns z, lam (M, m), active rows (M, m), iterations (M,), verified (M,), BoundFactor."""
    M, n, m = d.M, d.n, d.m
    H, q = d.H, d.q
    dt, dev = q.dtype, q.device
    lo, hi = bs.lo, bs.hi
    noise = 100 * torch.finfo(dt).eps
    if warm is not None:
        a_lo, a_hi = bs.vars_from_rows(warm, n)
        clash = a_lo & a_hi
        a_lo, a_hi = a_lo & ~clash, a_hi & ~clash
    else:
        a_lo = torch.zeros(M, n, dtype=torch.bool, device=dev)
        a_hi = torch.zeros_like(a_lo)
    lo_s, hi_s = noise * (1 + lo.abs()), noise * (1 + hi.abs())
    qmax = q.abs().amax(-1, keepdim=True)
    z = torch.zeros_like(q)
    iters = torch.zeros(M, dtype=torch.long, device=dev)
    conv = torch.zeros(M, dtype=torch.bool, device=dev)
    L_all = None
    use_shared = torch.zeros(M, dtype=torch.bool, device=dev)
    work = torch.nonzero(bs.eligible).squeeze(1)
    Hinv = None
    for it in range(max_iter if work.numel() else 0):
        al, ah = a_lo[work], a_hi[work]
        held = al | ah
        qw, low, hiw = q[work], lo[work], hi[work]
        zb = torch.where(al, low, torch.where(ah, hiw, torch.zeros_like(qw)))
        if bs.shared and not bool(held.any()):
            # no member holds a bound: one shared solve
            if Hinv is None:
                Hinv = torch.cholesky_inverse(bs.LH)
            zw = -qw @ Hinv
            okw = torch.ones_like(held[:, 0])
            Lw = None
        else:
            Hw = H if H.dim() == 2 else H[work]
            Lw, okw = _masked_factor(Hw, held)
            f = (~held).to(dt)
            rhs = f * (-qw - _hmv(Hw, zb)) + zb
            zw = torch.cholesky_solve(rhs.unsqueeze(-1), Lw).squeeze(-1)
        Hw = H if H.dim() == 2 else H[work]
        mu = -(_hmv(Hw, zw) + qw)  # Σ_j c_j λ_j per variable; zero (up to rounding) on F
        ls = noise * (1 + (mu * held).abs().amax(-1, keepdim=True) + qmax[work])
        n_hi = torch.where(ah, mu > -ls, ~al & (zw - hiw > hi_s[work]))
        n_lo = torch.where(al, mu < ls, ~ah & (low - zw > lo_s[work]))
        same = (n_hi == ah).all(-1) & (n_lo == al).all(-1)
        stop = okw & same
        iters[work] += 1
        z[work] = zw
        if bool(stop.any()):
            sidx = work[stop]
            if Lw is None:
                use_shared[sidx] = True
            else:
                if L_all is None:
                    L_all = torch.zeros(M, n, n, dtype=dt, device=dev)
                L_all[sidx] = Lw[stop]
            conv[sidx] = True
        keep = ~stop
        a_hi[work[keep]] = n_hi[keep]
        a_lo[work[keep]] = n_lo[keep]
        work = work[keep]
        if work.numel() == 0:
            break
    if L_all is None:
        L_all = torch.zeros(M, n, n, dtype=dt, device=dev)
    held = a_lo | a_hi
    mu = -(_hmv(H, z) + q)
    active = bs.rows_from_vars(a_lo, a_hi)
    lam = (mu[:, bs.col] / bs.coef) * active
    pres, dres = residuals(d, z, lam.clamp(min=0), z.new_zeros(M, 0))
    ok = conv & bs.eligible & (pres <= tol) & (dres <= tol) & torch.isfinite(z).all(-1)
    ok = ok & (lam >= -tol * (1 + lam.abs().amax(-1, keepdim=True))).all(-1)
    fac = BoundFactor(bs, H, held, L_all, use_shared)
    return z, lam.clamp(min=0), active, iters, ok, fac
