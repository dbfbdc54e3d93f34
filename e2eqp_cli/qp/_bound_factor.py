"""Factorizations of the bound-only path's masked systems (torch): one padded batched Cholesky per
set of held variables (`SetFactor`), and the final sets of a batch with its adjoint (`BoundFactor`).
See `_bounds` for the method."""

from __future__ import annotations

import torch

from e2eqp_cli.qp._separable import owning_rows


def _hmv(H, x):
    return x @ H if H.dim() == 2 else torch.matmul(H, x.unsqueeze(-1)).squeeze(-1)


def _gather_sq(H, idx, valid):
    """H[idx, idx] per member (H shared or batched), identity on padded slots."""
    if H.dim() == 2:
        P = H[idx.unsqueeze(-1), idx.unsqueeze(-2)]
    else:
        P = torch.gather(torch.gather(H, 1, idx.unsqueeze(-1).expand(-1, -1, H.shape[-1])), 2,
                         idx.unsqueeze(-2).expand(-1, idx.shape[1], -1))
    return _pad_identity(P, valid)


def _pad_identity(P, valid):
    P = P.masked_fill(~(valid.unsqueeze(-1) & valid.unsqueeze(-2)), 0.0)
    P.diagonal(dim1=-2, dim2=-1).add_(~valid)
    return P


class SetFactor:
    """Solves  z_A = zb_A,  H_FF z_F = r_F − H_FA zb_A  for members `rows` with set `held`.

    A member with |F| ≤ |A| (or a batched H) factors the reduced |F|×|F| matrix H_FF; one with
    |A| < |F| and a shared H factors the |A|×|A| Schur complement (H⁻¹)_AA instead:
    z = H⁻¹r + (H⁻¹)_{:,A} ν with (H⁻¹)_AA ν = zb_A − (H⁻¹r)_A. Both kinds share one padded
    batched factorization (size: the largest min(|A|, |F|); identity on padded slots), gathered
    from the stacked pair X2 = [H, H⁻¹] with one index per member.
    """

    def __init__(self, H, Hinv, X2, held, rows):
        self.H, self.Hinv, self.X2, self.held, self.rows = H, Hinv, X2, held, rows
        k, n = held.shape
        nh = held.sum(-1)
        if Hinv is not None:
            useA = 2 * nh < n
            sel = held == useA.unsqueeze(-1)  # A for useA members, F for the others
            cnt = torch.where(useA, nh, n - nh)
            na = int(useA.sum())
            self.anyA, self.anyF = na > 0, na < k
        else:
            useA, sel, cnt = None, ~held, n - nh
            self.anyA, self.anyF = False, True
        self.useA = useA
        kk = int(cnt.max()) if k else 0
        self.L = None
        self.ok = torch.ones(k, dtype=torch.bool, device=held.device)
        if kk == 0:
            return
        self.idx = idx = torch.argsort((~sel).to(torch.int8), dim=1, stable=True)[:, :kk]
        valid = torch.arange(kk, device=held.device) < cnt.unsqueeze(-1)
        if Hinv is not None:
            # X2 is [H, H⁻¹] bordered by an identity block: padded slot p reads the dummy
            # variable n + p, so the gathered matrix needs no masking
            N = X2.shape[-1]
            im = torch.where(valid, idx, torch.arange(n, n + kk, device=idx.device))
            flat = im.unsqueeze(-1) * N + im.unsqueeze(-2)
            flat += (useA.to(torch.long) * (N * N))[:, None, None]
            P = X2.view(-1).take(flat)
        else:
            P = _gather_sq(H if H.dim() == 2 else H[rows], idx, valid)
        self.L, info = torch.linalg.cholesky_ex(P)
        self.ok = info == 0
        self.vf = valid.to(P.dtype)

    def take(self, keep):
        """The factor restricted to the members `keep` (a bool mask over `rows`)."""
        f = SetFactor.__new__(SetFactor)
        f.H, f.Hinv, f.X2 = self.H, self.Hinv, self.X2
        f.held, f.rows, f.ok = self.held[keep], self.rows[keep], self.ok[keep]
        f.useA = None if self.useA is None else self.useA[keep]
        f.anyA, f.anyF, f.L = self.anyA, self.anyF, self.L
        if self.L is not None:
            f.idx, f.vf, f.L = self.idx[keep], self.vf[keep], self.L[keep]
        return f

    def solve(self, r, zb):
        """r, zb: (k, n) for the members `rows` (in that order)."""
        held, Hinv = self.held, self.Hinv
        if Hinv is None:
            H = self.H if self.H.dim() == 2 else self.H[self.rows]
            if self.L is None:
                return zb.clone()
            full = r - _hmv(H, zb)
        else:
            z0 = r @ Hinv if self.anyA or self.L is None else None
            if self.L is None:
                return torch.where(held, zb, z0)
            if not self.anyA:
                full = r - zb @ self.H
            elif not self.anyF:
                full = zb - z0
            else:
                full = torch.where(self.useA.unsqueeze(-1), zb - z0, r - zb @ self.H)
        rhs = full.gather(1, self.idx) * self.vf
        y = torch.cholesky_solve(rhs.unsqueeze(-1), self.L).squeeze(-1) * self.vf
        s = torch.zeros_like(r).scatter_(1, self.idx, y)
        if not self.anyA:
            return torch.where(held, zb, s)
        zA = torch.addmm(z0, s, Hinv)
        if not self.anyF:
            return torch.where(held, zb, zA)
        return torch.where(held, zb, torch.where(self.useA.unsqueeze(-1), zA, s))


class BoundFactor:
    """The factors of the final sets, as a list of (members, SetFactor) from the iterations."""

    weak_included = False  # whether the active rows returned with it hold the weakly active ones

    def __init__(self, bs, H, Hinv, X2, held, M):  # bs: a _bounds.BoundStructure
        self.bs, self.H, self.Hinv, self.X2, self.held, self.M = bs, H, Hinv, X2, held, M
        self.pieces = []

    def solve(self, r, zb):
        if len(self.pieces) == 1 and self.pieces[0][0].numel() == self.M:
            return self.pieces[0][1].solve(r, zb)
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
                    keep.append((rows[k], f.take(k)))
            keep.append((idx, SetFactor(self.H, self.Hinv, self.X2, held[idx], idx)))
            self.pieces, self.held = keep, held

    def adjoint(self, gz, active, lam):
        """[u; v] for the KKT system on the row set `active` (M, m); λ (M, m) picks the row of
        a variable held by two rows (`solver.owning_rows`)."""
        bs = self.bs
        n = gz.shape[1]
        a_lo, a_hi = bs.vars_from_rows(active, n)
        held = a_lo | a_hi
        self.refactor(held)
        u = self.solve(gz * ~held, torch.zeros_like(gz))
        u = torch.nan_to_num(u, nan=0.0)  # members not on this path are overwritten
        w = gz - _hmv(self.H, u)
        own = owning_rows(active, lam, bs.col, bs.up, n)
        v = own * w.index_select(1, bs.col) / bs.coef
        return u, v
