"""The batch around the compiled dual method (`_dual_kernel`): per-member data in, verified answers out.

For every member (numba, one chunk of the batch per thread): h' = h − (GP)b and w₀ = −Tᵀq, the
dual iteration in the reduced coordinates w, then z = P b + T w, the multipliers (ν of
eliminated equalities from ν = −Pᵀ(q + Gᵀλ) − S b, S = (E H⁻¹ Eᵀ)⁻¹), the relative KKT residuals
in the original coordinates (the same formulas as `solver.residuals`), and the weakly active rows.
The final Q₁ (k × r) and R (k × k) are copied out for the backward pass.

Everything runs in float64; a float32 batch arrives upcast (exactly) and, with `round32`, its
z, λ, ν are rounded to float32 before the residuals are taken, so these are the residuals of
the answer returned.

`fac` is the tuple (H, G, E, T, P, GP, S, Ct, Cc, Mc, stretch) of `_dual._Factor` (Cc = Ctᵀ of the
inequality rows, Mc = Ct Cc, stretch = (1/σ_min(T), σ_max(T)/σ_min(T)) for `_dual_cert`).
"""

from __future__ import annotations

import numpy as np

from e2eqp_cli.qp import _kernel
from e2eqp_cli.qp._dual_kernel import _member
from e2eqp_cli.qp._threads import claim, piece, prange
from e2eqp_cli.qp._threads import njit as _njit
from e2eqp_cli.qp._threads import pjit as _pjit


@_kernel.member
def _residuals(H, G, E, q, h, b, z, lam, nu, Hz, rd, s):
    """(pres, dres) of one member, as `solver.residuals`; s ← Gz (for the weakly active rows)."""
    n, m, p = H.shape[0], G.shape[0], E.shape[0]
    aHz, aq, den = 0.0, 0.0, 0.0
    for i in range(n):
        v = 0.0
        for j in range(n):
            v += H[i, j] * z[j]
        Hz[i] = v
        rd[i] = v + q[i]
        aHz, aq = max(aHz, abs(v)), max(aq, abs(q[i]))
    den = max(aHz, aq)
    pres = 0.0
    if m:
        agl, agz, ah, viol = 0.0, 0.0, 0.0, 0.0
        for i in range(n):
            Hz[i] = 0.0  # Gᵀλ
        for a in range(m):
            v = 0.0
            la = lam[a]
            for j in range(n):
                v += G[a, j] * z[j]
                Hz[j] += G[a, j] * la
            s[a] = v
            agz, ah, viol = max(agz, abs(v)), max(ah, abs(h[a])), max(viol, v - h[a])
        for i in range(n):
            rd[i] += Hz[i]
            agl = max(agl, abs(Hz[i]))
        den = max(den, agl)
        pres = max(pres, viol / (1.0 + max(agz, ah)))
    if p:
        aen, aez, ab, err = 0.0, 0.0, 0.0, 0.0
        for i in range(n):
            Hz[i] = 0.0  # Eᵀν
        for a in range(p):
            v = 0.0
            na = nu[a]
            for j in range(n):
                v += E[a, j] * z[j]
                Hz[j] += E[a, j] * na
            aez, ab, err = max(aez, abs(v)), max(ab, abs(b[a])), max(err, abs(v - b[a]))
        for i in range(n):
            rd[i] += Hz[i]
            aen = max(aen, abs(Hz[i]))
        den = max(den, aen)
        pres = max(pres, err / (1.0 + max(aez, ab)))
    ar = 0.0
    for i in range(n):
        ar = max(ar, abs(rd[i]))
    return pres, ar / (1.0 + den)


@_kernel.member
def tmul(T, x, out, sign):
    """out = sign · Tᵀx (sign ±1: the same bits as accumulating ±T[i, j]·x[i] from zero)."""
    n, r = T.shape
    for j in range(r):
        out[j] = 0.0
    for i in range(n):
        xi = sign * x[i]
        for j in range(r):
            out[j] += T[i, j] * xi


@_kernel.member
def _outputs(fac, m, pe, q, h, b, y, lam, k, act, round32, z, lo, nu, wn):
    """z = P b + T y, λ and ν of one member (rounded to float32 with `round32`)."""
    G, T, P, S = fac[1], fac[3], fac[4], fac[6]
    n, r = T.shape
    for i in range(n):
        v = 0.0
        for j in range(r):
            v += T[i, j] * y[j]
        for j in range(pe):
            v += P[i, j] * b[j]
        z[i] = v
    for i in range(lo.shape[0]):
        lo[i] = 0.0
    for a in range(k):
        lo[act[a]] = lam[a]
    if pe:  # ν = −Pᵀ(q + Gᵀλ) − S b
        for i in range(n):
            wn[i] = q[i]
        for a in range(k):
            la, ia = lam[a], act[a]
            for i in range(n):
                wn[i] += G[ia, i] * la
        for j in range(pe):
            v = 0.0
            for i in range(n):
                v -= P[i, j] * wn[i]
            for i in range(pe):
                v -= S[j, i] * b[i]
            lo[m + j] = v
    for i in range(lo.shape[0] - m):
        nu[i] = lo[m + i]
    if round32:
        for i in range(n):
            z[i] = np.float32(z[i])
        for i in range(lo.shape[0]):
            lo[i] = np.float32(lo[i])
        for i in range(nu.shape[0]):
            nu[i] = np.float32(nu[i])


@_njit
def _solve_range(fac, cn, m, pe, pk, q, h, b, warm, use_warm, max_steps, eps, tol, round32,
                 Qs, Rs, acts, kk, z, lam_out, status, steps, pres, dres, active, lo, hi):
    n, r = fac[3].shape
    p = b.shape[1]
    mk = m + pk
    big = max(r, m, n, 1)
    Q = np.empty((r, r))
    Rt = np.empty((r, r))
    ri = np.empty(max(r, 1))
    act = np.empty(max(r, 1), dtype=np.int64)
    y = np.empty(r)
    lam = np.empty(max(r, 1))
    w0 = np.empty(r)
    hh = np.empty(max(mk, 1))
    thr = np.empty(max(m, 1))
    icn = np.empty(max(m, 1))
    for i in range(m):
        icn[i] = 1.0 / cn[i]
    d, dz, rr, t = np.empty(big), np.empty(big), np.empty(big), np.empty(big)
    sc, s0 = np.empty(big), np.empty(m)
    nu = np.empty(p)
    Hz = np.empty(n)
    rd = np.empty(n)
    sg = np.empty(max(m, 1))
    live = np.empty(max(mk, 1))
    _members(fac, cn, m, pe, pk, q, h, b, warm, use_warm, max_steps, eps, tol, round32, Qs, Rs, acts,
             kk, z, lam_out, status, steps, pres, dres, active, lo, hi, Q, Rt, ri, act, y, lam, w0, hh,
             thr, icn, d, dz, rr, t, sc, s0, nu, Hz, rd, sg, live)


@_kernel._njit  # the member loop without reference counting: the scratch comes from `_solve_range`
def _members(fac, cn, m, pe, pk, q, h, b, warm, use_warm, max_steps, eps, tol, round32, Qs, Rs, acts,
             kk, z, lam_out, status, steps, pres, dres, active, lo, hi, Q, Rt, ri, act, y, lam, w0, hh,
             thr, icn, d, dz, rr, t, sc, s0, nu, Hz, rd, sg, live):
    H, G, T, GP, Ct, Cc, Mc = fac[0], fac[1], fac[3], fac[5], fac[7], fac[8], fac[9]
    n, r = T.shape
    # how far a row dependent on a member's set may miss its face and still be taken as holding
    # (`_dual_kernel._implied`): float64's rounding; for float32 data, whose rounding moves rows
    # that meet at a vertex apart by ~1e-7, a tenth of the tolerance
    slack = 0.1 * tol if round32 else 1e3 * eps
    for mi in range(np.uint64(lo), np.uint64(hi)):  # unsigned: no negative-index wraparound (`_threads`)
        qm, hm, bm = q[mi], h[mi], b[mi]
        for i in range(m):  # h' = h − (GP)b, and the scale of its rounding
            v, va = hm[i], abs(hm[i])
            for j in range(pe):
                gb = GP[i, j] * bm[j]
                v -= gb
                va += abs(gb)
            hh[i], thr[i] = v, 100.0 * eps * (1.0 + va)
        for i in range(pk):
            hh[m + i] = bm[i]
        tmul(T, qm, w0, -1.0)  # w₀ = −Tᵀq
        st, k, it = _member(Ct, Cc, Mc, cn, icn, m, pk, w0, hh, thr, warm[mi if use_warm else np.uint64(0)],
                            use_warm, max_steps, eps, slack, tol, fac[10], Q, Rt, ri, act, y, lam, live, d, dz, rr,
                            t, sc, s0)
        status[mi], kk[mi], steps[mi] = st, k, it
        for a in range(k):
            acts[mi, a] = act[a]
            for i in range(r):
                Qs[mi, a, i] = Q[a, i]
            for i in range(a + 1):
                Rs[mi, i, a] = Rt[a, i]
        zm, lm = z[mi], lam_out[mi]
        _outputs(fac, m, pe, qm, hm, bm, y, lam, k, act, round32, zm, lm, nu, rd)
        pr, dr = _residuals(H, G, fac[2], qm, hm, bm, zm, lm[:m], nu, Hz, rd, sg)
        pres[mi], dres[mi] = pr, dr
        for i in range(m):
            active[mi, i] = sg[i] - hm[i] >= -10.0 * tol * (1.0 + abs(hm[i]))
        for a in range(k):
            if act[a] < m:
                active[mi, act[a]] = True


@_njit
def solve(fac, cn, m, pe, pk, q, h, b, warm, use_warm, max_steps, eps, tol, round32, Qs, Rs, acts,
          kk, z, lam, status, steps, pres, dres, active):
    """Every member, one thread (outputs in place)."""
    _solve_range(fac, cn, m, pe, pk, q, h, b, warm, use_warm, max_steps, eps, tol, round32, Qs, Rs,
                 acts, kk, z, lam, status, steps, pres, dres, active, np.int64(0), q.shape[0])


@_pjit
def solve_parallel(fac, cn, m, pe, pk, q, h, b, warm, use_warm, max_steps, eps, tol, round32, Qs,
                   Rs, acts, kk, z, lam, status, steps, pres, dres, active, threads, k):
    """`solve` over `threads` numba threads, each claiming the batch's next of k pieces (`_threads`)."""
    counter = np.zeros(1, np.int64)
    for _ in prange(threads):
        c = claim(counter)
        while c < k:
            lo, hi = piece(c, q.shape[0], k)
            _solve_range(fac, cn, m, pe, pk, q, h, b, warm, use_warm, max_steps, eps, tol, round32,
                         Qs, Rs, acts, kk, z, lam, status, steps, pres, dres, active, lo, hi)
            c = claim(counter)
