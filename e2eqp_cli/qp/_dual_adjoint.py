"""The implicit backward of the compiled dual active-set method (numba; see `_dual_kernel`).

For the KKT system [H N_Aᵀ; N_A 0][u; v] = [g; 0] on a member's final set, in the reduced
coordinates of the forward (z = P b + T w, the active inequality rows c_a = Tᵀg_a factored as
C_Aᵀ = Q₁ᵀR with Q₁ of orthonormal rows): g_w = Tᵀg, v_A = R⁻¹Q₁g_w, u = T(g_w − Q₁ᵀQ₁g_w), and
for eliminated equalities v_E = Pᵀ(g − G_Aᵀv_A) (kept equalities are rows of the set). Weakly
active rows the forward did not hold are added to the factors first (Gram–Schmidt with one
reorthogonalization) when they are independent of the set.
"""

from __future__ import annotations

import math

import numpy as np

from e2eqp_cli.qp import _kernel
from e2eqp_cli.qp._dual_kernel import _rsolve
from e2eqp_cli.qp._threads import claim, piece, prange
from e2eqp_cli.qp._threads import njit as _njit
from e2eqp_cli.qp._threads import pjit as _pjit


@_kernel.member  # inlined into the member loop (`_kernel.member`)
def _extend(Q, R, k, c, cn_i, dep, d, e):
    """Append row c to the orthonormal rows Q[:k] (R gets the column); False when c is dependent."""
    r = Q.shape[1]
    for i in range(r):
        e[i] = c[i]
    for a in range(k):
        d[a] = 0.0
    for _ in range(2):
        for a in range(k):
            v = 0.0
            for i in range(r):
                v += Q[a, i] * e[i]
            d[a] += v
            for i in range(r):
                e[i] -= v * Q[a, i]
    ne = 0.0
    for i in range(r):
        ne += e[i] * e[i]
    if ne <= dep * cn_i * cn_i:
        return False
    ne = math.sqrt(ne)
    for i in range(r):
        Q[k, i] = e[i] / ne
    for a in range(k):
        R[a, k] = d[a]
    R[k, k] = ne
    return True


@_njit
def _adjoint_range(fac, cn, m, pe, Qs, Rs, acts, kk, extra, g, u, v, eps, lo, hi):
    n, r = fac[3].shape
    gw = np.empty(r)
    d = np.empty(max(r, 1))
    e = np.empty(r)
    t = np.empty(n)
    Q = np.empty((max(r, 1), r))
    R = np.empty((max(r, 1), max(r, 1)))
    act = np.empty(max(r, 1), dtype=np.int64)
    _members(fac, cn, m, pe, Qs, Rs, acts, kk, extra, g, u, v, eps, lo, hi, gw, d, e, t, Q, R, act)


@_kernel._njit  # the member loop without reference counting: the scratch comes from `_adjoint_range`
def _members(fac, cn, m, pe, Qs, Rs, acts, kk, extra, g, u, v, eps, lo, hi, gw, d, e, t, Q, R, act):
    G, T, P, Ct = fac[1], fac[3], fac[4], fac[7]
    n, r = T.shape
    mp = v.shape[1]
    dep = 1e3 * eps
    for mi in range(np.uint64(lo), np.uint64(hi)):  # unsigned: no negative-index wraparound (`_threads`)
        k = kk[mi]
        for a in range(k):
            act[a] = acts[mi, a]
            for i in range(r):
                Q[a, i] = Qs[mi, a, i]
            for i in range(a + 1):
                R[i, a] = Rs[mi, i, a]
        # the weakly active rows the forward did not hold: added when independent
        for i in range(m):
            if not extra[mi, i] or k == r:
                continue
            held = False
            for a in range(k):
                if act[a] == i:
                    held = True
            if not held and _extend(Q, R, k, Ct[i], cn[i], dep, d, e):
                act[k] = i
                k += 1
        gm = g[mi]
        for j in range(r):  # g_w = Tᵀg
            gw[j] = 0.0
        for i in range(n):
            gi = gm[i]
            for j in range(r):
                gw[j] += T[i, j] * gi
        for a in range(k):  # d = Q₁g_w, g_w ← g_w − Q₁ᵀd
            s = 0.0
            for i in range(r):
                s += Q[a, i] * gw[i]
            d[a] = s
        for a in range(k):
            da = d[a]
            for i in range(r):
                gw[i] -= Q[a, i] * da
        for i in range(n):  # u = T g_w
            s = 0.0
            for j in range(r):
                s += T[i, j] * gw[j]
            u[mi, i] = s
        _rsolve(R, k, d)
        for i in range(mp):
            v[mi, i] = 0.0
        for a in range(k):
            v[mi, act[a]] = d[a]
        if pe:  # v_E = Pᵀ(g − G_Aᵀv_A)
            for i in range(n):
                t[i] = gm[i]
            for a in range(k):
                da, ia = d[a], act[a]
                for i in range(n):
                    t[i] -= G[ia, i] * da
            for j in range(pe):
                s = 0.0
                for i in range(n):
                    s += P[i, j] * t[i]
                v[mi, m + j] = s


@_njit
def adjoint(fac, cn, m, pe, Qs, Rs, acts, kk, extra, g, u, v, eps):
    """[u; v] = K_A⁻¹[g; 0] for every member on its final set plus the rows `extra` (M, m)."""
    _adjoint_range(fac, cn, m, pe, Qs, Rs, acts, kk, extra, g, u, v, eps, np.int64(0), g.shape[0])


@_pjit
def adjoint_parallel(fac, cn, m, pe, Qs, Rs, acts, kk, extra, g, u, v, eps, threads, k):
    """`adjoint` over `threads` numba threads, each claiming the batch's next of k pieces (`_threads`)."""
    counter = np.zeros(1, np.int64)
    for _ in prange(threads):
        c = claim(counter)
        while c < k:
            lo, hi = piece(c, g.shape[0], k)
            _adjoint_range(fac, cn, m, pe, Qs, Rs, acts, kk, extra, g, u, v, eps, lo, hi)
            c = claim(counter)
