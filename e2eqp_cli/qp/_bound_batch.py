"""The bound kernel's batch drivers (numba): forward + verification, and the adjoint, over a range
of members, serial or over numba threads that claim contiguous pieces of the batch (`_threads`).

Members are independent and each runs the same code whatever the split, so the results are the
same bits for every thread count. The per-member work is `_kernel.forward_member` (the
active-set iteration), `verify_member` below (residuals, multipliers, weakly active rows) and
`adjoint_member` below.

Adjoint of member m on its active rows A (weakly active included): a variable is held when a row
of A bounds it, u_held = 0 and H_FF u_F = g_F, solved with the factor the forward pass kept (the
set is factored again only where the weakly active rows changed it; that factor is stored back,
as `BoundFactor.refactor` does); then w = g − H u and v_j = w_i / c_j for the row j = c_j e_iᵀ
that owns variable i (of two active rows on one variable, the one with the larger λ, the upper
on a tie: `_separable.owning_rows`).
"""

from __future__ import annotations

import numpy as np

from e2eqp_cli.qp import _kernel
from e2eqp_cli.qp._threads import claim, piece, prange
from e2eqp_cli.qp._threads import njit as _njit
from e2eqp_cli.qp._threads import pjit as _pjit


@_njit
def _solve_range(H, Hinv, q, lo, hi, los, his, elig, wlo, whi, use_warm, noise, max_iter, pas_iter,
                 col, coef, h, tol, z, alo, ahi, iters, conv, useA, kk, idx, L, fheld, lam, active,
                 pres, dres, ok, m0, m1):
    n = q.shape[1]
    dt = q.dtype
    ws, wb = np.empty((6, n), dt), np.empty((3, n), np.bool_)  # `_kernel.forward_member`'s scratch
    _solve_members(H, Hinv, q, lo, hi, los, his, elig, wlo, whi, use_warm, noise, max_iter, pas_iter,
                   col, coef, h, tol, z, alo, ahi, iters, conv, useA, kk, idx, L, fheld, lam, active,
                   pres, dres, ok, m0, m1, ws, wb)


@_kernel._njit  # the member loop without reference counting: the scratch comes from `_solve_range`
def _solve_members(H, Hinv, q, lo, hi, los, his, elig, wlo, whi, use_warm, noise, max_iter, pas_iter,
                   col, coef, h, tol, z, alo, ahi, iters, conv, useA, kk, idx, L, fheld, lam, active,
                   pres, dres, ok, m0, m1, ws, wb):
    r, hz, held = ws[1], ws[5], wb[0]  # read after `_kernel.forward_member`
    n = q.shape[1]
    floor = 0.1 * noise  # the rounding floor of a residual (10 eps in float64), see `_kernel._refine`
    for m in range(np.uint64(m0), np.uint64(m1)):  # unsigned: no negative-index wraparound (`_threads`)
        have_hz = _kernel.forward_member(H, Hinv, q, lo, hi, los, his, elig, wlo, whi, use_warm,
                                         noise, max_iter, pas_iter, z, alo, ahi, iters, conv, useA,
                                         kk, idx, L, m, ws, wb, floor)
        for j in range(n):  # the set of the kept factor (all held, kk = 0: none needed)
            fheld[m, j] = held[j] if elig[m] else True
        verify_member(H, q, z, alo, ahi, col, coef, h, elig, conv, tol, lam, active, pres,
                              dres, ok, m, hz, r, have_hz)


@_njit
def solve(H, Hinv, q, lo, hi, los, his, elig, wlo, whi, use_warm, noise, max_iter, pas_iter, col,
          coef, h, tol, z, alo, ahi, iters, conv, useA, kk, idx, L, fheld, lam, active, pres, dres,
          ok):
    """Forward and verification of every member, one thread (outputs in place)."""
    _solve_range(H, Hinv, q, lo, hi, los, his, elig, wlo, whi, use_warm, noise, max_iter, pas_iter,
                 col, coef, h, tol, z, alo, ahi, iters, conv, useA, kk, idx, L, fheld, lam, active,
                 pres, dres, ok, np.int64(0), q.shape[0])


@_pjit
def solve_parallel(H, Hinv, q, lo, hi, los, his, elig, wlo, whi, use_warm, noise, max_iter,
                   pas_iter, col, coef, h, tol, z, alo, ahi, iters, conv, useA, kk, idx, L, fheld,
                   lam, active, pres, dres, ok, threads, k):
    """`solve` over `threads` numba threads, each claiming the batch's next of k pieces (`_threads`)."""
    counter = np.zeros(1, np.int64)
    for _ in prange(threads):
        c = claim(counter)
        while c < k:
            m0, m1 = piece(c, q.shape[0], k)
            _solve_range(H, Hinv, q, lo, hi, los, his, elig, wlo, whi, use_warm, noise, max_iter,
                         pas_iter, col, coef, h, tol, z, alo, ahi, iters, conv, useA, kk, idx, L,
                         fheld, lam, active, pres, dres, ok, m0, m1)
            c = claim(counter)


@_kernel.member
def verify_member(H, q, z, alo, ahi, col, coef, h, elig, conv, tol,
                  lam, active, pres, dres, ok, m, hz, gl, have_hz):
    """The torch path's verification (`_bounds._verify` + `solver.residuals`) of member m (hz,
    gl: (n,) scratch; hz already holds Hz when have_hz): row multipliers from stationarity and their signs, relative primal and
    dual residuals; then the weakly active rows (Gz − h ≥ −10·tol·(1 + |h|)) join the active
    set, as in `layer`."""
    n = q.shape[1]
    mr = col.shape[0]
    fin = True
    for i in range(n):
        if not have_hz:
            s = 0.0
            for j in range(n):
                s += H[i, j] * z[m, j]
            hz[i] = s
        gl[i] = 0.0
        if not np.isfinite(z[m, i]):
            fin = False
    lmax = 0.0
    for j in range(mr):
        c = col[j]
        a = ahi[m, c] if coef[j] > 0 else alo[m, c]
        active[m, j] = a
        v = -(hz[c] + q[m, c]) / coef[j] if a else 0.0
        lam[m, j] = v
        lmax = max(lmax, abs(v))
    sign_ok = True
    gzmax = 0.0
    hmax = 0.0
    viol = 0.0
    for j in range(mr):
        if lam[m, j] < -tol * (1.0 + lmax):
            sign_ok = False
        if lam[m, j] < 0.0:
            lam[m, j] = 0.0
        c = col[j]
        gz = coef[j] * z[m, c]
        gzmax = max(gzmax, abs(gz))
        hmax = max(hmax, abs(h[m, j]))
        viol = max(viol, gz - h[m, j])
        gl[c] += coef[j] * lam[m, j]
        if gz - h[m, j] >= -10.0 * tol * (1.0 + abs(h[m, j])):
            active[m, j] = True
    pres[m] = max(viol, 0.0) / (1.0 + max(gzmax, hmax))
    den = 0.0
    rmax = 0.0
    for i in range(n):
        den = max(den, abs(hz[i]), abs(q[m, i]), abs(gl[i]))
        rmax = max(rmax, abs(hz[i] + q[m, i] + gl[i]))
    dres[m] = rmax / (1.0 + den)
    ok[m] = (conv[m] and elig[m] and sign_ok and pres[m] <= tol and dres[m] <= tol and fin)


@_kernel.member  # allocates nothing, inlined into the member loop (`_kernel.member`)
def adjoint_member(H, Hinv, held, useA, kk, idx, L, active, lam, col, coef, g, u, v, ok, m, hn,
                   r, zb, tmp):
    """u, v of member m (module docstring); ok[m]: its set's factor exists (H_FF or the Schur
    complement positive definite). hn, r, zb, tmp: (n,) scratch."""
    n = g.shape[1]
    mr = col.shape[0]
    for i in range(n):
        hn[i] = False
    for j in range(mr):
        if active[m, j]:
            hn[col[j]] = True
    same = kk[m] >= 0  # kk < 0: this set's factor failed in an earlier backward, so try again
    for i in range(n):
        if hn[i] != held[m, i]:
            same = False
    good = True
    if not same:
        for i in range(n):
            held[m, i] = hn[i]
        uA, k, good = _kernel._factor(H, Hinv, hn, L[m], idx[m])
        useA[m], kk[m] = uA, (k if good else -1)  # a second backward must not reuse a failed factor
    ok[m] = good
    for i in range(n):
        r[i] = 0.0 if hn[i] else g[m, i]
        zb[i] = 0.0
    _kernel._solve(H, Hinv, hn, useA[m], kk[m], L[m], idx[m], r, zb, u[m], tmp)
    for i in range(n):  # w = g − H u (in r)
        s = g[m, i]
        for j in range(n):
            s -= H[i, j] * u[m, j]
        r[i] = s
    owned_rows(active, lam, col, coef, m, r, tmp, zb, v)


@_kernel._njit  # allocates nothing: no reference counting (`_kernel._njit`)
def owned_rows(active, lam, col, coef, m, rhs, cnt, lsum, v):
    """v[m, j] = rhs[col[j]] / coef[j] on the active row j that owns its variable, 0 on every other
    row: of two active rows on one variable, the one with the larger λ, the upper on a tie
    (`_separable.owning_rows`). Leaves in cnt how many active rows hold each variable, in lsum the
    sum of their λ. rhs, cnt, lsum: (n,)."""
    n, mr = cnt.shape[0], col.shape[0]
    for i in range(n):
        cnt[i], lsum[i] = 0.0, 0.0
    for j in range(mr):
        if active[m, j]:
            cnt[col[j]] += 1.0
            lsum[col[j]] += lam[m, j]
    for j in range(mr):
        v[m, j] = 0.0
        if not active[m, j]:
            continue
        c = col[j]
        own = True
        if cnt[c] >= 2.0:
            other = lsum[c] - lam[m, j]
            own = lam[m, j] >= other if coef[j] > 0 else lam[m, j] > other
        if own:
            v[m, j] = rhs[c] / coef[j]


@_njit
def _adjoint_range(H, Hinv, held, useA, kk, idx, L, active, lam, col, coef, g, u, v, ok, m0, m1):
    n = g.shape[1]
    hn = np.empty(n, np.bool_)
    r, zb, tmp = np.empty(n, g.dtype), np.empty(n, g.dtype), np.empty(n, g.dtype)
    _adjoint_members(H, Hinv, held, useA, kk, idx, L, active, lam, col, coef, g, u, v, ok, m0, m1, hn,
                     r, zb, tmp)


@_kernel._njit  # the member loop without reference counting: the scratch comes from `_adjoint_range`
def _adjoint_members(H, Hinv, held, useA, kk, idx, L, active, lam, col, coef, g, u, v, ok, m0, m1,
                     hn, r, zb, tmp):
    for m in range(np.uint64(m0), np.uint64(m1)):  # unsigned: no negative-index wraparound (`_threads`)
        adjoint_member(H, Hinv, held, useA, kk, idx, L, active, lam, col, coef, g, u, v, ok, m, hn,
                       r, zb, tmp)


@_njit
def adjoint(H, Hinv, held, useA, kk, idx, L, active, lam, col, coef, g, u, v, ok):
    """The adjoint of every member, one thread (outputs, and changed factors, in place)."""
    _adjoint_range(H, Hinv, held, useA, kk, idx, L, active, lam, col, coef, g, u, v, ok, np.int64(0),
                   g.shape[0])


@_pjit
def adjoint_parallel(H, Hinv, held, useA, kk, idx, L, active, lam, col, coef, g, u, v, ok, threads, k):
    """`adjoint` over `threads` numba threads, each claiming the batch's next of k pieces (`_threads`)."""
    counter = np.zeros(1, np.int64)
    for _ in prange(threads):
        c = claim(counter)
        while c < k:
            m0, m1 = piece(c, g.shape[0], k)
            _adjoint_range(H, Hinv, held, useA, kk, idx, L, active, lam, col, coef, g, u, v, ok, m0, m1)
            c = claim(counter)
