"""Compiled dual active-set method (Goldfarb–Idnani) for a shared positive-definite H (numba).

With H = LLᵀ factored once per call, y = Lᵀz, and (when E is shared and well conditioned) the
equalities eliminated once per call (`_dual`: y = y_E + Q₂w with Q₂ an orthonormal basis of the
null space of E L⁻ᵀ, so z = P b + T w, T = L⁻ᵀQ₂), every member's QP becomes a projection in
r = n − p variables,

    min_w ½‖w − w₀‖²   s.t.  c_iᵀ w ≤ h'_i (i < m),   [c_iᵀ w = b_i (i ≥ m, equalities kept)],

with c_i = Tᵀg_i (the rows of C, computed once for the batch), w₀ = −Tᵀq and h' = h − (GP) b per
member. The dual method starts at the unconstrained minimizer w₀ (dual feasible, λ = 0) and adds
the most violated constraint p: the primal step is along the part of c_p orthogonal to the
active normals N = Q₁R (dz = Q₂Q₂ᵀc_p), the dual step r = R⁻¹Q₁ᵀc_p; a step is cut where an
active multiplier reaches zero (that constraint leaves, "partial step"), else p joins ("full
step"). Adding updates the QR factors of N with one Householder reflection of Q₂ (after which
dz is α times its first row: no product), dropping with Givens rotations (O(r²) per step), never
refactoring. The objective increases monotonically, so a set never repeats (barring ties). The
violations C w − h' are scanned by `_dual_scan` (from the multipliers during the iteration, at
w for the final check).

A warm start W (e.g. the previous rollout step's active set) is used as in a DAQP-style start:
its independent rows are added to the factorization directly, the equality-constrained optimum
on them is computed, rows with negative multipliers leave one at a time (most negative first)
until the point is dual feasible, and the dual iteration continues from there. Kept equalities
(E not eliminated) are always added first and never leave.

The final set is then solved exactly once more (w = w₀ − Q₁(Q₁ᵀw₀ − R⁻ᵀh_A), λ_A = R⁻¹Q₁ᵀ(w₀ − w))
and Q₁, R and the active list are kept for the implicit backward pass (`_dual_adjoint`).

Status per member: 0 solved (verified afterwards, `_dual_batch`), 1 iteration limit, 2 primal
infeasible, certified in the kernel (a violated row dependent on the active ones with no multiplier
to release, which `_implied` does not show to hold on the set's face, and whose Farkas certificate
`_dual_cert._farkas` accepts): final, no torch-path run; 3 not verified (such a stop the certificate
does not accept, a fold with a multiplier of the wrong sign, or a final set with an inequality
multiplier of the wrong sign, `_signs_ok`) and 4 degenerate (a dependent or inconsistent kept
equality): these go to the torch path. A violated dependent row that `_implied` shows to hold on
the set's face (a degenerate vertex: more rows through it than variables, its violation the
rounding of y) is left out of the scans instead; the final verification checks it with the others.
"""

from __future__ import annotations

import math

import numpy as np

from e2eqp_cli.qp._dual_cert import _farkas
from e2eqp_cli.qp._dual_scan import _acc_rows, _dual_violated, _most_violated, _ynorm

# member: inlined where called (no call, no reference counting); _njit: called (`_member`)
from e2eqp_cli.qp._kernel import _njit, member

OK, ITER, INFEASIBLE, UNSURE, DEGENERATE = 0, 1, 2, 3, 4

# Q is stored transposed (row j holds column j of the orthogonal factor): the reflections, the
# rotations and the products with Q run over contiguous memory. So is R (Rt[a] holds column a of
# the triangle, Rt[a, i] = R[i, a]), with ri[a] = 1/R[a, a]: the back substitution R⁻¹x, once
# per step, then runs by contiguous columns with no division on its critical path.


@member
def _add_col(Q, Rt, ri, k, d, w):
    """Append the column whose Qᵀ-image is d to N = Q₁R: one Householder reflection of Q's
    columns k..r−1 (which leaves Q₁ and R untouched) maps d[k:] to (α, 0, …); R[:k+1, k] =
    d[:k+1]. Returns α (then Q₂Q₂ᵀc = α·Q[k] for the column c added). w: workspace (r)."""
    r = Q.shape[0]
    a = d[k]
    s2 = 0.0
    for j in range(k + 1, r):
        s2 += d[j] * d[j]
    alpha = a
    if s2 > 0.0:
        nrm = math.sqrt(a * a + s2)
        alpha = -nrm if a > 0.0 else nrm
        u0 = a - alpha  # |u0| = |a| + nrm: no cancellation
        beta = 2.0 / (u0 * u0 + s2)
        for i in range(r):
            w[i] = u0 * Q[k, i]
        for j in range(k + 1, r):
            dj = d[j]
            for i in range(r):
                w[i] += dj * Q[j, i]
        bu = beta * u0
        for i in range(r):
            Q[k, i] -= bu * w[i]
        for j in range(k + 1, r):
            bd = beta * d[j]
            for i in range(r):
                Q[j, i] -= bd * w[i]
            d[j] = 0.0
    d[k] = alpha
    for i in range(k + 1):
        Rt[k, i] = d[i]
    ri[k] = 1.0 / alpha
    return alpha


@member
def _drop_col(Q, Rt, ri, k, j, act, lam, d):
    """Remove column j of N (k columns): shift R's columns left, restore the triangle with
    Givens rotations on rows (i, i+1), applied to Q's columns and to d = Qᵀc; shift act, lam."""
    r = Q.shape[0]
    for col in range(j, k - 1):
        act[col], lam[col] = act[col + 1], lam[col + 1]
    for col in range(j, k - 1):  # columns of R are rows of Rt: contiguous
        for i in range(col + 2):
            Rt[col, i] = Rt[col + 1, i]
    for i in range(j, k - 1):
        a, b = Rt[i, i], Rt[i, i + 1]
        if b == 0.0:
            continue
        hi = 1.0 / math.sqrt(a * a + b * b)
        c, s = a * hi, b * hi
        for col in range(i, k - 1):
            ra, rb = Rt[col, i], Rt[col, i + 1]
            Rt[col, i] = c * ra + s * rb
            Rt[col, i + 1] = c * rb - s * ra
        Rt[i, i + 1] = 0.0
        for row in range(r):
            qa, qb = Q[i, row], Q[i + 1, row]
            Q[i, row] = c * qa + s * qb
            Q[i + 1, row] = c * qb - s * qa
        da, db = d[i], d[i + 1]
        d[i], d[i + 1] = c * da + s * db, c * db - s * da
    for i in range(j, k - 1):
        ri[i] = 1.0 / Rt[i, i]


@member
def _qt(Q, C, row, d):
    """d ← Qᵀc with c = C[row] (indexed in place: a row view would cost a reference count)."""
    r = Q.shape[0]
    for j in range(r):
        s = 0.0
        for i in range(r):
            s += Q[j, i] * C[row, i]
        d[j] = s


@member
def _rsolve(R, k, x):
    """x[:k] ← R⁻¹x[:k] (upper triangular; by columns: no short reductions)."""
    for i in range(k - 1, -1, -1):
        xi = x[i] / R[i, i]
        x[i] = xi
        for j in range(i):
            x[j] -= R[j, i] * xi


@member
def _rsolve_t(Rt, ri, k, x):
    """x[:k] ← R⁻¹x[:k] from Rt = Rᵀ and ri = 1/diag(R) (by contiguous columns of R)."""
    for i in range(k - 1, -1, -1):
        xi = x[i] * ri[i]
        x[i] = xi
        for j in range(i):
            x[j] -= Rt[i, j] * xi


@member
def _rtsolve(Rt, ri, k, x):
    """x[:k] ← R⁻ᵀx[:k] (dot products with the contiguous columns of R)."""
    for i in range(k):
        v = x[i]
        for j in range(i):
            v -= Rt[i, j] * x[j]
        x[i] = v * ri[i]


@member
def _eqp(Q, Rt, ri, k, act, w0, hh, y, lam, t):
    """The optimum on the active set: y = w₀ − Q₁(Q₁ᵀw₀ − R⁻ᵀh_A), λ_A = R⁻¹Q₁ᵀ(w₀ − y)."""
    r = Q.shape[0]
    for a in range(k):
        t[a] = hh[act[a]]
    _rtsolve(Rt, ri, k, t)
    for a in range(k):
        s = 0.0
        for i in range(r):
            s += Q[a, i] * w0[i]
        lam[a] = s - t[a]  # Q₁ᵀ(w₀ − y) = Q₁ᵀw₀ − R⁻ᵀh_A
        t[a] = lam[a]
    for i in range(r):
        y[i] = w0[i]
    for a in range(k):
        ta = t[a]
        for i in range(r):
            y[i] -= Q[a, i] * ta
    _rsolve_t(Rt, ri, k, lam)


@member
def _implied(rr, hh, thr, cn, act, k, m, p, eps, ynorm, sp, exact_y, slack):
    """Whether row p, dependent on the k active rows (c_p = Σ_a r_a c_a, r = rr[:k]) with no
    inequality r_a > 0 and violated by sp at y, holds where they hold with equality: there
    c_pᵀw = Σ_a r_a h_a, so p holds if the certificate Σ_a r_a h_a − h_p is at most slack·(1 + its
    scale) (the rounding of that sum in float64; float32 data's own rounding, to the tolerance).
    Otherwise c_pᵀw ≥ Σ_a r_a h_a > h_p wherever the set's rows hold (r_a ≤ 0 on the inequalities):
    infeasibility. At the exact y of the set (exact_y), sp must also be what the certificate and
    the rounding of the set's rows give p through r: each row within its own threshold of
    `_dual_scan._pick`, |Σ_a r_a e_a| ≤ Σ_a |r_a| thr_a."""
    cert, scale = -hh[p], abs(hh[p])
    c = 100.0 * eps * ynorm
    allowed = thr[p] + c * cn[p]
    for a in range(k):
        i = act[a]
        v = rr[a] * hh[i]
        cert += v
        scale += abs(v)
        allowed += abs(rr[a]) * ((thr[i] + c * cn[i]) if i < m else 100.0 * eps * (1.0 + abs(hh[i]) + ynorm))
    return cert <= slack * (1.0 + scale) and (sp <= allowed + max(cert, 0.0) or not exact_y)


@member
def _fold(lam, rr, act, k, m, lam_p):
    """λ_A += λ_p r (y unchanged: λ_p c_p = λ_p Σ_a r_a c_a); whether every inequality λ_a stays ≥ 0."""
    ok = True
    for a in range(k):
        lam[a] += lam_p * rr[a]
        if act[a] < m and lam[a] < 0.0:
            ok = False
    return ok


@member
def _signs_ok(lam, act, k, m, tol):
    """Whether no inequality multiplier of the final set is below −tol·(1 + max |λ|): at an
    over-determined vertex the final solve on a set can be exact for z with a multiplier of the
    wrong sign (z optimal, λ no certificate of it: measured, −5.9e-2 on one member of 2048), which
    the residuals do not see."""
    lmax = 0.0
    for a in range(k):
        lmax = max(lmax, abs(lam[a]))
    for a in range(k):
        if act[a] < m and lam[a] < -tol * (1.0 + lmax):
            return False
    return True


@_njit  # a call: inlined into its loop too it compiled 1.8x longer for ~20 % more speed at n <= 4
def _member(Ct, Cc, Mc, cn, icn, m, pk, w0, hh, thr, warm, use_warm, max_steps, eps, slack, tol, stretch, Q,
            Rt, ri, act, y, lam, live, d, dz, rr, t, s, s0):
    """One member: returns (status, number of active rows k, steps). live (m + pk): 1.0 for a row
    out of the set, 0.0 in it; d, dz, rr, t: workspaces (r), s, s0: workspaces (m)."""
    r = Ct.shape[1]
    mp = m + pk
    for i in range(mp):
        live[i] = 1.0
    for i in range(r):
        y[i] = w0[i]
        for j in range(r):
            Q[i, j] = 1.0 if i == j else 0.0
    k = 0
    status = OK
    left_out = False  # a row left out of the scans at a degenerate vertex (`_implied`)
    dep = 1e3 * eps  # |Q₂ᵀc|² ≤ dep·|c|²: c is (numerically) dependent on the active rows
    # kept equalities first, then the warm rows: added to the factorization directly
    for tt in range(mp):
        i = m + tt if tt < pk else tt - pk
        if i < m and not (use_warm and warm[i]):
            continue
        if k == r:
            if i >= m:
                status = DEGENERATE
            break
        _qt(Q, Ct, i, d)
        s2 = 0.0
        for j in range(k, r):
            s2 += d[j] * d[j]
        if s2 <= dep * cn[i] * cn[i]:
            if i >= m:
                status = DEGENERATE  # a dependent equality (redundant or inconsistent)
            continue
        _add_col(Q, Rt, ri, k, d, t)
        act[k] = i
        live[i] = 0.0
        k += 1
    if status != OK:
        return status, k, 0
    steps = 0
    if k:
        _eqp(Q, Rt, ri, k, act, w0, hh, y, lam, t)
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
            live[act[jw]] = 1.0
            _drop_col(Q, Rt, ri, k, jw, act, lam, d)
            k -= 1
            steps += 1
            _eqp(Q, Rt, ri, k, act, w0, hh, y, lam, t)
        for a in range(k):
            if act[a] < m and lam[a] < 0.0:
                lam[a] = 0.0
    # the dual iteration; then the exact solve on the final set, and, where that solve (rounding
    # accumulated over many steps) leaves a row violated, the iteration again
    for i in range(m):  # s₀ = Cw₀ − h, for the scans from the multipliers
        s0[i] = -hh[i]
    _acc_rows(Cc, 0, r, w0, s0)
    for _round in range(4):
        while True:
            if _round == 0:
                p_ = _dual_violated(Mc, s0, cn, icn, thr, act, lam, k, y, live, s, eps)
                if p_ >= 0:  # the chosen row must be violated at y too (rounding of the two forms)
                    sp = -hh[p_]
                    for j in range(r):
                        sp += Ct[p_, j] * y[j]
                    if not sp > thr[p_] + 100.0 * eps * cn[p_] * _ynorm(y):
                        p_ = _most_violated(Cc, cn, icn, hh, thr, y, live, s, eps)
            else:
                p_ = _most_violated(Cc, cn, icn, hh, thr, y, live, s, eps)
            if p_ < 0:
                break
            lam_p = 0.0
            _qt(Q, Ct, p_, d)
            while True:
                if steps >= max_steps:
                    return ITER, k, steps
                steps += 1
                s2 = 0.0
                for j in range(k, r):
                    s2 += d[j] * d[j]
                for a in range(k):
                    rr[a] = d[a]
                _rsolve_t(Rt, ri, k, rr)
                t1 = np.inf  # the ratio test, with selects (as the scan); t: workspace
                for a in range(k):
                    ra = rr[a]
                    tq = lam[a] / ra
                    tq = tq if (ra > 0.0) & (act[a] < m) else np.inf
                    t[a] = tq
                    t1 = min(t1, tq)
                jdrop = -1
                if t1 < np.inf:
                    for a in range(k):
                        if t[a] == t1:
                            jdrop = a
                            break
                sp = -hh[p_]
                for j in range(r):
                    sp += Ct[p_, j] * y[j]
                full = s2 > dep * cn[p_] * cn[p_]
                t2 = sp / s2 if full else np.inf
                if t2 == np.inf and t1 == np.inf:
                    # a degenerate vertex (p holds on the set's face, `_implied`): p leaves the scans;
                    # checked at the exact y after the iteration, where a violation is no rounding of y
                    if not _implied(rr, hh, thr, cn, act, k, m, p_, eps, _ynorm(y), sp, _round > 0, slack):
                        cert = _farkas(Ct, cn, rr, act, k, m, p_, hh, thr, y, w0, dz, eps, slack, tol, stretch)
                        return (INFEASIBLE if cert else UNSURE), k, steps
                    if not _fold(lam, rr, act, k, m, lam_p):
                        return UNSURE, k, steps
                    live[p_] = 0.0
                    left_out = True
                    break
                if t2 <= t1:  # full step: p joins; dz = α·Q[k] after the reflection
                    alpha = _add_col(Q, Rt, ri, k, d, t)
                    ta = t2 * alpha
                    for i in range(r):
                        y[i] -= ta * Q[k, i]
                    for a in range(k):
                        lam[a] -= t2 * rr[a]
                    act[k], lam[k] = p_, lam_p + t2
                    live[p_] = 0.0
                    k += 1
                    break
                if full:  # partial step: dz = Q₂Q₂ᵀc_p, then row jdrop leaves
                    for i in range(r):
                        dz[i] = 0.0
                    for j in range(k, r):
                        dj = d[j]
                        for i in range(r):
                            dz[i] += Q[j, i] * dj
                    for i in range(r):
                        y[i] -= t1 * dz[i]
                for a in range(k):
                    lam[a] -= t1 * rr[a]
                lam_p += t1
                live[act[jdrop]] = 1.0
                _drop_col(Q, Rt, ri, k, jdrop, act, lam, d)
                k -= 1
        if k:
            _eqp(Q, Rt, ri, k, act, w0, hh, y, lam, t)
        if left_out:  # rows left out at a degenerate vertex are checked again at the exact y
            for i in range(m):
                live[i] = 1.0
            for a in range(k):
                live[act[a]] = 0.0
            left_out = False
        if _most_violated(Cc, cn, icn, hh, thr, y, live, s, eps) < 0:
            break
    if not _signs_ok(lam, act, k, m, tol):
        return UNSURE, k, steps  # not verified: the torch path decides
    return status, k, steps
