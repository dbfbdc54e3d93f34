"""Compiled dual active-set method (Goldfarb–Idnani) for a shared positive-definite H (numba).

With H = LLᵀ factored once per call and y = Lᵀz, every member's QP becomes a projection,

    min_y ½‖y − y₀‖²   s.t.  c_iᵀ y ≤ h_i (i < m),   c_iᵀ y = b_i (i ≥ m),   c_i = L⁻¹ g_i,   y₀ = −L⁻¹q,

so the matrix C = [G; E] L⁻ᵀ (rows c_iᵀ) is computed once for the whole batch; only y₀, h, b are
per member. The dual method starts at the unconstrained minimizer y₀ (dual feasible, λ = 0) and
adds the most violated constraint p: the primal step is along the part of c_p orthogonal to the
active normals N = Q₁R (z = Q₂Q₂ᵀc_p), the dual step r = R⁻¹Q₁ᵀc_p; a step is cut where an active
multiplier reaches zero (that constraint leaves, "partial step"), else p joins ("full step").
Adding and dropping update the QR factors of N with Givens rotations (O(n²) per step) instead of
refactoring. The objective increases monotonically, so a set never repeats (barring ties).

A warm start W (e.g. the previous rollout step's active set) is used as in a DAQP-style start:
its independent rows are added to the factorization directly, the equality-constrained optimum
on them is computed, rows with negative multipliers leave one at a time (most negative first)
until the point is dual feasible, and the dual iteration continues from there. Equalities are
always added first and never leave.

The final set is then solved exactly once more (y = y₀ − Q₁(Q₁ᵀy₀ − R⁻ᵀh_A), λ_A = R⁻¹Q₁ᵀ(y₀ − y))
and Q, R and the active list are kept for the implicit backward pass: for the KKT system
[H N_Aᵀ; N_A 0][u; v] = [g; 0], ũ = Q₂Q₂ᵀ L⁻¹g, v = R⁻¹Q₁ᵀ L⁻¹g, u = L⁻ᵀũ.

Status per member: 0 solved (verified afterwards by the caller), 1 iteration limit, 2 primal
infeasible (a violated row dependent on the active ones with no multiplier to release),
4 degenerate (a dependent or inconsistent equality): the caller hands members ≠ 0 to the torch path.
"""

from __future__ import annotations

import numpy as np

from e2eqp_cli.qp._kernel import HAVE_NUMBA, numba

OK, ITER, INFEASIBLE, DEGENERATE = 0, 1, 2, 4
prange = numba.prange if HAVE_NUMBA else range


# reassociation lets the dot products vectorize (results stay deterministic: the same code runs
# for a member whatever the thread split); no "nnan"/"ninf": the method compares against inf
_FAST = {"reassoc", "contract"}


def _njit(f):
    return (numba.njit(cache=True, nogil=True, fastmath=_FAST, error_model="numpy")(f)
            if HAVE_NUMBA else f)


def _pjit(f):
    return (numba.njit(cache=True, nogil=True, fastmath=_FAST, error_model="numpy", parallel=True)(f)
            if HAVE_NUMBA else f)


# Q is stored transposed (row j holds column j of the orthogonal factor): the rotations and the
# products with Q then run over contiguous memory.


@_njit
def _add_col(Q, R, k, d):
    """Append the column whose Qᵀ-image is d to N = Q₁R: Givens rotations zero d[k+1:] into d[k]
    (applied to Q's columns k..n−1, which leaves Q₁ and R untouched); R[:k+1, k] = d[:k+1]."""
    n = Q.shape[0]
    for j in range(n - 1, k, -1):
        a, b = d[j - 1], d[j]
        if b == 0.0:
            continue
        r = np.hypot(a, b)
        c, s = a / r, b / r
        d[j - 1], d[j] = r, 0.0
        for i in range(n):
            qa, qb = Q[j - 1, i], Q[j, i]
            Q[j - 1, i] = c * qa + s * qb
            Q[j, i] = c * qb - s * qa
    for i in range(k + 1):
        R[i, k] = d[i]
    for i in range(k + 1, n):
        R[i, k] = 0.0


@_njit
def _drop_col(Q, R, k, j, act, sgn, lam):
    """Remove column j of N (k columns): shift R's columns left, restore the triangle with
    Givens rotations on rows (i, i+1), applied to Q's columns; shift act, sgn, lam."""
    n = Q.shape[0]
    for col in range(j, k - 1):
        for i in range(k):
            R[i, col] = R[i, col + 1]
        act[col], sgn[col], lam[col] = act[col + 1], sgn[col + 1], lam[col + 1]
    for i in range(k):
        R[i, k - 1] = 0.0
    for i in range(j, k - 1):
        a, b = R[i, i], R[i + 1, i]
        if b == 0.0:
            continue
        r = np.hypot(a, b)
        c, s = a / r, b / r
        for col in range(i, k - 1):
            ra, rb = R[i, col], R[i + 1, col]
            R[i, col] = c * ra + s * rb
            R[i + 1, col] = c * rb - s * ra
        R[i + 1, i] = 0.0
        for row in range(n):
            qa, qb = Q[i, row], Q[i + 1, row]
            Q[i, row] = c * qa + s * qb
            Q[i + 1, row] = c * qb - s * qa


@_njit
def _qt(Q, c, sign, d):
    """d ← Qᵀ(sign·c)."""
    n = Q.shape[0]
    for j in range(n):
        s = 0.0
        for i in range(n):
            s += Q[j, i] * c[i]
        d[j] = sign * s


@_njit
def _rsolve(R, k, x):
    """x[:k] ← R⁻¹x[:k] (upper triangular)."""
    for i in range(k - 1, -1, -1):
        s = x[i]
        for j in range(i + 1, k):
            s -= R[i, j] * x[j]
        x[i] = s / R[i, i]


@_njit
def _rtsolve(R, k, x):
    """x[:k] ← R⁻ᵀx[:k]."""
    for i in range(k):
        s = x[i]
        for j in range(i):
            s -= R[j, i] * x[j]
        x[i] = s / R[i, i]


@_njit
def _eqp(Q, R, k, act, sgn, y0, hh, y, lam, w):
    """The optimum on the active set: y = y₀ − Q₁(Q₁ᵀy₀ − R⁻ᵀh_A), λ_A = R⁻¹Q₁ᵀ(y₀ − y)."""
    n = Q.shape[0]
    for a in range(k):
        w[a] = sgn[a] * hh[act[a]]
    _rtsolve(R, k, w)
    for a in range(k):
        s = 0.0
        for i in range(n):
            s += Q[a, i] * y0[i]
        lam[a] = s - w[a]  # Q₁ᵀ(y₀ − y) = Q₁ᵀy₀ − R⁻ᵀh_A
        w[a] = lam[a]
    for i in range(n):
        y[i] = y0[i]
    for a in range(k):
        wa = w[a]
        for i in range(n):
            y[i] -= Q[a, i] * wa
    _rsolve(R, k, lam)


@_njit
def _member(Ct, cn, m, p, Linv, q, hh, warm, use_warm, max_steps, eps, Q, R, act, sgn, y, lam):
    """One member: returns (status, number of active rows k, steps)."""
    n = Ct.shape[1]
    mp = m + p
    y0 = np.empty(n, dtype=q.dtype)
    d = np.empty(n, dtype=q.dtype)
    dz = np.empty(n, dtype=q.dtype)
    r = np.empty(n, dtype=q.dtype)
    w = np.empty(n, dtype=q.dtype)
    inact = np.zeros(mp, dtype=np.bool_)
    for i in range(n):
        s = 0.0
        for j in range(i + 1):
            s -= Linv[i, j] * q[j]
        y0[i] = s
        y[i] = s
        for j in range(n):
            Q[i, j] = 1.0 if i == j else 0.0
    k = 0
    status = OK
    dep = 1e3 * eps  # |Q₂ᵀc|² ≤ dep·|c|²: c is (numerically) dependent on the active rows
    # equalities first, then the warm rows: added to the factorization directly
    for t in range(mp):
        i = m + t if t < p else t - p
        if i < m and not (use_warm and warm[i]):
            continue
        if k == n:
            if i >= m:
                status = DEGENERATE
            break
        _qt(Q, Ct[i], 1.0, d)
        s2 = 0.0
        for j in range(k, n):
            s2 += d[j] * d[j]
        if s2 <= dep * cn[i] * cn[i]:
            if i >= m:
                status = DEGENERATE  # a dependent equality (redundant or inconsistent)
            continue
        _add_col(Q, R, k, d)
        act[k], sgn[k] = i, 1.0
        inact[i] = True
        k += 1
    if status != OK:
        return status, k, 0
    steps = 0
    if k:
        _eqp(Q, R, k, act, sgn, y0, hh, y, lam, w)
        while True:  # leave rows with a negative multiplier, most negative first
            jw = -1
            worst = 0.0
            lmax = 0.0
            for a in range(k):
                lmax = max(lmax, abs(lam[a]))
            for a in range(k):
                if act[a] < m and lam[a] < worst - eps * (1.0 + lmax):
                    worst, jw = lam[a], a
            if jw < 0:
                break
            inact[act[jw]] = False
            _drop_col(Q, R, k, jw, act, sgn, lam)
            k -= 1
            steps += 1
            _eqp(Q, R, k, act, sgn, y0, hh, y, lam, w)
        for a in range(k):
            if act[a] < m and lam[a] < 0.0:
                lam[a] = 0.0
    # the dual iteration; then the exact solve on the final set, and, where that solve (rounding
    # accumulated over many steps, float32 above all) leaves a row violated, the iteration again
    for _round in range(4):
        ynorm = 0.0
        while True:
            # the most violated inequality (scaled by |c_i|)
            ynorm = 0.0
            for i in range(n):
                ynorm = max(ynorm, abs(y[i]))
            p_ = -1
            best = 0.0
            for i in range(m):
                if inact[i]:
                    continue
                s = -hh[i]
                ci = Ct[i]
                for j in range(n):
                    s += ci[j] * y[j]
                if s > 100.0 * eps * (1.0 + abs(hh[i]) + cn[i] * ynorm):
                    v = s / cn[i]
                    if v > best:
                        best, p_ = v, i
            if p_ < 0:
                break
            lam_p = 0.0
            added = False
            while not added:
                if steps >= max_steps:
                    return ITER, k, steps
                steps += 1
                _qt(Q, Ct[p_], 1.0, d)
                s2 = 0.0
                for j in range(k, n):
                    s2 += d[j] * d[j]
                for a in range(k):
                    r[a] = d[a]
                _rsolve(R, k, r)
                t1 = np.inf
                jdrop = -1
                for a in range(k):
                    if act[a] < m and r[a] > 0.0:
                        t = lam[a] / r[a]
                        if t < t1:
                            t1, jdrop = t, a
                sp = -hh[p_]
                for j in range(n):
                    sp += Ct[p_, j] * y[j]
                t2 = np.inf
                if s2 > dep * cn[p_] * cn[p_]:
                    t2 = sp / s2
                    for i in range(n):
                        dz[i] = 0.0
                    for j in range(k, n):
                        dj = d[j]
                        for i in range(n):
                            dz[i] += Q[j, i] * dj
                if t2 == np.inf and t1 == np.inf:
                    return INFEASIBLE, k, steps
                if t2 <= t1:
                    for i in range(n):
                        y[i] -= t2 * dz[i]
                    for a in range(k):
                        lam[a] -= t2 * r[a]
                    lam_p += t2
                    _add_col(Q, R, k, d)
                    act[k], sgn[k], lam[k] = p_, 1.0, lam_p
                    inact[p_] = True
                    k += 1
                    added = True
                else:
                    if t2 < np.inf:
                        for i in range(n):
                            y[i] -= t1 * dz[i]
                    for a in range(k):
                        lam[a] -= t1 * r[a]
                    lam_p += t1
                    inact[act[jdrop]] = False
                    _drop_col(Q, R, k, jdrop, act, sgn, lam)
                    k -= 1
        if k:
            _eqp(Q, R, k, act, sgn, y0, hh, y, lam, w)
        ynorm = 0.0
        for i in range(n):
            ynorm = max(ynorm, abs(y[i]))
        again = False
        for i in range(m):
            if inact[i]:
                continue
            s = -hh[i]
            for j in range(n):
                s += Ct[i, j] * y[j]
            if s > 100.0 * eps * (1.0 + abs(hh[i]) + cn[i] * ynorm):
                again = True
                break
        if not again:
            break
    return status, k, steps


@_njit
def _solve_range(Ct, cn, m, p, Linv, q, hh, warm, use_warm, max_steps, eps, Qs, Rs, acts, sgns,
                 kk, z, lam_out, status, steps, lo, hi):
    n = Ct.shape[1]
    y = np.empty(n, dtype=q.dtype)
    lam = np.empty(n, dtype=q.dtype)
    for mi in range(lo, hi):
        st, k, it = _member(Ct, cn, m, p, Linv, q[mi], hh[mi], warm[mi if use_warm else 0], use_warm,
                            max_steps, eps, Qs[mi], Rs[mi], acts[mi], sgns[mi], y, lam)
        status[mi], kk[mi], steps[mi] = st, k, it
        for i in range(n):  # z = L⁻ᵀ y
            s = 0.0
            for j in range(i, n):
                s += Linv[j, i] * y[j]
            z[mi, i] = s
        for i in range(m + p):
            lam_out[mi, i] = 0.0
        for a in range(k):
            lam_out[mi, acts[mi, a]] = sgns[mi, a] * lam[a]


@_njit
def solve(Ct, cn, m, p, Linv, q, hh, warm, use_warm, max_steps, eps, Qs, Rs, acts, sgns, kk, z,
          lam, status, steps):
    """Every member, one thread (outputs in place)."""
    _solve_range(Ct, cn, m, p, Linv, q, hh, warm, use_warm, max_steps, eps, Qs, Rs, acts, sgns,
                 kk, z, lam, status, steps, 0, q.shape[0])


@_pjit
def solve_parallel(Ct, cn, m, p, Linv, q, hh, warm, use_warm, max_steps, eps, Qs, Rs, acts, sgns,
                   kk, z, lam, status, steps, chunks):
    """The batch split into `chunks` contiguous pieces, one per numba thread."""
    M = q.shape[0]
    for c in prange(chunks):
        lo = (M * c) // chunks
        hi = (M * (c + 1)) // chunks
        _solve_range(Ct, cn, m, p, Linv, q, hh, warm, use_warm, max_steps, eps, Qs, Rs, acts, sgns,
                     kk, z, lam, status, steps, lo, hi)
