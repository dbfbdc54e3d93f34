"""Elimination of shared equality constraints (null-space reduction, "condensing").

With a shared, full-row-rank E (p, n) the equalities are eliminated before the solve: a set B of
p basic variables with a well-conditioned square E_B is chosen, the other n − p variables
y = z_N stay, and

    z = Z y + Y b,   Z = P [−E_B⁻¹ E_N; I],   Y = P [E_B⁻¹; 0]      (P: back to z's order)

so that the QP in y has no equalities:  H_y = Zᵀ H Z,  q_y = Zᵀ (q + H Y b),  G_y = G Z,
h_y = h − G Y b. The basic variables are chosen among the variables that no inequality row
touches (a column-pivoted QR on those columns of E), so G Y = 0: the inequalities in y are
exactly G's columns of the free variables and h, with no densification and no cancellation in
h − G Y b. The sparse MPC form (states as variables, dynamics as equalities, bounds on inputs)
becomes exactly the condensed, bound-only problem and takes the bound fast path; E_B⁻¹ is the
state-transition map there.

The reduction is written in torch ops outside the solver's autograd node, so gradients with
respect to every argument (E and b included) are the chain rule through it: exact, not an
approximation. The multipliers of the equalities follow from stationarity on the basic
variables: E_Bᵀ ν = −(Hz + q + Gᵀλ)_B.

Not used (the general path solves the full KKT system instead) when E is batched, when the
untouched columns do not span E's rows (E rank-deficient, or inequalities on too many
variables: e.g. state bounds in the sparse MPC form), when their best basis is ill-conditioned
(cond(E_B) > 1e10 in float64, 1e4 in float32), or when p ≥ n. Measured on DUALC1 (Maros–Mészáros, every variable
bounded): eliminating through touched columns moved the objective by 3e-6 relative (multipliers
~3e6 amplify the rounding in h − G Y b), which is why touched columns are never basic.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from e2eqp_cli.qp._checks import _Memo
from e2eqp_cli.qp.solver import mv, rmv

_COND_MAX = {torch.float64: 1e10, torch.float32: 1e4}  # cond(E_B) above which E is kept


class Plan:
    """The basis of one E (detached values): basic / nonbasic indices and the maps Z, Y."""

    __slots__ = ("basic", "free", "Z", "Y", "S", "hy", "gy")

    def __init__(self, basic, free, Z, Y, S):
        self.basic, self.free, self.Z, self.Y, self.S = basic, free, Z, Y, S
        self.hy = _Memo(values_only=True)  # (H_y, pd, Yᵀ Hᵀ Z) for a shared H that needs no gradient
        self.gy = _Memo(values_only=True)  # G_y likewise


def choose_basis(E: np.ndarray, touched: np.ndarray, cond_max: float = 1e10):
    """p basic columns of E (p, n) among the columns no inequality touches (column-pivoted QR,
    Gram–Schmidt with re-orthogonalization). Returns the sorted basic indices, or None when
    those columns do not span E's rows or their best basis is ill-conditioned."""
    p, n = E.shape
    avail = list(np.flatnonzero(~touched))
    if len(avail) < p:
        return None
    R = E.astype(np.float64, copy=True)  # residual columns after projecting out the chosen ones
    scale = max(np.abs(E).max(), 1e-300)
    chosen: list[int] = []
    while len(chosen) < p:
        norms = np.linalg.norm(R[:, avail], axis=0)
        k = int(np.argmax(norms))
        if norms[k] <= 1e-9 * scale * np.sqrt(p):
            return None
        j = avail.pop(k)
        qv = R[:, j] / norms[k]
        R -= np.outer(qv, qv @ R)
        R -= np.outer(qv, qv @ R)  # twice is enough
        chosen.append(j)
    basic = np.sort(np.asarray(chosen))
    if np.linalg.cond(E[:, basic]) > cond_max:
        return None
    return basic


def _touched(G) -> np.ndarray:
    """Variables that some inequality row touches (G: (m, n), (M, m, n) or None)."""
    n = G.shape[-1]
    if G.shape[-2] == 0:
        return np.zeros(n, dtype=bool)
    nz = (G.detach() != 0).reshape(-1, n).any(0)
    return nz.cpu().numpy()


def _make_plan(E: torch.Tensor, G) -> Plan | None:
    """Z, Y from E (as given: the torch ops carry E's gradient when it has one)."""
    p, n = E.shape
    touched = np.zeros(n, dtype=bool) if G is None else _TOUCHED.get(G, _touched)
    basic = choose_basis(E.detach().cpu().double().numpy(), touched, _COND_MAX.get(E.dtype, 1e4))
    if basic is None:
        return None
    dev = E.device
    bi = torch.as_tensor(basic, device=dev)
    mask = torch.ones(n, dtype=torch.bool, device=dev)
    mask[bi] = False
    fi = torch.nonzero(mask).squeeze(1)
    EB, EN = E.index_select(1, bi), E.index_select(1, fi)
    X = torch.linalg.solve(EB, torch.cat([EN, torch.eye(p, dtype=E.dtype, device=dev)], 1))
    T, S = -X[:, : n - p], X[:, n - p:]
    order = torch.cat([bi, fi])
    inv = torch.empty_like(order)
    inv[order] = torch.arange(n, device=dev)
    Z = torch.cat([T, torch.eye(n - p, dtype=E.dtype, device=dev)], 0).index_select(0, inv)
    Y = torch.cat([S, torch.zeros(n - p, p, dtype=E.dtype, device=dev)], 0).index_select(0, inv)
    return Plan(bi, fi, Z, Y, S)


_PLAN = _Memo(values_only=True)
_TOUCHED = _Memo(values_only=True)


def plan_for(E, G):
    """The elimination plan of a shared E (None where it does not apply). Memoized on the values
    of E and on which variables G touches, unless E needs a gradient (then rebuilt each call)."""
    if E is None or E.dim() != 2 or E.shape[0] == 0 or E.shape[0] >= E.shape[1]:
        return None
    if E.requires_grad and torch.is_grad_enabled():
        return _make_plan(E, G)
    touched = _TOUCHED.get(G, _touched) if G is not None else np.zeros(E.shape[1], dtype=bool)
    memo = _PLAN.get(E, lambda Ed: {})
    key = touched.tobytes()
    if key not in memo:
        memo[key] = _make_plan(E.detach(), G)
    return memo[key]


def _pd(A) -> bool:
    return bool((torch.linalg.cholesky_ex(A.detach())[1] == 0).all())


class Reduced(NamedTuple):
    """The equality-free QP in y and the particular solution v = Y b (z = Z y + v)."""

    H: torch.Tensor  # (n−p, n−p) or (M, ·, ·)
    q: torch.Tensor  # (M, n−p)
    G: torch.Tensor | None  # (m, n−p) or (M, m, n−p)
    h: torch.Tensor | None  # (M, m)
    v: torch.Tensor  # (M, n)


def reduce(plan: Plan, H, q, G, h, b) -> Reduced | None:
    """The equality-free QP in y (see the module docstring); b and h as (M, ·). None when H_y
    is not positive definite (H singular on the null space of E: the reduced problem would have
    a family of solutions, the full KKT system picks one), so the caller takes the general path.

    Where H and E need no gradient (the rollout case: θ and x enter q, h, b), Yᵀ Hᵀ Z is
    memoized with H_y and the batch pays q_y = q Z + b (Yᵀ Hᵀ Z) instead of three products
    through H; where G and E need none, h_y = h, since G Y = 0 exactly (G is zero on the basic
    columns, Y on the free rows). Otherwise the products go through H and G, so that their
    gradients (G's on its zero columns included) are the chain rule's."""
    Z = plan.Z
    if H.dim() == 2 and not _needs_grad(H) and not Z.requires_grad:
        Hy, pd, K = plan.hy.get(H, lambda Hd: _reduced_h(Z, Hd) + (plan.Y.T @ Hd.T @ Z,))
    else:
        (Hy, pd), K = _reduced_h(Z, H), None
    if not pd:
        return None
    v = b @ plan.Y.T  # (M, n): the particular solution Y b
    qy = (q + mv(H, v)) @ Z if K is None else q @ Z + b @ K
    if G is None:
        return Reduced(Hy, qy, None, None, v)
    if G.dim() == 2 and not _needs_grad(G) and not Z.requires_grad:
        return Reduced(Hy, qy, plan.gy.get(G, lambda Gd: Gd @ Z), h, v)
    return Reduced(Hy, qy, G @ Z, h - mv(G, v), v)


def _needs_grad(x) -> bool:
    return x.requires_grad and torch.is_grad_enabled()


def _reduced_h(Z, H):
    """(Zᵀ H Z symmetrized, whether it is positive definite)."""
    Hy = _sym(Z.T @ H @ Z)
    return Hy, _pd(Hy)


def _sym(A):
    return 0.5 * (A + A.transpose(-1, -2))


def equality_multipliers(plan: Plan, H, q, G, z, lam):
    """ν from E_Bᵀ ν = −(Hz + q + Gᵀλ)_B (detached)."""
    r = mv(H.detach(), z.detach()) + q.detach()
    if G is not None:
        r = r + rmv(G.detach(), lam)
    return -(r.index_select(1, plan.basic) @ plan.S.detach())
