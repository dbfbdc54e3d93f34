"""The implicit backward of the compiled dual active-set method (numba; see `_dual_kernel`).

For the KKT system [H N_Aᵀ; N_A 0][u; v] = [g; 0] on a member's final set, with the QR factors
N_A L⁻ᵀ = Q₁R the forward kept: ũ = Q₂Q₂ᵀ L⁻¹g, v = R⁻¹Q₁ᵀ L⁻¹g, u = L⁻ᵀũ. Weakly active rows the
forward did not hold are added to the factors first when they are independent of the set.
"""

from __future__ import annotations

import numpy as np

from e2eqp_cli.qp._dual_kernel import _add_col, _njit, _pjit, _qt, _rsolve, prange


@_njit
def _adjoint_range(Ct, cn, m, Linv, Qs, Rs, acts, sgns, kk, extra, g, u, v, eps, lo, hi):
    n = Ct.shape[1]
    mp = v.shape[1]
    gt = np.empty(n, dtype=g.dtype)
    d = np.empty(n, dtype=g.dtype)
    Q = np.empty((n, n), dtype=g.dtype)
    R = np.empty((n, n), dtype=g.dtype)
    act = np.empty(n, dtype=np.int64)
    sgn = np.empty(n, dtype=g.dtype)
    lam = np.empty(n, dtype=g.dtype)
    dep = 1e3 * eps
    for mi in range(lo, hi):
        k = kk[mi]
        Q[:, :] = Qs[mi]
        R[:, :] = Rs[mi]
        act[:k] = acts[mi, :k]
        sgn[:k] = sgns[mi, :k]
        # the weakly active rows the forward did not hold: added when independent
        for i in range(m):
            if not extra[mi, i] or k == n:
                continue
            held = False
            for a in range(k):
                if act[a] == i:
                    held = True
            if held:
                continue
            _qt(Q, Ct[i], 1.0, d)
            s2 = 0.0
            for j in range(k, n):
                s2 += d[j] * d[j]
            if s2 <= dep * cn[i] * cn[i]:
                continue
            _add_col(Q, R, k, d)
            act[k], sgn[k], lam[k] = i, 1.0, 0.0
            k += 1
        for i in range(n):  # g̃ = L⁻¹g
            s = 0.0
            for j in range(i + 1):
                s += Linv[i, j] * g[mi, j]
            gt[i] = s
        _qt(Q, gt, 1.0, d)
        for i in range(n):  # ũ = Q₂Q₂ᵀg̃
            gt[i] = 0.0
        for j in range(k, n):
            dj = d[j]
            for i in range(n):
                gt[i] += Q[j, i] * dj
        for i in range(n):  # u = L⁻ᵀũ
            s = 0.0
            for j in range(i, n):
                s += Linv[j, i] * gt[j]
            u[mi, i] = s
        _rsolve(R, k, d)
        for i in range(mp):
            v[mi, i] = 0.0
        for a in range(k):
            v[mi, act[a]] = sgn[a] * d[a]


@_njit
def adjoint(Ct, cn, m, Linv, Qs, Rs, acts, sgns, kk, extra, g, u, v, eps):
    """[u; v] = K_A⁻¹[g; 0] for every member on its final set plus the rows `extra` (M, m)."""
    _adjoint_range(Ct, cn, m, Linv, Qs, Rs, acts, sgns, kk, extra, g, u, v, eps, 0, g.shape[0])


@_pjit
def adjoint_parallel(Ct, cn, m, Linv, Qs, Rs, acts, sgns, kk, extra, g, u, v, eps, chunks):
    M = g.shape[0]
    for c in prange(chunks):
        _adjoint_range(Ct, cn, m, Linv, Qs, Rs, acts, sgns, kk, extra, g, u, v, eps,
                       (M * c) // chunks, (M * (c + 1)) // chunks)
