"""The compiled dual path when its dual is a bound QP: m ≤ r inequality rows, equalities eliminated.

In the reduced coordinates of `_dual._Factor` (z = P b + T w; objective ½‖w‖² + gᵀw with
g = Tᵀq; rows C w ≤ h' with C = G T, h' = h − (GP) b) the dual problem is

    min_{λ ≥ 0}  ½ λᵀ D λ + cᵀλ,    D = C Cᵀ (m × m),   c = h' + C g,   and   w = −g − Cᵀλ.

With at most r = n − p rows of full rank, D is positive definite, and the dual is a bound-only
QP with a batch-shared Hessian: the compiled bound kernel (`_fast_batch`: PDAS, then its monotone
primal active-set method) solves it per member with factors of size ≤ m/2 instead of the
Goldfarb–Idnani QR updates of size r (`_dual_kernel`). Measured at (n, m) = (100, 60), M = 1024:
forward 31 ms against 163 ms. The rows are scaled to unit norm first (λ = S λ̃, S = diag(1/‖c_a‖):
the bound QP in λ̃ has the Hessian S D S, whose condition depends on the angles between rows, not
their scales), and it is used when cond(S D S) ≤ `COND` (its rounding, cond·eps, stays below the
verification tolerance).

Every member is then verified as the Goldfarb–Idnani members are (`_dual_batch._residuals`, the
relative KKT residuals of (z, λ, ν) in the original coordinates; weakly active rows from the
slack of G z ≤ h), and row by row: each row feasible, and each row of the set held at equality,
to tol relative to that row's own scale (1 + max(|g_aᵀz|, |h_a|)). The bound kernel's margins are
relative to the largest |c̃| of the member, so one loose row with a huge h (a big-M bound) would let
the other rows' slacks err by ~1e-16·h_big, which the batch-wide relative residual (divided by that
same h) does not see; Goldfarb–Idnani keeps per-row margins. A batch with a member not verified
here goes to the Goldfarb–Idnani kernel, whole (`_dual.kernel_solve`), which decides its statuses
as before.

Backward: the bound adjoint of the dual (`_bound_batch.adjoint`) with the dual's held set the rows
outside the primal set A (A: the dual's free rows and the weakly active rows, the layer's
convention of holding those at equality): u_λ = 0 off A, D_AA u_λ,A = −C_A Tᵀg (through the scaled
dual: u_λ = S ũ_λ); then
v_A = −u_λ,A, u = T(Tᵀg + Cᵀu_λ) and, for eliminated equalities, v_E = Pᵀ(g − G_Aᵀ v_A): the
solution of the KKT system on A that `_dual_adjoint` solves with the QR factors.
"""

from __future__ import annotations

import numpy as np

from e2eqp_cli.qp import _bound_batch, _bounds_kernel, _fast_batch, _kernel
from e2eqp_cli.qp._dual_batch import _outputs, _residuals, tmul
from e2eqp_cli.qp._threads import claim, piece, prange, run
from e2eqp_cli.qp._threads import njit as _njit
from e2eqp_cli.qp._threads import pjit as _pjit

COND = 1e6  # cond(D) up to which the dual's bound QP is solved
_NOISE = 100 * float(np.finfo(np.float64).eps)  # the bound kernel's margins, as `_fast` in float64


class Dual:
    """S D S = S C Cᵀ S and its inverse of a `_dual._Factor` whose dual is a bound QP (`ok`), for
    every call; s = diag(S), the inverse row norms of C."""

    def __init__(self, tup, cn, m: int, r: int, pk: int):
        self.ok = False
        if pk or m == 0 or m > r or not (_kernel.HAVE_NUMBA and _bounds_kernel.ready(np.float64)):
            return
        self.s = np.ascontiguousarray(1.0 / cn[:m])
        Mc = tup[9] * self.s[:, None] * self.s[None, :]  # Ct Ct[:m]ᵀ: with no kept equality rows, D
        D = np.ascontiguousarray(0.5 * (Mc + Mc.T))
        ev = np.linalg.eigvalsh(D)
        if not (ev[0] > 0 and ev[-1] <= COND * ev[0]):
            return
        Di = np.linalg.inv(D)
        self.D, self.Dinv = D, np.ascontiguousarray(0.5 * (Di + Di.T))
        self.col, self.coef = np.arange(m, dtype=np.int64), -np.ones(m)  # the rows −λ ≤ 0
        self.ok = True


class Factors:
    """A batch's final dual sets (the bound kernel's factors) for the adjoint."""

    def __init__(self, db: Dual, held, useA, kk, idx, L, mu):
        self.db, self.held, self.useA, self.kk, self.idx, self.L, self.mu = db, held, useA, kk, idx, L, mu


def solve(db: Dual, tup, m, pe, q, h, b, warm, tol, max_steps, pdas_iter, round32, threads):
    """`_dual.kernel_solve`'s outputs (z, λν, active, status, steps, pres, dres, Factors) for every
    member through the dual's bound QP, or None when a member is not verified."""
    M, n = q.shape
    r = tup[3].shape[1]
    c, w0 = np.empty((M, m)), np.empty((M, r))
    run(_pre, _pre_parallel, (tup, m, pe, q, h, b, db.s, c, w0), threads, M)
    k = max(m // 2, 1)  # the bound kernel's factors are at most ⌊m/2⌋ square
    lam, mu, act_d = np.empty((M, m)), np.empty((M, m)), np.empty((M, m), np.bool_)
    held, useA, kk = np.empty((M, m), np.bool_), np.empty(M, np.bool_), np.empty(M, np.int64)
    idx, L, iters = np.empty((M, k), np.int64), np.empty((M, k, k)), np.empty(M, np.int64)
    bp, bd, ok = np.empty(M), np.empty(M), np.empty(M, np.bool_)
    use_warm = warm is not None
    wd = np.ascontiguousarray(~warm) if use_warm else np.zeros((1, 1), np.bool_)  # held: rows out of the set
    run(_fast_batch.solve, _fast_batch.solve_parallel,
        (db.D, db.Dinv, c, np.zeros((M, m)), wd, use_warm, db.col, db.coef, _NOISE, 1.0, pdas_iter,
         max_steps, tol, lam, mu, act_d, held, useA, kk, idx, L, iters, bp, bd, ok), threads, M)
    if not ok.all():
        return None
    p = b.shape[1]
    z, lo, active = np.empty((M, n)), np.empty((M, m + p)), np.empty((M, m), np.bool_)
    pres, dres, rows = np.empty(M), np.empty(M), np.empty(M)
    run(_post, _post_parallel, (tup, m, pe, q, h, b, db.s, w0, lam, held, tol, round32, z, lo, active, pres, dres,
                                rows), threads, M)
    if not (pres.max() <= tol and dres.max() <= tol and rows.max() <= tol and np.isfinite(z).all()):
        return None
    steps = np.maximum(iters - 1, 0)  # `kernel_result` counts the first set's solve
    return (z, lo, active, np.zeros(M, np.int64), steps, pres, dres, Factors(db, held, useA, kk, idx, L, mu))


def adjoint(fs: Factors, tup, m, pe, g, active, threads):
    """[u; v] of every member (module docstring): u (M, n), v (M, m + pe), float64 numpy."""
    M, n = g.shape
    r = tup[3].shape[1]
    db = fs.db
    gw, gl = np.empty((M, r)), np.empty((M, m))
    run(_adj_pre, _adj_pre_parallel, (tup, m, g, db.s, gw, gl), threads, M)
    ul, vl, ok = np.empty((M, m)), np.empty((M, m)), np.empty(M, np.bool_)
    held_d = np.ascontiguousarray(~active)  # the dual's held rows: those outside the primal set
    run(_bound_batch.adjoint, _bound_batch.adjoint_parallel,
        (db.D, db.Dinv, fs.held, fs.useA, fs.kk, fs.idx, fs.L, held_d, fs.mu, db.col, db.coef, gl, ul, vl, ok),
        threads, M)
    u, v = np.empty((M, n)), np.empty((M, m + pe))
    run(_adj_post, _adj_post_parallel, (tup, m, pe, g, gw, db.s, ul, u, v), threads, M)
    u[~ok], v[~ok] = np.nan, np.nan  # a failed factor: the member contributes zero (the caller's rule)
    return u, v


# ----------------------------------------------------------------------------- per member (numba)

@_kernel._njit
def _pre_members(tup, m, pe, q, h, b, s, c, w0, lo, hi):
    """w₀ = −Tᵀq and the scaled c = S(h − (GP)b − C w₀) of members lo..hi."""
    T, GP, Ct = tup[3], tup[5], tup[7]
    n, r = T.shape
    for mi in range(np.uint64(lo), np.uint64(hi)):  # unsigned: no negative-index wraparound (`_threads`)
        wm = w0[mi]
        tmul(T, q[mi], wm, -1.0)
        for a in range(m):
            v = h[mi, a]
            for j in range(pe):
                v -= GP[a, j] * b[mi, j]
            for j in range(r):
                v -= Ct[a, j] * wm[j]
            c[mi, a] = v * s[a]


@_njit
def _pre(tup, m, pe, q, h, b, s, c, w0):
    _pre_members(tup, m, pe, q, h, b, s, c, w0, np.int64(0), q.shape[0])


@_pjit
def _pre_parallel(tup, m, pe, q, h, b, s, c, w0, threads, k):
    counter = np.zeros(1, np.int64)
    for _ in prange(threads):
        i = claim(counter)
        while i < k:
            lo, hi = piece(i, q.shape[0], k)
            _pre_members(tup, m, pe, q, h, b, s, c, w0, lo, hi)
            i = claim(counter)


@_kernel._njit  # the member loop without reference counting: the scratch comes from `_post_range`
def _post_members(tup, m, pe, q, h, b, s, w0, lam, held, tol, round32, z, lo_, active, pres, dres,
                  rows, lo, hi, y, lk, act, nu, Hz, rd, sg):
    Cc = tup[8]
    r = Cc.shape[0]
    for mi in range(np.uint64(lo), np.uint64(hi)):  # unsigned: no negative-index wraparound (`_threads`)
        lm = lam[mi]
        k = 0
        for a in range(m):  # the set: the dual's free rows
            if not held[mi, a]:
                act[k], lk[k] = a, lm[a] * s[a]  # λ = S λ̃
                k += 1
        for j in range(r):  # w = w₀ − Cᵀλ
            v = w0[mi, j]
            for a in range(k):
                v -= Cc[j, act[a]] * lk[a]
            y[j] = v
        qm, hm, bm, zm, om = q[mi], h[mi], b[mi], z[mi], lo_[mi]
        _outputs(tup, m, pe, qm, hm, bm, y, lk, k, act, round32, zm, om, nu, rd)
        pr, dr = _residuals(tup[0], tup[1], tup[2], qm, hm, bm, zm, om[:m], nu, Hz, rd, sg)
        pres[mi], dres[mi] = pr, dr
        worst = 0.0  # per row: violation, and |slack| of a row in the set, relative to the row's scale
        for a in range(m):
            sl = sg[a] - hm[a]
            e = abs(sl) if not held[mi, a] else sl
            worst = max(worst, e / (1.0 + max(abs(sg[a]), abs(hm[a]))))
            active[mi, a] = (not held[mi, a]) or sl >= -10.0 * tol * (1.0 + abs(hm[a]))
        rows[mi] = worst


@_njit
def _post_range(tup, m, pe, q, h, b, s, w0, lam, held, tol, round32, z, lo_, active, pres, dres, rows, lo, hi):
    n, r = tup[3].shape
    big = max(m, 1)
    _post_members(tup, m, pe, q, h, b, s, w0, lam, held, tol, round32, z, lo_, active, pres, dres, rows, lo, hi,
                  np.empty(max(r, 1)), np.empty(big), np.empty(big, np.int64), np.empty(b.shape[1]),
                  np.empty(n), np.empty(n), np.empty(big))


@_njit
def _post(tup, m, pe, q, h, b, s, w0, lam, held, tol, round32, z, lo_, active, pres, dres, rows):
    _post_range(tup, m, pe, q, h, b, s, w0, lam, held, tol, round32, z, lo_, active, pres, dres, rows, np.int64(0), q.shape[0])


@_pjit
def _post_parallel(tup, m, pe, q, h, b, s, w0, lam, held, tol, round32, z, lo_, active, pres, dres, rows, threads,
                   k):
    counter = np.zeros(1, np.int64)
    for _ in prange(threads):
        i = claim(counter)
        while i < k:
            lo, hi = piece(i, q.shape[0], k)
            _post_range(tup, m, pe, q, h, b, s, w0, lam, held, tol, round32, z, lo_, active, pres, dres, rows, lo, hi)
            i = claim(counter)


@_kernel._njit
def _adj_pre_members(tup, m, g, s, gw, gl, lo, hi):
    """g_w = Tᵀg and the scaled dual's gradient −S C g_w of members lo..hi."""
    T, Ct = tup[3], tup[7]
    n, r = T.shape
    for mi in range(np.uint64(lo), np.uint64(hi)):  # unsigned: no negative-index wraparound (`_threads`)
        wm = gw[mi]
        tmul(T, g[mi], wm, 1.0)
        for a in range(m):
            v = 0.0
            for j in range(r):
                v -= Ct[a, j] * wm[j]
            gl[mi, a] = v * s[a]


@_njit
def _adj_pre(tup, m, g, s, gw, gl):
    _adj_pre_members(tup, m, g, s, gw, gl, np.int64(0), g.shape[0])


@_pjit
def _adj_pre_parallel(tup, m, g, s, gw, gl, threads, k):
    counter = np.zeros(1, np.int64)
    for _ in prange(threads):
        i = claim(counter)
        while i < k:
            lo, hi = piece(i, g.shape[0], k)
            _adj_pre_members(tup, m, g, s, gw, gl, lo, hi)
            i = claim(counter)


@_kernel._njit
def _adj_post_members(tup, m, pe, g, gw, s, ul, u, v, lo, hi, t):
    """u_λ = S ũ_λ (ul holds ũ_λ, the scaled dual's), then u = T(g_w + Cᵀu_λ), v_G = −u_λ and
    v_E = Pᵀ(g − Gᵀv_G) of members lo..hi (t: (n,) scratch)."""
    G, T, P, Cc = tup[1], tup[3], tup[4], tup[8]
    n, r = T.shape
    for mi in range(np.uint64(lo), np.uint64(hi)):  # unsigned: no negative-index wraparound (`_threads`)
        um, vm, wm, lm = u[mi], v[mi], gw[mi], ul[mi]
        for a in range(m):
            vm[a] = -lm[a] * s[a]
        for i in range(n):
            um[i] = 0.0
        for j in range(r):
            x = wm[j]
            for a in range(m):
                x -= Cc[j, a] * vm[a]
            for i in range(n):
                um[i] += T[i, j] * x
        if pe:
            for i in range(n):
                x = g[mi, i]
                for a in range(m):
                    x -= G[a, i] * vm[a]
                t[i] = x
            for j in range(pe):
                x = 0.0
                for i in range(n):
                    x += P[i, j] * t[i]
                vm[m + j] = x


@_njit
def _adj_post(tup, m, pe, g, gw, s, ul, u, v):
    _adj_post_members(tup, m, pe, g, gw, s, ul, u, v, np.int64(0), g.shape[0], np.empty(g.shape[1]))


@_pjit
def _adj_post_parallel(tup, m, pe, g, gw, s, ul, u, v, threads, k):
    counter = np.zeros(1, np.int64)
    for _ in prange(threads):
        i = claim(counter)
        while i < k:
            lo, hi = piece(i, g.shape[0], k)
            _adj_post_members(tup, m, pe, g, gw, s, ul, u, v, lo, hi, np.empty(g.shape[1]))
            i = claim(counter)
