"""The fast entry's batch driver (numba): a shared-H bound batch from the raw h, in one call.

`_bound_batch.solve` takes the per-member boxes (lo, hi, their noise margins, eligibility) and the
warm start as variable-level sets, all built beforehand by torch ops (`_bounds._boxes`,
`BoundStructure.vars_from_rows`); here each member builds its own from its row of h (and of the
warm start's rows) in compiled code, then runs the same `_kernel.forward_member` and
`_bound_batch.verify_member`. The boxes are the same numbers as `_bounds._boxes` gives (lo = h/c on a
lower row, hi = h/c on an upper row, ±inf elsewhere; margins noise·(1 + |bound|), scaled by
`cut` where float32's margins would exceed the tolerance, `_bounds_kernel`). The answers agree
with `_bound_batch.solve`'s to rounding (the same active sets and iterations; z within 1e-14 at
the double-integrator MPC: numba compiles the same member code in another context), and float32
gave the same bits there.

A member is eligible when its q and h rows are finite and its box is strictly nonempty; the
others get ok = False (the fast entry then hands the whole call to the general route, which
raises on NaN or inf and flags infeasible members). Members are independent and run the same
code whatever the split: the same bits for every thread count.
"""

from __future__ import annotations

import numpy as np

from e2eqp_cli.qp import _kernel
from e2eqp_cli.qp._bound_batch import adjoint, owned_rows, verify_member
from e2eqp_cli.qp._threads import claim, piece, prange
from e2eqp_cli.qp._threads import njit as _njit
from e2eqp_cli.qp._threads import pjit as _pjit


@_njit
def _scratch(M, n, dt):
    """Four (M, n) scratch arrays of dtype dt (written before read)."""
    return np.empty((M, n), dt), np.empty((M, n), dt), np.empty((M, n), dt), np.empty((M, n), dt)


@_kernel.member  # allocates nothing, inlined into the member loop (`_kernel.member`)
def _box_member(q, h, warm, use_warm, col, coef, noise, cut, lo, hi, los, his, wlo, whi, m):
    """Member m's box, margins and warm sets (rows m of lo … whi); whether it is eligible."""
    n = q.shape[1]
    fin = True
    for i in range(n):
        lo[m, i] = -np.inf
        hi[m, i] = np.inf
        wlo[m, i] = False
        whi[m, i] = False
        if not np.isfinite(q[m, i]):
            fin = False
    for j in range(col.shape[0]):
        hv = h[m, j]
        if not np.isfinite(hv):
            fin = False
        c = col[j]
        if coef[j] > 0:
            hi[m, c] = hv / coef[j]
            if use_warm:
                whi[m, c] = warm[m, j]
        else:
            lo[m, c] = hv / coef[j]
            if use_warm:
                wlo[m, c] = warm[m, j]
    elig = fin
    for i in range(n):
        los[m, i] = noise * (1.0 + abs(lo[m, i]))
        his[m, i] = noise * (1.0 + abs(hi[m, i]))
        if cut != 1.0:
            los[m, i] *= cut
            his[m, i] *= cut
        if not lo[m, i] < hi[m, i]:
            elig = False
    return elig


@_njit
def _range(H, Hinv, q, h, warm, use_warm, col, coef, noise, cut, max_iter, pas_iter, tol, z, lam,
           active, fheld, useA, kk, idx, L, iters, pres, dres, ok, lo, hi, los, his, wlo, whi, alo,
           ahi, elig, conv, m0, m1):
    n = q.shape[1]
    dt = q.dtype
    ws, wb = np.empty((6, n), dt), np.empty((3, n), np.bool_)  # `_kernel.forward_member`'s scratch
    _members(H, Hinv, q, h, warm, use_warm, col, coef, noise, cut, max_iter, pas_iter, tol, z, lam,
             active, fheld, useA, kk, idx, L, iters, pres, dres, ok, lo, hi, los, his, wlo, whi, alo,
             ahi, elig, conv, m0, m1, ws, wb)


@_kernel._njit  # no reference counting in the per-member loop (see `_kernel._njit`)
def _members(H, Hinv, q, h, warm, use_warm, col, coef, noise, cut, max_iter, pas_iter, tol, z, lam,
             active, fheld, useA, kk, idx, L, iters, pres, dres, ok, lo, hi, los, his, wlo, whi, alo,
             ahi, elig, conv, m0, m1, ws, wb):
    r, hz, held = ws[1], ws[5], wb[0]  # read after `_kernel.forward_member`
    n = q.shape[1]
    ncut = noise * cut  # the margin the iteration compares multipliers with
    floor = 0.1 * ncut  # the rounding floor of a residual, see `_kernel._refine`
    for m in range(np.uint64(m0), np.uint64(m1)):  # unsigned: no negative-index wraparound (`_threads`)
        useA[m], kk[m] = False, 0
        elig[m] = _box_member(q, h, warm, use_warm, col, coef, noise, cut, lo, hi, los, his, wlo,
                              whi, m)
        have_hz = _kernel.forward_member(H, Hinv, q, lo, hi, los, his, elig, wlo, whi, use_warm,
                                         ncut, max_iter, pas_iter, z, alo, ahi, iters, conv, useA,
                                         kk, idx, L, m, ws, wb, floor)
        for j in range(n):
            fheld[m, j] = held[j] if elig[m] else True
        verify_member(H, q, z, alo, ahi, col, coef, h, elig, conv, tol, lam, active, pres,
                              dres, ok, m, hz, r, have_hz)


@_njit
def solve(H, Hinv, q, h, warm, use_warm, col, coef, noise, cut, max_iter, pas_iter, tol, z, lam,
          active, fheld, useA, kk, idx, L, iters, pres, dres, ok):
    """Boxes, forward and verification of every member, one thread (outputs in place)."""
    M, n = q.shape
    lo, hi, los, his = _scratch(M, n, q.dtype)
    wlo, whi, alo, ahi = _scratch(M, n, np.bool_)
    _range(H, Hinv, q, h, warm, use_warm, col, coef, noise, cut, max_iter, pas_iter, tol, z, lam,
           active, fheld, useA, kk, idx, L, iters, pres, dres, ok, lo, hi, los, his, wlo, whi, alo,
           ahi, np.empty(M, np.bool_), np.empty(M, np.bool_), np.int64(0), M)


@_pjit
def solve_parallel(H, Hinv, q, h, warm, use_warm, col, coef, noise, cut, max_iter, pas_iter, tol, z,
                   lam, active, fheld, useA, kk, idx, L, iters, pres, dres, ok, threads, k):
    """`solve` over `threads` numba threads, each claiming the batch's next of k pieces
    (`_threads`); a member's scratch rows are written only by the thread that claimed it."""
    M, n = q.shape
    lo, hi, los, his = _scratch(M, n, q.dtype)
    wlo, whi, alo, ahi = _scratch(M, n, np.bool_)
    elig, conv = np.empty(M, np.bool_), np.empty(M, np.bool_)
    counter = np.zeros(1, np.int64)
    for _ in prange(threads):
        c = claim(counter)
        while c < k:
            m0, m1 = piece(c, M, k)
            _range(H, Hinv, q, h, warm, use_warm, col, coef, noise, cut, max_iter, pas_iter, tol, z,
                   lam, active, fheld, useA, kk, idx, L, iters, pres, dres, ok, lo, hi, los, his,
                   wlo, whi, alo, ahi, elig, conv, m0, m1)
            c = claim(counter)


@_njit
def _separable_range(d, q, h, col, coef, tol, z, lam, active, pres, dres, m0, m1):
    """Members m0 … m1 − 1 of `separable`; returns how many of them are infeasible or not finite."""
    n = q.shape[1]
    mr = col.shape[0]
    lo, hi, gl = np.empty(n, q.dtype), np.empty(n, q.dtype), np.empty(n, q.dtype)
    bad = 0
    for m in range(np.uint64(m0), np.uint64(m1)):  # unsigned: no negative-index wraparound (`_threads`)
        for i in range(n):
            lo[i], hi[i], gl[i] = -np.inf, np.inf, 0.0
        for j in range(mr):
            if coef[j] > 0:
                hi[col[j]] = h[m, j] / coef[j]
            else:
                lo[col[j]] = h[m, j] / coef[j]
        fine = True
        for i in range(n):
            v = -q[m, i] / d[i]
            z[m, i] = min(max(v, lo[i]), hi[i])
            if not (lo[i] - hi[i] <= tol * (1.0 + max(abs(lo[i]), abs(hi[i]))) and np.isfinite(z[m, i])):
                fine = False
        gzmax, hmax, viol = 0.0, 0.0, 0.0
        for j in range(mr):
            c = col[j]
            gz = coef[j] * z[m, c]
            a = gz - h[m, j] >= -10.0 * tol * (1.0 + abs(h[m, j]))
            active[m, j] = a
            lj = max(-(d[c] * z[m, c] + q[m, c]) / coef[j], 0.0) if a else 0.0
            lam[m, j] = lj
            gl[c] += coef[j] * lj
            gzmax, hmax, viol = max(gzmax, abs(gz)), max(hmax, abs(h[m, j])), max(viol, gz - h[m, j])
        pres[m] = max(viol, 0.0) / (1.0 + max(gzmax, hmax))
        den, rmax = 0.0, 0.0
        for i in range(n):
            hz = d[i] * z[m, i]
            den = max(den, abs(hz), abs(q[m, i]), abs(gl[i]))
            rmax = max(rmax, abs(hz + q[m, i] + gl[i]))
        dres[m] = rmax / (1.0 + den)
        if not fine:
            bad += 1
    return bad


@_njit
def separable(d, q, h, col, coef, tol, z, lam, active, pres, dres):
    """A diagonal H = diag(d) (`_separable.separable_solve` per member, one thread): z =
    clamp(−q/d, lo, hi), the rows within 10·tol of their bound active, λ from stationarity, and the
    relative residuals of `solver.residuals`. Returns how many members are infeasible (an empty
    box, lo above hi beyond tol, as `_separable`) or not finite: the fast entry then hands the call
    to the general route."""
    return _separable_range(d, q, h, col, coef, tol, z, lam, active, pres, dres, np.int64(0), q.shape[0])


@_pjit
def separable_parallel(d, q, h, col, coef, tol, z, lam, active, pres, dres, threads, k):
    """`separable` over `threads` numba threads, each claiming the batch's next of k pieces
    (`_threads`); the count of bad members of all pieces."""
    M = q.shape[0]
    counter = np.zeros(1, np.int64)
    bad = np.zeros(k, np.int64)
    for _ in prange(threads):
        c = claim(counter)
        while c < k:
            m0, m1 = piece(c, M, k)
            bad[c] = _separable_range(d, q, h, col, coef, tol, z, lam, active, pres, dres, m0, m1)
            c = claim(counter)
    return bad.sum()


@_njit
def _separable_adjoint_range(d, active, lam, col, coef, g, u, v, m0, m1):
    n = g.shape[1]
    cnt, lsum, gm = np.empty(n, g.dtype), np.empty(n, g.dtype), np.empty(n, g.dtype)
    _separable_adjoint_members(d, active, lam, col, coef, g, u, v, m0, m1, cnt, lsum, gm)


@_kernel._njit  # the member loop without reference counting: the scratch comes from the caller
def _separable_adjoint_members(d, active, lam, col, coef, g, u, v, m0, m1, cnt, lsum, gm):
    n = g.shape[1]
    for m in range(np.uint64(m0), np.uint64(m1)):  # unsigned: no negative-index wraparound (`_threads`)
        for i in range(n):
            gm[i] = g[m, i]
        owned_rows(active, lam, col, coef, m, gm, cnt, lsum, v)
        for i in range(n):
            u[m, i] = 0.0 if cnt[i] > 0 else g[m, i] / d[i]


@_njit
def separable_adjoint(d, active, lam, col, coef, g, u, v):
    """`_separable.SeparablePath.adjoint` per member: u = g/d on free variables, 0 on held ones;
    v_j = g_i / c_j on the row j that owns variable i (of two active rows on one variable, the one
    with the larger λ, the upper on a tie: `_separable.owning_rows`)."""
    _separable_adjoint_range(d, active, lam, col, coef, g, u, v, np.int64(0), g.shape[0])


@_pjit
def separable_adjoint_parallel(d, active, lam, col, coef, g, u, v, threads, k):
    """`separable_adjoint` over `threads` numba threads, each claiming the batch's next of k
    pieces (`_threads`): the same numbers, member by member, for every split."""
    M = g.shape[0]
    counter = np.zeros(1, np.int64)
    for _ in prange(threads):
        c = claim(counter)
        while c < k:
            m0, m1 = piece(c, M, k)
            _separable_adjoint_range(d, active, lam, col, coef, g, u, v, m0, m1)
            c = claim(counter)


# The fast entry's own calls (`_fast`): each allocates its outputs here and returns them, with a
# count of the members that need a look, so that a call makes one compiled call forward and one
# backward and no numpy call around them (each costs a few µs when the box's caches are cold,
# bench/RESULTS.md, Round 14).

@_njit
def outputs(q, m):
    """The bound kernel's outputs for q's batch and m rows (written before read): z, λ, active,
    held, useA, kk, idx, L, iters, pres, dres, ok (the arguments 14 … 25 of `solve`)."""
    M, n = q.shape
    k = max(n // 2, 1)
    dt = q.dtype
    return (np.empty((M, n), dt), np.empty((M, m), dt), np.empty((M, m), np.bool_),
            np.empty((M, n), np.bool_), np.empty(M, np.bool_), np.empty(M, np.int64),
            np.empty((M, k), np.int64), np.empty((M, k, k), dt), np.empty(M, np.int64),
            np.empty(M, dt), np.empty(M, dt), np.empty(M, np.bool_))


@_njit
def count_false(ok):
    """How many entries of the bool vector ok are False."""
    c = 0
    for i in range(ok.shape[0]):
        if not ok[i]:
            c += 1
    return c


@_njit
def bound_batch(H, Hinv, q, h, warm, use_warm, col, coef, noise, cut, max_iter, pas_iter, tol):
    """`solve` on its own outputs (`outputs`): those, and how many members are not verified."""
    o = outputs(q, col.shape[0])
    z, lam, active, held, useA, kk, idx, L, iters, pres, dres, ok = o
    solve(H, Hinv, q, h, warm, use_warm, col, coef, noise, cut, max_iter, pas_iter, tol, z, lam,
          active, held, useA, kk, idx, L, iters, pres, dres, ok)
    return o + (count_false(ok),)


@_njit
def separable_batch(d, q, h, col, coef, tol):
    """`separable` on its own outputs: z, λ, active, pres, dres and the count of bad members."""
    M, n = q.shape
    m = col.shape[0]
    z, lam, active = np.empty((M, n), q.dtype), np.empty((M, m), q.dtype), np.empty((M, m), np.bool_)
    pres, dres = np.empty(M, q.dtype), np.empty(M, q.dtype)
    bad = separable(d, q, h, col, coef, tol, z, lam, active, pres, dres)
    return z, lam, active, pres, dres, bad


@_njit
def negate(u, v):
    """u ← −u in place; how many members (rows) of u or v hold a value that is not finite."""
    bad = 0
    for i in range(u.shape[0]):
        fin = True
        for j in range(u.shape[1]):
            u[i, j] = -u[i, j]
            if not np.isfinite(u[i, j]):
                fin = False
        for j in range(v.shape[1]):
            if not np.isfinite(v[i, j]):
                fin = False
        if not fin:
            bad += 1
    return bad


@_njit
def adjoint_batch(H, Hinv, held, useA, kk, idx, L, active, lam, col, coef, g):
    """The bound adjoint (`_bound_batch.adjoint`) on its own outputs: −u, v, ok and how many
    members are not ok or not finite."""
    M, n = g.shape
    u, v, ok = np.empty((M, n), g.dtype), np.empty((M, col.shape[0]), g.dtype), np.empty(M, np.bool_)
    adjoint(H, Hinv, held, useA, kk, idx, L, active, lam, col, coef, g, u, v, ok)
    return u, v, ok, negate(u, v) + count_false(ok)


@_njit
def separable_adjoint_batch(d, active, lam, col, coef, g):
    """`separable_adjoint` on its own outputs: −u, v and how many members are not finite."""
    M, n = g.shape
    u, v = np.empty((M, n), g.dtype), np.empty((M, col.shape[0]), g.dtype)
    separable_adjoint(d, active, lam, col, coef, g, u, v)
    return u, v, negate(u, v)


@_njit
def sums_finite(q, h, b):
    """Whether q.sum() + h.sum() + b.sum() is finite (no NaN or inf, and no overflow of the sum):
    the fused dual entry's input check (`_fast_dual`) in one compiled call."""
    return np.isfinite(_sum2(q) + _sum2(h) + _sum2(b))


@_njit
def _sum2(x):
    s = 0.0
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            s += x[i, j]
    return s


@_njit
def unverified(status, pres, dres, z, tol):
    """Whether a dual kernel pass has a member that is not verified: a status, a residual above
    tol (or NaN), or a z whose sum is not finite (`_fast_dual`)."""
    s = 0.0
    for i in range(status.shape[0]):
        if status[i] != 0 or not (pres[i] <= tol and dres[i] <= tol):
            return True
        for j in range(z.shape[1]):
            s += z[i, j]
    return not np.isfinite(s)
