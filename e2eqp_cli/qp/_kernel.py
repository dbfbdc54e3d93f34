"""A compiled CPU kernel for the bound-only fast path with a shared H (numba).

The same primal active-set iteration as `_bounds.bound_pdas` (set solve, multipliers from
stationarity, the same noise margins and stop rule, one refinement step), but one member at a
time in compiled code instead of ~200 small batched torch ops per call: in a closed-loop
rollout of a small MPC the torch version is bound by per-op dispatch, not arithmetic (measured:
~1.2 ms per call even with the exact active set as warm start, bench/qp.py --floor-only).

Per member and set (A held at a bound, F free): with |A| < |F| the |A|×|A| Schur complement
(H⁻¹)_AA is factored (z = H⁻¹r + (H⁻¹)_{:,A} ν), otherwise H_FF; so every factor is at most
⌊n/2⌋×⌊n/2⌋ and is kept for the backward pass. The cold start is the clamped unconstrained
minimizer (the torch path's FISTA steps are cheap in torch ops, here iterations are cheaper).
PDAS is fast but not monotone and can cycle on an ill-conditioned H; a member it has not
settled after SolverOptions.kernel_pdas_iter iterations continues with the classical (monotone) primal
active-set method, so it rarely needs the general path (measured: cond(H) = 1e6, n = 20, 0 of
256 members handed over, against 148 of 256 on the torch path; bench/RESULTS.md).

Only used on CPU for a shared positive-definite H (the rollout case); float64 and float32. The
torch path stays the reference implementation (CUDA, batched H) and is what the tests compare
this kernel against, member by member. `SolverOptions(kernel=False)` (or E2EQP_KERNEL=torch
for a whole process) switches the kernel off.
"""

from __future__ import annotations

import numpy as np

try:  # pragma: no cover - exercised by the import itself
    import numba

    HAVE_NUMBA = True
except Exception:  # pragma: no cover - numba missing or incompatible with this numpy: torch path
    numba = None
    HAVE_NUMBA = False



# reassociation and FMA contraction let the dot products vectorize; the results stay the same bits
# for a member however the batch is split over threads (the same code runs for it). No "nnan" or
# "ninf": the method compares against inf. error_model "numpy": no zero-division checks.
_FAST = {"reassoc", "contract"}


def _njit(f):
    # _nrt=False: none of these per-member functions allocates, and without numba's reference
    # counting a call passes its ~20 arrays without an atomic incref/decref each (measured: a call
    # with 20 array arguments 235 ns → 29 ns; about half of a member's time at n = 5 went there)
    return (numba.njit(cache=True, nogil=True, fastmath=_FAST, error_model="numpy", _nrt=False)(f)
            if HAVE_NUMBA else f)


def member(f):
    """`_njit` with inline="always": a member's whole step (its box, `forward_member`,
    `verify_member`), compiled into the member loop that calls it (numba inlines its IR there)
    instead of being called with its 15–27 array arguments, each passed as a 7–11 word struct:
    those calls were a third of a member's time at n = 5 (perf; 494 → 297 ns per member at the
    double-integrator MPC N = 5, 7 % at N = 20, the same bits; bench/RESULTS.md Round 14). They keep
    to 30 parameters: past 30 positional arguments CPython compiles a call as f(*args), which numba
    cannot inline and otherwise lowers by packing every argument into a tuple and out again (a
    quarter of a member's time at n = 5 when forward_member had 34).

    The helpers a member step calls are inlined too (round 13): the bound kernel's set solves
    (`_chol`, `_cho_solve`, `_factor`, `_hinv_r`, `_solve`, `_solve_from`, `_refine`; not the rarely
    run `_primal_active_set`), and the dual kernel's (`_dual_kernel`, `_dual_scan`, the batch's
    residuals and outputs, the adjoint's `_extend`). The same bits; per member at B = 1024 (the
    compiled call alone, scratch copies side by side in one process): bound forward DI N = 3 / 5 /
    10 / 20 1.59 / 1.36 / 1.25 / 1.04x, Goldfarb–Idnani (2, 4, 0) / (4, 8, 0) / (8, 16, 0) /
    (5, 40, 0) 2.5 / 1.7 / 1.35 / 1.24x, no change from n = 10 up. `_dual_kernel._member` itself
    stays a call: inlined into its loop it gave ~20 % more at n ≤ 4 and doubled that loop's compile
    time again. The price is compile time on a fresh install (first use, then numba's disk cache):
    the first bound call 21 → 35 s, the first dual call 56 → 95 s on this box."""
    return (numba.njit(cache=True, nogil=True, fastmath=_FAST, error_model="numpy", _nrt=False,
                       inline="always")(f) if HAVE_NUMBA else f)


@member
def _chol(P, k):
    """In-place lower Cholesky of P[:k, :k] (reads and writes the lower triangle only); False
    when not positive definite."""
    for j in range(k):
        s = P[j, j]
        for t in range(j):
            s -= P[j, t] * P[j, t]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        P[j, j] = d
        for i in range(j + 1, k):
            s = P[i, j]
            for t in range(j):
                s -= P[i, t] * P[j, t]
            P[i, j] = s / d
    return True


@member
def _cho_solve(L, k, b):
    """b[:k] ← (L Lᵀ)⁻¹ b[:k] in place."""
    for i in range(k):
        s = b[i]
        for t in range(i):
            s -= L[i, t] * b[t]
        b[i] = s / L[i, i]
    for i in range(k - 1, -1, -1):
        s = b[i]
        for t in range(i + 1, k):
            s -= L[t, i] * b[t]
        b[i] = s / L[i, i]


@member
def _factor(H, Hinv, held, L, idx):
    """Factor the set `held` (one member) into L, idx; returns (useA, kk, ok)."""
    n = held.shape[0]
    nh = 0
    for j in range(n):
        if held[j]:
            nh += 1
    useA = 2 * nh < n
    kk = 0
    for j in range(n):
        if held[j] == useA:
            idx[kk] = j
            kk += 1
    src = Hinv if useA else H
    for a in range(kk):  # the lower triangle: all that `_chol` and `_cho_solve` read
        for b in range(a + 1):
            L[a, b] = src[idx[a], idx[b]]
    ok = _chol(L, kk)
    return useA, kk, ok


@member
def _hinv_r(Hinv, r, out):
    """out ← H⁻¹ r."""
    n = r.shape[0]
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += Hinv[i, j] * r[j]
        out[i] = s


@member
def _solve(H, Hinv, held, useA, kk, L, idx, r, zb, out, tmp):
    """out ← z with z_A = zb_A and H_FF z_F = r_F − H_FA zb_A (one member)."""
    if useA:
        _hinv_r(Hinv, r, out)
    _solve_from(H, Hinv, held, useA, kk, L, idx, r, zb, out, tmp, out)


@member
def _solve_from(H, Hinv, held, useA, kk, L, idx, r, zb, out, tmp, z0):
    """`_solve` given z0 = H⁻¹r (read only when useA; out may be z0): an iteration's right-hand
    side r = −q is the same at every set, so z0 is computed once per member."""
    n = r.shape[0]
    if useA:
        for i in range(n):
            out[i] = z0[i]
        for a in range(kk):
            tmp[a] = zb[idx[a]] - out[idx[a]]
        _cho_solve(L, kk, tmp)
        for a in range(kk):  # out += (H⁻¹)_{:,A} ν as rows of the symmetric H⁻¹ (contiguous)
            t = tmp[a]
            row = Hinv[idx[a]]
            for i in range(n):
                out[i] += row[i] * t
        for i in range(n):
            if held[i]:
                out[i] = zb[i]
    else:
        for a in range(kk):
            i = idx[a]
            s = r[i]
            for j in range(n):
                if held[j]:
                    s -= H[i, j] * zb[j]
            tmp[a] = s
        _cho_solve(L, kk, tmp)
        for i in range(n):
            out[i] = zb[i] if held[i] else 0.0
        for a in range(kk):
            out[idx[a]] = tmp[a]


@member
def forward_member(H, Hinv, q, lo, hi, los, his, elig, wlo, whi, use_warm, noise, max_iter,
                   pas_iter, z, alo, ahi, iters, conv, useA, kk, idx, L, m, ws, wb, floor):
    """The active-set iteration of member m if eligible (outputs written in place; returns whether
    hz holds Hz of the final z, see `_refine`): the primal–dual active-set iteration (fast, not
    monotone: it can cycle on an ill-conditioned H), then, if it did not settle, the monotone
    primal active-set method. Scratch: ws (6, n) float rows zb, r, mu, tmp, z0, hz and wb (3, n)
    bool rows held, nlo, nhi; the caller reads r = ws[1], hz = ws[5] and held = wb[0] after it.
    At most 30 parameters (`member`)."""
    zb, r, mu, tmp, z0, hz = ws[0], ws[1], ws[2], ws[3], ws[4], ws[5]
    held, nlo, nhi = wb[0], wb[1], wb[2]
    n = q.shape[1]
    conv[m] = False
    iters[m] = 0
    if not elig[m]:
        for j in range(n):
            z[m, j] = 0.0
            alo[m, j] = False
            ahi[m, j] = False
        return False
    qmax = 0.0
    for j in range(n):
        qmax = max(qmax, abs(q[m, j]))
        r[j] = -q[m, j]
    _hinv_r(Hinv, r, z0)  # the unconstrained minimizer −H⁻¹q (r is −q at every set)
    if use_warm:
        for j in range(n):
            c = wlo[m, j] and whi[m, j]
            alo[m, j] = wlo[m, j] and not c
            ahi[m, j] = whi[m, j] and not c
    else:
        for i in range(n):  # its clamp
            alo[m, i] = z0[i] < lo[m, i]
            ahi[m, i] = z0[i] > hi[m, i]
    for it in range(1, max_iter + 1):
        for j in range(n):
            held[j] = alo[m, j] or ahi[m, j]
            zb[j] = lo[m, j] if alo[m, j] else (hi[m, j] if ahi[m, j] else 0.0)
        uA, k, ok = _factor(H, Hinv, held, L[m], idx[m])
        useA[m], kk[m] = uA, k
        iters[m] = it
        if not ok:
            break
        _solve_from(H, Hinv, held, uA, k, L[m], idx[m], r, zb, z[m], tmp, z0)
        mmax = 0.0
        for i in range(n):  # the multipliers, read on held variables only
            if held[i]:
                s = q[m, i]
                for j in range(n):
                    s += H[i, j] * z[m, j]
                mu[i] = -s
                mmax = max(mmax, abs(mu[i]))
        ls = noise * (1.0 + mmax + qmax)
        same = True
        for i in range(n):
            if ahi[m, i]:
                nhi[i] = mu[i] > -ls
            else:
                nhi[i] = (not alo[m, i]) and (z[m, i] - hi[m, i] > his[m, i])
            if alo[m, i]:
                nlo[i] = mu[i] < ls
            else:
                nlo[i] = (not ahi[m, i]) and (lo[m, i] - z[m, i] > los[m, i])
            if nhi[i] != ahi[m, i] or nlo[i] != alo[m, i]:
                same = False
        if same:
            conv[m] = True
            break
        for i in range(n):
            alo[m, i] = nlo[i]
            ahi[m, i] = nhi[i]
    if not conv[m] and pas_iter > 0:
        _primal_active_set(H, Hinv, q[m], lo[m], hi[m], noise, qmax, pas_iter, z[m], alo[m],
                           ahi[m], held, zb, r, mu, tmp, L[m], idx[m], useA, kk, iters, conv, m, z0)
    if conv[m]:
        return _refine(H, Hinv, q[m], held, useA[m], kk[m], L[m], idx[m], z[m], mu, zb, tmp, r, hz,
                       floor)
    return False


@member
def _refine(H, Hinv, q, held, useA, kk, L, idx, z, res, zb, dz, tmp, hz, floor):
    """One step of iterative refinement of z on its final set (res … hz: (n,) scratch), unless
    the residual on the free variables is already at the rounding floor (≤ floor·(1 + max(|Hz|,
    |q|))): then z is kept, and True says that hz holds Hz for the verification."""
    n = q.shape[0]
    scale = 0.0
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += H[i, j] * z[j]
        hz[i] = s
        scale = max(scale, abs(s), abs(q[i]))
    rmax = 0.0
    for i in range(n):
        res[i] = 0.0 if held[i] else -q[i] - hz[i]
        rmax = max(rmax, abs(res[i]))
        zb[i] = 0.0
    if rmax <= floor * (1.0 + scale):
        return True
    _solve(H, Hinv, held, useA, kk, L, idx, res, zb, dz, tmp)
    for i in range(n):
        if np.isfinite(dz[i]):
            z[i] += dz[i]
    return False


@_njit
def _primal_active_set(H, Hinv, q, lo, hi, noise, qmax, pas_iter, z, alo, ahi, held, zb, r, mu,
                       x, L, idx, useA, kk, iters, conv, m, z0):
    """The classical primal active-set method for one member (Nocedal & Wright, Alg. 16.3, on
    bounds): feasible iterates, a step to the working set's minimizer cut at the first blocking
    bound (which joins the set), or, at that minimizer, the bound with the most wrong-signed
    multiplier leaves. The objective never increases, so it cannot cycle like PDAS (barring
    degenerate ties); each step is one set solve. Starts from the clamped last iterate."""
    n = q.shape[0]
    ok_start = True
    for j in range(n):
        if not np.isfinite(z[j]):
            ok_start = False
    for j in range(n):
        v = z[j] if ok_start else 0.0
        x[j] = min(max(v, lo[j]), hi[j])
        alo[j] = x[j] <= lo[j]
        ahi[j] = (x[j] >= hi[j]) and not alo[j]
        r[j] = -q[j]
    for _ in range(pas_iter):
        for j in range(n):
            held[j] = alo[j] or ahi[j]
            zb[j] = lo[j] if alo[j] else (hi[j] if ahi[j] else 0.0)
        uA, k, ok = _factor(H, Hinv, held, L, idx)
        useA[m], kk[m] = uA, k
        iters[m] += 1
        if not ok:
            return
        _solve_from(H, Hinv, held, uA, k, L, idx, r, zb, z, mu, z0)  # z: the set's minimizer
        alpha = 1.0
        jb = -1
        up = False
        for i in range(n):
            if held[i]:
                continue
            d = z[i] - x[i]
            if d < 0.0 and lo[i] > -np.inf:
                a = (lo[i] - x[i]) / d
                if a < alpha:
                    alpha, jb, up = a, i, False
            elif d > 0.0 and hi[i] < np.inf:
                a = (hi[i] - x[i]) / d
                if a < alpha:
                    alpha, jb, up = a, i, True
        if jb >= 0:
            for i in range(n):
                if not held[i]:
                    x[i] += alpha * (z[i] - x[i])
            if up:
                x[jb], ahi[jb] = hi[jb], True
            else:
                x[jb], alo[jb] = lo[jb], True
            continue
        mmax = 0.0
        for i in range(n):
            x[i] = z[i]
        for i in range(n):
            if held[i]:
                s = q[i]
                for j in range(n):
                    s += H[i, j] * x[j]
                mu[i] = -s
                mmax = max(mmax, abs(mu[i]))
        ls = noise * (1.0 + mmax + qmax)
        worst = 0.0
        jw = -1
        for i in range(n):
            v = 0.0
            if ahi[i] and mu[i] < -ls:
                v = -mu[i]
            elif alo[i] and mu[i] > ls:
                v = mu[i]
            if v > worst:
                worst, jw = v, i
        if jw < 0:
            conv[m] = True
            return
        alo[jw] = False
        ahi[jw] = False
    for i in range(n):  # not settled: the last feasible iterate (the member is not verified)
        z[i] = x[i]
