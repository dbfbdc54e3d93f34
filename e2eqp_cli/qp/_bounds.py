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


def _compress(sel):
    """Indices (k, kk) of the selected variables first (distinct, padded with unselected ones)
    and the validity mask (k, kk), kk = the largest count."""
    cnt = sel.sum(-1)
    kk = int(cnt.max())
    idx = torch.argsort((~sel).to(torch.int8), dim=1, stable=True)[:, :kk]
    valid = torch.arange(kk, device=sel.device) < cnt[:, None]
    return idx, valid


def _gather_sq(H, idx, valid):
    """H[idx, idx] per member, identity on padded slots."""
    if H.dim() == 2:
        P = H[idx.unsqueeze(-1), idx.unsqueeze(-2)]
    else:
        P = torch.gather(torch.gather(H, 1, idx.unsqueeze(-1).expand(-1, -1, H.shape[-1])), 2,
                         idx.unsqueeze(-2).expand(-1, idx.shape[1], -1))
    vf = valid.to(H.dtype)
    return P * (vf.unsqueeze(-1) * vf.unsqueeze(-2)) + torch.diag_embed(1.0 - vf)


class SetFactor:
    """Solves  z_A = zb_A,  H_FF z_F = r_F − H_FA zb_A  for members `rows` with set `held`.

    A member with |F| ≤ |A| (or a batched H) factors the reduced |F|×|F| matrix H_FF; one with
    |A| < |F| and a shared H factors the |A|×|A| Schur complement (H⁻¹)_AA instead:
    z = H⁻¹r + (H⁻¹)_{:,A} ν with (H⁻¹)_AA ν = zb_A − (H⁻¹r)_A. Sizes are padded to the
    largest count in each group (identity on padded slots).
    """

    def __init__(self, H, Hinv, held, rows):
        self.H, self.Hinv, self.held, self.rows = H, Hinv, held, rows
        nf = (~held).sum(-1)
        useF = (nf <= held.shape[1] - nf) if Hinv is not None else torch.ones_like(nf, dtype=torch.bool)
        self.parts = []
        self.ok = torch.ones(held.shape[0], dtype=torch.bool, device=held.device)
        for kind, sel_m in (("F", useF), ("A", ~useF)):
            if not bool(sel_m.any()):
                continue
            mi = torch.nonzero(sel_m).squeeze(1)
            sub = ~held[mi] if kind == "F" else held[mi]
            if not bool(sub.any()):  # nothing to solve for: z = zb (F empty) or z = H⁻¹r (A empty)
                self.parts.append((kind, mi, None, None, None))
                continue
            idx, valid = _compress(sub)
            Hs = H if H.dim() == 2 else H[rows[mi]]
            P = _gather_sq(Hs if kind == "F" else Hinv, idx, valid)
            L, info = torch.linalg.cholesky_ex(P)
            self.ok[mi] = info == 0
            self.parts.append((kind, mi, idx, valid, L))

    def solve(self, r, zb):
        """r, zb: (k, n) for the members `rows` (in that order)."""
        z = torch.empty_like(r)
        H = self.H if self.H.dim() == 2 else self.H[self.rows]
        for kind, mi, idx, valid, L in self.parts:
            rr, zz = r[mi], zb[mi]
            if kind == "F":
                Hm = H if H.dim() == 2 else H[mi]
                if idx is None:
                    z[mi] = zz
                    continue
                rhs = (rr - _hmv(Hm, zz)).gather(1, idx) * valid
                y = torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)
                z[mi] = zz.scatter(1, idx, torch.where(valid, y, zz.gather(1, idx)))
            else:
                z0 = rr @ self.Hinv
                if idx is None:
                    z[mi] = z0
                    continue
                rhs = (zz - z0).gather(1, idx) * valid
                nu = torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1) * valid
                zm = z0 + torch.bmm(nu.unsqueeze(1), self.Hinv[idx]).squeeze(1)
                z[mi] = torch.where(self.held[mi], zz, zm)
        return z


class BoundFactor:
    """The factors of the final sets, as a list of (members, SetFactor) from the iterations."""

    def __init__(self, bs: BoundStructure, H, Hinv, held, M):
        self.bs, self.H, self.Hinv, self.held, self.M = bs, H, Hinv, held, M
        self.pieces = []

    def solve(self, r, zb):
        z = torch.full_like(r, float("nan"))
        for rows, f in self.pieces:
            z[rows] = f.solve(r[rows], zb[rows])
        return z

    def refactor(self, held):
        """Re-factor the members whose set differs from `held` (weakly active rows added)."""
        diff = (held != self.held).any(-1)
        if bool(diff.any()):
            idx = torch.nonzero(diff).squeeze(1)
            keep = []
            for rows, f in self.pieces:
                k = ~diff[rows]
                if bool(k.all()):
                    keep.append((rows, f))
                elif bool(k.any()):
                    keep.append((rows[k], SetFactor(self.H, self.Hinv, held[rows[k]], rows[k])))
            keep.append((idx, SetFactor(self.H, self.Hinv, held[idx], idx)))
            self.pieces, self.held = keep, held

    def adjoint(self, gz, active):
        """[u; v] for the KKT system on the row set `active` (M, m)."""
        bs = self.bs
        n = gz.shape[1]
        a_lo, a_hi = bs.vars_from_rows(active, n)
        held = a_lo | a_hi
        self.refactor(held)
        u = self.solve(gz * ~held, torch.zeros_like(gz))
        u = torch.nan_to_num(u, nan=0.0)  # members not on this path are overwritten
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
    Hinv = torch.cholesky_inverse(bs.LH) if bs.shared else None
    if Hinv is not None:
        Hinv = 0.5 * (Hinv + Hinv.T)
    fac = BoundFactor(bs, H, Hinv, a_lo | a_hi, M)
    work = torch.nonzero(bs.eligible).squeeze(1)
    last = None
    for it in range(max_iter if work.numel() else 0):
        full = work.numel() == M
        pick = (lambda x: x) if full else (lambda x: x[work])
        al, ah = pick(a_lo), pick(a_hi)
        held = al | ah
        qw, low, hiw = pick(q), pick(lo), pick(hi)
        zb = torch.where(al, low, torch.where(ah, hiw, torch.zeros_like(qw)))
        sf = SetFactor(H, Hinv, held, work)
        zw = sf.solve(-qw, zb)
        mu = -(_hmv(H if H.dim() == 2 else pick(H), zw) + qw)  # Σ_j c_j λ_j per variable
        ls = noise * (1 + (mu * held).abs().amax(-1, keepdim=True) + pick(qmax))
        n_hi = torch.where(ah, mu > -ls, ~al & (zw - hiw > pick(hi_s)))
        n_lo = torch.where(al, mu < ls, ~ah & (low - zw > pick(lo_s)))
        stop = sf.ok & (n_hi == ah).all(-1) & (n_lo == al).all(-1)
        iters[work] += 1
        z[work] = zw
        conv[work] = stop
        if bool(stop.all()):
            last = sf if it == 0 else None
            break
        keep = ~stop
        a_hi[work[keep]] = n_hi[keep]
        a_lo[work[keep]] = n_lo[keep]
        work = work[keep]
    if last is not None and work.numel() == M:
        fac.pieces.append((work, last))
    elif bool(conv.any()):
        # one factorization of every converged member's final set (for refinement and backward)
        cidx = torch.nonzero(conv).squeeze(1)
        fac.pieces.append((cidx, SetFactor(H, Hinv, (a_lo | a_hi)[cidx], cidx)))
    held = a_lo | a_hi
    fac.held = held
    if fac.pieces:
        # one step of iterative refinement on the final sets
        cidx = torch.nonzero(conv).squeeze(1)
        res = (-q[cidx] - _hmv(H if H.dim() == 2 else H[cidx], z[cidx])) * ~held[cidx]
        dz = torch.nan_to_num(fac.solve(torch.zeros_like(q).index_copy(0, cidx, res), torch.zeros_like(q)), nan=0.0)
        z = z + dz * conv[:, None]
    mu = -(_hmv(H, z) + q)
    active = bs.rows_from_vars(a_lo, a_hi)
    lam = (mu[:, bs.col] / bs.coef) * active
    pres, dres = residuals(d, z, lam.clamp(min=0), z.new_zeros(M, 0))
    ok = conv & bs.eligible & (pres <= tol) & (dres <= tol) & torch.isfinite(z).all(-1)
    ok = ok & (lam >= -tol * (1 + lam.abs().amax(-1, keepdim=True))).all(-1)
    return z, lam.clamp(min=0), active, iters, ok, fac
