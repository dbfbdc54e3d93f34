"""Separable QPs (diagonal H, bound-only shared G, no E): the closed form, a clamp; and the
helpers on bound rows that the bound-only path and the backward pass share.

Forward: z = clamp(−q/diag(H), lower, upper), λ from stationarity. Adjoint: u = g/diag(H) on free
variables and 0 on held ones, v_j = g_i / c_j for the row j = c_j e_iᵀ that holds variable i.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from e2eqp_cli.qp._checks import QPData, _Memo
from e2eqp_cli.qp._result import Adjoint, PathResult
from e2eqp_cli.qp.solver import PRIMAL_INFEASIBLE, SOLVED


def bound_rows(G: torch.Tensor):
    """(col, coef) when every row of G is c_j e_{col_j}ᵀ with ≤ one upper and one lower row per
    variable, else None."""
    nz = G != 0
    if not bool((nz.sum(1) == 1).all()):
        return None
    col = nz.to(torch.int64).argmax(1)
    coef = G.gather(1, col[:, None]).squeeze(1)
    n = G.shape[1]
    up = torch.bincount(col[coef > 0], minlength=n)
    lo = torch.bincount(col[coef < 0], minlength=n)
    if bool((up > 1).any()) or bool((lo > 1).any()):
        return None
    return col, coef


def owning_rows(active, lam, col, up, n: int):
    """The rows that carry their variable's adjoint in the backward pass: every active row,
    except that a variable held by two active rows (both bounds weakly active, or a box
    narrower than the tolerance) gives it to the row with the larger multiplier λ (the upper
    row on a tie): that is the bound the solution actually rests on."""
    a = active.to(lam.dtype)
    M = a.shape[0]
    cnt = a.new_zeros(M, n).index_add_(1, col, a)
    both = cnt.index_select(1, col) >= 2
    lam_a = lam * a
    other = a.new_zeros(M, n).index_add_(1, col, lam_a).index_select(1, col) - lam_a
    wins = torch.where(up, lam_a >= other, lam_a > other)
    return active & (~both | wins)


def _opposite_pairs(G):
    """(j, k), j < k: the row pairs of G with G_k = −c·G_j, c > 0 (a two-sided constraint, e.g.
    both bounds of one variable)."""
    nrm = G.norm(dim=1, keepdim=True)
    U = G / torch.where(nrm > 0, nrm, torch.ones_like(nrm))
    C = U @ U.T
    eps = 1e3 * torch.finfo(G.dtype).eps
    j, k = torch.nonzero(torch.triu(C <= -1.0 + eps, diagonal=1), as_tuple=True)
    return j, k


_PAIRS_MEMO = _Memo(values_only=True)


def one_of_opposite_rows(G, active, lam):
    """The active set for the backward pass: of two active rows that are opposite multiples of
    each other (their constraint holds at equality from both sides, e.g. a box narrower than
    the tolerance), only the one with the larger λ stays (the first on a tie). Keeping both
    makes the KKT matrix singular, and its regularized solve splits the adjoint between them."""
    if G is None or G.dim() != 2 or not bool(active.any()):
        return active
    j, k = _PAIRS_MEMO.get(G, _opposite_pairs)
    if j.numel() == 0:
        return active
    both = active[:, j] & active[:, k]
    if not bool(both.any()):
        return active
    lose_k = both & (lam[:, j] >= lam[:, k])
    active = active.clone()
    active[:, k] &= ~lose_k
    active[:, j] &= ~(both & ~lose_k)
    return active


def _positive_diagonal(H) -> bool:
    Hd = torch.diagonal(H, dim1=-2, dim2=-1)
    return not (bool((H - torch.diag_embed(Hd)).abs().amax() > 0) or not bool((Hd > 0).all()))


_DIAG_MEMO = _Memo(values_only=True)


def separable_structure(d: QPData):
    """Detect diag(H) with bound-only shared G (≤ one upper and one lower row per variable), no E.

    Returns (Hdiag, col (m,), coef (m,)) or None.
    """
    if d.E is not None or d.G is None or d.G.dim() != 2:
        return None
    H = d.H
    # a shared H is often the same values call after call (a rollout): its test is memoized
    if not (_DIAG_MEMO.get(H, _positive_diagonal) if H.dim() == 2 else _positive_diagonal(H)):
        return None
    Hd = torch.diagonal(H, dim1=-2, dim2=-1)
    struct = bound_rows(d.G)
    if struct is None:
        return None
    col, coef = struct
    return Hd, col, coef


class SeparableResult(NamedTuple):
    z: torch.Tensor  # (M, n)
    lam: torch.Tensor  # (M, m)
    active: torch.Tensor  # (M, m) bool
    status: torch.Tensor  # (M,) long: SOLVED, or PRIMAL_INFEASIBLE for an empty box


def separable_solve(d: QPData, struct, tol: float) -> SeparableResult:
    """z = clamp(-q/diag(H), lower, upper), with λ from stationarity."""
    Hd, col, coef = struct
    M, n = d.M, d.n
    dt, dev = d.q.dtype, d.q.device
    bnd = d.h / coef  # (M, m): the bound value of each row
    up_rows = coef > 0
    U = torch.full((M, n), float("inf"), dtype=dt, device=dev)
    Lo = torch.full((M, n), float("-inf"), dtype=dt, device=dev)
    if bool(up_rows.any()):
        U[:, col[up_rows]] = bnd[:, up_rows]
    if bool((~up_rows).any()):
        Lo[:, col[~up_rows]] = bnd[:, ~up_rows]
    z0 = -d.q / Hd
    z = torch.minimum(torch.maximum(z0, Lo), U)
    # an empty box: lo above hi beyond the tolerance (a box with lo = hi built from scaled rows can
    # come out inverted by an ulp; the clamp's z = hi then meets both rows within tol)
    feasible = (Lo - U <= tol * (1 + torch.maximum(Lo.abs(), U.abs()))).all(-1)
    zc = z[:, col]  # (M, m)
    active = (coef * zc - d.h) >= -10 * tol * (1 + d.h.abs())
    r = -(Hd * z + d.q)  # (M, n): Σ coef_i λ_i on each column
    # a variable held by both bounds: the clamp gives the multiplier to the row whose sign matches
    lam = (r[:, col] / coef).clamp(min=0) * active
    status = torch.where(feasible, SOLVED, PRIMAL_INFEASIBLE)
    return SeparableResult(z, lam, active, status)


class SeparablePath:
    """Diagonal positive H, bound-only shared G, no E: the closed form (no fallback)."""

    name = "separable"
    fallback = False

    @staticmethod
    def detect(d: QPData, opts):
        """(diag H, col, coef) when the batch is separable, else None."""
        return separable_structure(d)

    @staticmethod
    def forward(d: QPData, sep, opts, warm) -> PathResult:
        r = separable_solve(d, sep, opts.tol)
        M = d.M
        iters = torch.ones(M, dtype=torch.long, device=d.q.device)
        return PathResult(r.z, r.lam, r.z.new_zeros(M, 0), r.active, iters, r.status, None, sep)

    @staticmethod
    def adjoint(sep, gz, active, lam) -> Adjoint:
        Hd, col, coef = sep
        cnt = torch.zeros_like(gz).index_add_(1, col, active.to(gz.dtype))
        # a variable held by two bounds: the row with the larger λ takes the whole adjoint
        own = owning_rows(active, lam, col, coef > 0, gz.shape[1])
        u = torch.where(cnt > 0, torch.zeros_like(gz), gz / Hd)
        v = own * gz[:, col] / coef
        return Adjoint(u, v, torch.ones(gz.shape[0], dtype=torch.bool, device=gz.device))
