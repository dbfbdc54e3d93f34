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

from typing import NamedTuple

import torch

from e2eqp_cli.qp._bound_factor import BoundFactor, SetFactor, _hmv
from e2eqp_cli.qp._checks import QPData, _Memo
from e2eqp_cli.qp._result import Adjoint, PathResult
from e2eqp_cli.qp._separable import bound_rows
from e2eqp_cli.qp.solver import MAX_ITER, SOLVED, residuals, weakly_active

assert (SOLVED, MAX_ITER) == (0, 1)  # bound_path_result's status is (~ok).long()


class BoundStructure:
    """Rows of a shared G that are c_j e_{col_j}ᵀ; per-member bounds lo, hi (M, n) from h."""

    def __init__(self, d: QPData, gs, hf):
        # gs (memoized with G): col, coef, up, and the (row, variable) index pairs of the upper
        # and of the lower rows
        self.col, self.coef, self.up, self.ur, self.uc, self.lr, self.lc, self.slot = gs
        # the per-member boxes depend on h alone (given G): often the same values call after
        # call (fixed input bounds in a rollout), so they are memoized on h (read-only tensors)
        g, bx = _BOX_MEMO.get(d.h, lambda h: (gs, _boxes(h, gs, d.n)))
        if g is not gs or bx[0].shape[1] != d.n:
            bx = _boxes(d.h.detach(), gs, d.n)
        self.lo, self.hi, self.lo_s, self.hi_s, self.eligible, self.full_m, self.work = bx
        self.shared = d.H.dim() == 2
        # shared H: its Cholesky factor, H⁻¹ and the stacked pair [H, H⁻¹] (None when batched)
        self.LH, self.Hinv, self.X2, self.Lmax, self.W = hf if self.shared else (None,) * 5

    def rows_from_vars(self, a_lo, a_hi):
        """(M, m) row activity from variable-level sets."""
        return torch.cat([a_lo, a_hi], 1).index_select(1, self.slot)

    def vars_from_rows(self, rows, n):
        # row j owns slot col_j (lower) or n + col_j (upper) of [a_lo, a_hi]: at most one row each
        a = torch.zeros(rows.shape[0], 2 * n, dtype=torch.bool, device=rows.device)
        a.index_copy_(1, self.slot, rows)
        a_lo, a_hi = a[:, :n], a[:, n:]
        return a_lo, a_hi


_G_MEMO, _H_MEMO, _BOX_MEMO = (_Memo(values_only=True) for _ in range(3))


def _boxes(h, gs, n):
    """lo, hi (M, n) from h; their noise margins lo_s, hi_s; eligible (M,): members whose box is
    strictly nonempty (lo < hi; the others take the general path); whether all are; the
    eligible members' indices."""
    _, coef, _, ur, uc, lr, lc, _ = gs
    M, dt, dev = h.shape[0], h.dtype, h.device
    bnd = h / coef
    lo = torch.full((M, n), float("-inf"), dtype=dt, device=dev)
    hi = torch.full((M, n), float("inf"), dtype=dt, device=dev)
    hi[:, uc] = bnd[:, ur]
    lo[:, lc] = bnd[:, lr]
    noise = 100 * torch.finfo(dt).eps
    lo_s, hi_s = noise * (1 + lo.abs()), noise * (1 + hi.abs())
    eligible = (lo < hi).all(-1)
    full_m = bool(eligible.all())
    work = torch.arange(M, device=dev) if full_m else torch.nonzero(eligible).squeeze(1)
    return lo, hi, lo_s, hi_s, eligible, full_m, work


def _g_structure(G):
    """(col, coef, up, upper rows, their variables, lower rows, their variables) of a bound-only
    G (see `solver.bound_rows`), else None."""
    cc = bound_rows(G)
    if cc is None:
        return None
    col, coef = cc
    up = coef > 0
    ur, lr = torch.nonzero(up).squeeze(1), torch.nonzero(~up).squeeze(1)
    return col, coef, up, ur, col[ur], lr, col[lr], col + G.shape[1] * up


def _h_factor(H):
    """(L, H⁻¹, X2, λ_max(H), I − H/λ_max) of a positive-definite shared H, else None; X2 stacks
    H and H⁻¹, each bordered by an identity block for the padded slots of SetFactor."""
    L, info = torch.linalg.cholesky_ex(H)
    if int(info) != 0:
        return None
    Hinv = torch.cholesky_inverse(L)
    Hinv = 0.5 * (Hinv + Hinv.T)
    Lmax = float(torch.linalg.eigvalsh(H)[-1])
    W = torch.eye(H.shape[0], dtype=H.dtype, device=H.device) - H / Lmax
    n = H.shape[0]
    X2 = torch.zeros(2, n + n // 2 + 1, n + n // 2 + 1, dtype=H.dtype, device=H.device)
    X2[0, :n, :n], X2[1, :n, :n] = H, Hinv
    X2[:, n:, n:] = torch.eye(n // 2 + 1, dtype=H.dtype, device=H.device)
    return L, Hinv, X2, Lmax, W


def bound_structure(d: QPData):
    """A BoundStructure for bound-only QPs with positive-definite H, else None."""
    if d.E is not None or d.G is None or d.G.dim() != 2:
        return None
    gs = _G_MEMO.get(d.G, _g_structure)
    if gs is None:
        return None
    if d.H.dim() == 2:
        hf = _H_MEMO.get(d.H, _h_factor)
        if hf is None:
            return None
    else:
        hf = None
        if not bool((torch.linalg.cholesky_ex(d.H)[1] == 0).all()):
            return None
    return BoundStructure(d, gs, hf)


def _cold_start(H, q, Hinv, W, Lmax, lo, hi, steps, a_lo=None, a_hi=None):
    """A guess of the active set: FISTA (projected gradient with Nesterov momentum, step 1/λ_max(H))
    from the clamped unconstrained minimizer; a variable is held where the iterate sits on a
    bound and the gradient pushes outward. Only a guess: the active-set iteration verifies it.
    A gradient step is y − (Hy + q)/λ_max = y W − q/λ_max with W = I − H/λ_max (shared)."""
    x = torch.clamp(-(q @ Hinv), lo, hi)
    if a_lo is not None:  # a warm start: its held variables start on their bounds
        x = torch.where(a_lo, lo, torch.where(a_hi, hi, x))
    qs = q * (-1.0 / Lmax)
    y, t = x, 1.0
    for _ in range(steps):
        xn = torch.clamp(torch.addmm(qs, y, W), lo, hi)
        tn = 0.5 * (1.0 + (1.0 + 4.0 * t * t) ** 0.5)
        y = torch.lerp(x, xn, 1.0 + (t - 1.0) / tn)  # xn + β (xn − x)
        x, t = xn, tn
    g = torch.addmm(q, x, H)
    return (x <= lo) & (g > 0), (x >= hi) & (g < 0)


def _step(H, Hinv, X2, al, ah, work, parts, noise):
    """One active-set step for the members `work` with sets (al, ah): the exact solve on the set,
    the next sets from the multipliers' signs and the bound violations, and which members' sets
    repeat (stop). Returns (SetFactor, z, next lower set, next upper set, stop)."""
    qw, low, hiw, los, his, qmw = parts
    held = al | ah
    zb = torch.where(al, low, torch.where(ah, hiw, 0.0))
    sf = SetFactor(H, Hinv, X2, held, work)
    zw = sf.solve(-qw, zb)
    if H.dim() == 2:
        mu = torch.addmm(qw, zw, H).neg_()  # Σ_j c_j λ_j per variable
    else:
        mu = -(_hmv(H[work], zw) + qw)
    ls = noise * (1 + (mu.abs() * held).amax(-1, keepdim=True) + qmw[:, :1])
    n_hi = torch.where(ah, mu > -ls, ~al & (zw - hiw > his))
    n_lo = torch.where(al, mu < ls, ~ah & (low - zw > los))
    stop = sf.ok & (n_hi == ah).all(-1) & (n_lo == al).all(-1)
    return sf, zw, n_lo, n_hi, stop


class BoundResult(NamedTuple):
    """The bound-only path's answer (torch or compiled)."""

    z: torch.Tensor  # (M, n)
    lam: torch.Tensor  # (M, m)
    active: torch.Tensor  # (M, m) bool (weakly active rows included when fac.weak_included)
    iters: torch.Tensor  # (M,) long
    ok: torch.Tensor  # (M,) bool: verified
    fac: BoundFactor  # the final sets' factors, for the adjoint
    residuals: tuple  # (pres, dres) of (z, λ)


def _initial_sets(d: QPData, bs: BoundStructure, warm, opts, parts, pack, noise):
    """The first sets (a_lo, a_hi) (M, n): the warm start's, or FISTA's guess from it or from
    scratch; and `first`, the warm guess's step when it already settled every working member."""
    M, n = d.M, d.n
    H, q, dev = d.H, d.q, d.q.device
    lo, hi = bs.lo, bs.hi
    Hinv, X2 = bs.Hinv, bs.X2
    full_m, work = bs.full_m, bs.work
    first = None  # the first step's result when it was taken on the warm guess
    if warm is not None:
        a_lo, a_hi = bs.vars_from_rows(warm, n)
        clash = a_lo & a_hi
        a_lo, a_hi = a_lo & ~clash, a_hi & ~clash
        if Hinv is not None and opts.warm_fista:
            # the warm guess first: where every (eligible) member's set repeats after one exact
            # solve on it, that step is the whole iteration and FISTA is skipped; otherwise the
            # guess seeds FISTA as before
            if work.numel():
                first = _step(H, Hinv, X2, a_lo if full_m else a_lo[work],
                              a_hi if full_m else a_hi[work], work,
                              parts if full_m else pack.unbind(1), noise)
                if not bool(first[4].all()):
                    first = None
            if first is None:
                a_lo, a_hi = _cold_start(H, q, Hinv, bs.W, bs.Lmax, lo, hi, opts.fista_steps, a_lo, a_hi)
    elif Hinv is not None:
        a_lo, a_hi = _cold_start(H, q, Hinv, bs.W, bs.Lmax, lo, hi, opts.fista_steps)
    else:
        a_lo = torch.zeros(M, n, dtype=torch.bool, device=dev)
        a_hi = torch.zeros_like(a_lo)
    return a_lo, a_hi, first


def _iterate(H, Hinv, X2, q, a_lo, a_hi, work, parts, pack, first, fac, max_iter, noise):
    """The active-set iteration of the members `work` from (a_lo, a_hi), updated in place to the
    final sets; the finished members' factors go to `fac`. Returns z, iterations, converged."""
    M, dev = q.shape[0], q.device
    if pack is None:
        pack = torch.stack(parts, 1)
    al, ah = a_lo[work], a_hi[work]
    z = torch.zeros_like(q)
    iters = torch.zeros(M, dtype=torch.long, device=dev)
    conv = torch.zeros(M, dtype=torch.bool, device=dev)
    done = torch.zeros(work.numel(), dtype=torch.bool, device=dev)  # of the current work list
    sf = None
    its = 0
    for its in range(1, (max_iter if work.numel() else 0) + 1):
        if first is not None:  # the warm guess's step, already taken
            sf, zw, n_lo, n_hi, stop = first
            first = None
        else:
            sf, zw, n_lo, n_hi, stop = _step(H, Hinv, X2, al, ah, work, pack.unbind(1), noise)
        done = done | stop
        nd = int(done.sum())
        if nd == work.numel():
            z[work] = zw
            break
        # members that stopped keep their set (their solve is repeated, not re-decided)
        ah = torch.where(done.unsqueeze(-1), ah, n_hi)
        al = torch.where(done.unsqueeze(-1), al, n_lo)
        if 2 * nd >= work.numel():
            # compact: the finished members leave with their factor
            fin = torch.nonzero(done).squeeze(1)
            z[work[fin]] = zw[fin]
            conv[work[fin]] = True
            iters[work] = its
            fac.pieces.append((work[fin], sf.take(done)))
            a_lo[work[fin]], a_hi[work[fin]] = al[fin], ah[fin]
            keep = ~done
            work, pack, al, ah, done = work[keep], pack[keep], al[keep], ah[keep], done[keep]
            # the remaining members' solve and factor (read after the loop when this was
            # its last iteration)
            zw, sf = zw[keep], sf.take(keep)
    if sf is not None:
        z[work] = zw
        conv[work] = done
        iters[work] = its
        a_lo[work], a_hi[work] = al, ah
        # every finished member of this list kept its set since it finished: sf is its factor
        # (members that did not finish are unverified and go to the general path)
        fac.pieces.append((work, sf))
    return z, iters, conv


def bound_pdas(d: QPData, bs: BoundStructure, warm, opts) -> BoundResult:
    """The torch bound-only active-set iteration (a `BoundResult`). `opts`: a SolverOptions (tol,
    active_set_iter, fista_steps, warm_fista)."""
    tol, max_iter = opts.tol, opts.active_set_iter
    M, n = d.M, d.n
    H, q = d.H, d.q
    dt, dev = q.dtype, q.device
    lo, hi = bs.lo, bs.hi
    noise = 100 * torch.finfo(dt).eps
    lo_s, hi_s = bs.lo_s, bs.hi_s
    Hinv, X2 = bs.Hinv, bs.X2
    qmax = q.abs().amax(-1, keepdim=True)
    # per-member data of the members still iterating, compacted together
    full_m, work = bs.full_m, bs.work
    parts = (q, lo, hi, lo_s, hi_s, qmax.expand(-1, n))
    pack = None if full_m else torch.stack(parts, 1)[work]  # stacked when the loop compacts
    a_lo, a_hi, first = _initial_sets(d, bs, warm, opts, parts, pack, noise)
    fac = BoundFactor(bs, H, Hinv, X2, a_lo | a_hi, M)
    if first is not None and full_m:
        # the warm guess held for every member: one step, its factor is the final one
        z, fac.pieces = first[1], [(work, first[0])]
        iters = torch.ones(M, dtype=torch.long, device=dev)
        conv = torch.ones(M, dtype=torch.bool, device=dev)
    else:
        z, iters, conv = _iterate(H, Hinv, X2, q, a_lo, a_hi, work, parts, pack, first, fac,
                                  max_iter, noise)
    held = a_lo | a_hi
    fac.held = held
    if fac.pieces:
        # one step of iterative refinement on the final sets
        res = (-q - _hmv(H, z)) * ~held
        dz = torch.nan_to_num(fac.solve(res, torch.zeros_like(q)), nan=0.0)
        z = z + dz * conv.unsqueeze(-1)
    return _verify(d, bs, z, a_lo, a_hi, iters, conv, fac, tol)


def _verify(d: QPData, bs: BoundStructure, z, a_lo, a_hi, iters, conv, fac, tol):
    """Multipliers from stationarity, their signs and the relative KKT residuals: the answer of
    a member counts only where all hold (the others take the general path)."""
    M = d.M
    mu = -(_hmv(d.H, z) + d.q)
    active = bs.rows_from_vars(a_lo, a_hi)
    lam = (mu.index_select(1, bs.col) / bs.coef) * active
    sign_ok = (lam >= -tol * (1 + lam.abs().amax(-1, keepdim=True))).all(-1)
    lam = lam.clamp(min=0)
    pres, dres = residuals(d, z, lam, z.new_zeros(M, 0))
    ok = conv & bs.eligible & sign_ok & (pres <= tol) & (dres <= tol) & torch.isfinite(z).all(-1)
    return BoundResult(z, lam, active, iters, ok, fac, (pres, dres))


def bound_path_result(d: QPData, r: BoundResult, tol) -> PathResult:
    """A BoundResult as a PathResult (weakly active rows added; unverified: MAX_ITER)."""
    active = r.active
    if not r.fac.weak_included:
        active = active | weakly_active(d, r.z, tol)
    status = (~r.ok).long()  # SOLVED (0) where verified, else MAX_ITER (1): cheaper than a where
    return PathResult(r.z, r.lam, r.z.new_zeros(d.M, 0), active, r.iters, status, r.residuals, r.fac)


class BoundTorchPath:
    """Bound-only G (shared), positive-definite H (shared or batched), no E: the torch iteration
    (any device). Unverified members fall back to the general path."""

    name = "bounds-torch"
    fallback = True

    @staticmethod
    def detect(d: QPData, opts):
        """A BoundStructure, else None."""
        return bound_structure(d) if opts.bounds_fast_path else None

    @staticmethod
    def forward(d: QPData, bs: BoundStructure, opts, warm) -> PathResult:
        return bound_path_result(d, bound_pdas(d, bs, warm, opts), opts.tol)

    @staticmethod
    def adjoint(fac: BoundFactor, gz, active, lam) -> Adjoint:
        u, v = fac.adjoint(gz, active, lam)
        return Adjoint(u, v, torch.ones(gz.shape[0], dtype=torch.bool, device=gz.device))
