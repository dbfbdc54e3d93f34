"""The violation scans of the compiled dual method (`_dual_kernel`).

A scan forms s = Cy − h' for every inequality row of a member and picks the row of largest
violation scaled by |c_i| (`_pick`, with selects instead of data-dependent branches). Two forms
of the same s: at y, one column-oriented product with Cᵀ (`_most_violated`, m·r), or from the
multipliers (`_dual_violated`, m·k): stationarity of the reduced problem gives y = w₀ − C_Aᵀλ_A,
so s = s₀ − Σ_a λ_a M[act_a] with s₀ = Cw₀ − h' per member and M = [C; C_E]Cᵀ shared by the batch.
The second only chooses rows: the chosen row is checked at y and the final set is checked at y.
"""

from __future__ import annotations

from e2eqp_cli.qp._kernel import member  # inlined where called (no call, no reference counting)


@member
def _acc_rows(A, lo, hi, coef, out):
    """out ← out + Σ_{lo ≤ j < hi} coef[j]·A[j] (rows four at a time: out is loaded and stored a
    quarter as often)."""
    n = out.shape[0]
    j = lo
    while j + 4 <= hi:
        c0, c1, c2, c3 = coef[j], coef[j + 1], coef[j + 2], coef[j + 3]
        for i in range(n):
            out[i] += A[j, i] * c0 + A[j + 1, i] * c1 + A[j + 2, i] * c2 + A[j + 3, i] * c3
        j += 4
    while j < hi:
        cj = coef[j]
        for i in range(n):
            out[i] += A[j, i] * cj
        j += 1


@member
def _pick(m, cn, icn, thr, live, s, eps, ynorm):
    """The row most violated by s = Cy − h, scaled by |c_i| (−1: none beyond the rounding of c_iᵀy
    and of h_i, thr_i = 100ε(1 + scale of h_i)); s_i ← the scaled violation of row i (0 for a row
    in the set, live_i = 0, or within the rounding). Selects, not branches: the comparisons are
    data-dependent and a mispredicted branch per row cost more than the product."""
    c = 100.0 * eps * ynorm
    best = 0.0
    for i in range(m):
        si = s[i]
        vi = si * icn[i] * live[i]
        vi = vi if si > thr[i] + c * cn[i] else 0.0
        s[i] = vi
        best = max(vi, best)
    if not best > 0.0:
        return -1
    for i in range(m):  # the first row of largest scaled violation
        if s[i] == best:
            return i
    return -1


@member
def _ynorm(y):
    v = 0.0
    for j in range(y.shape[0]):
        v = max(v, abs(y[j]))
    return v


@member
def _most_violated(Cc, cn, icn, hh, thr, y, live, s, eps):
    """`_pick` at y, s ← Cy − h as one column-oriented product (Cc = Cᵀ, (r, m))."""
    r, m = Cc.shape
    for i in range(m):
        s[i] = -hh[i]
    _acc_rows(Cc, 0, r, y, s)
    return _pick(m, cn, icn, thr, live, s, eps, _ynorm(y))


@member
def _dual_violated(Mc, s0, cn, icn, thr, act, lam, k, y, live, s, eps):
    """`_pick` from the multipliers: y = w₀ − C_Aᵀλ_A (stationarity), so Cy − h = s₀ − Σ_a λ_a M[act_a]
    with s₀ = Cw₀ − h and M = [C; C_E]Cᵀ (batch-shared): k rows of length m instead of r. For the
    choice of a row only: the chosen row is checked at y, and the final set is checked at y."""
    m = s0.shape[0]
    for i in range(m):
        s[i] = s0[i]
    a = 0
    while a + 4 <= k:
        i0, i1, i2, i3 = act[a], act[a + 1], act[a + 2], act[a + 3]
        l0, l1, l2, l3 = lam[a], lam[a + 1], lam[a + 2], lam[a + 3]
        for i in range(m):
            s[i] -= Mc[i0, i] * l0 + Mc[i1, i] * l1 + Mc[i2, i] * l2 + Mc[i3, i] * l3
        a += 4
    while a < k:
        ia, la = act[a], lam[a]
        for i in range(m):
            s[i] -= Mc[ia, i] * la
        a += 1
    return _pick(m, cn, icn, thr, live, s, eps, _ynorm(y))
