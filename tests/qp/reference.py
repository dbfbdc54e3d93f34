"""Independent references: tight Clarabel to find the active set, then an exact KKT solve on it."""

from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp
import torch


def clarabel_solve(H, q, G=None, h=None, E=None, b=None, tol=1e-10):
    """One QP with Clarabel (numpy inputs); returns (x, lam, nu, status string)."""
    n = q.shape[0]
    G = np.zeros((0, n)) if G is None else G
    h = np.zeros(0) if h is None else h
    E = np.zeros((0, n)) if E is None else E
    b = np.zeros(0) if b is None else b
    A = sp.csc_matrix(np.vstack([E, G]))
    rhs = np.concatenate([b, h])
    cones = []
    if E.shape[0]:
        cones.append(clarabel.ZeroConeT(E.shape[0]))
    if G.shape[0]:
        cones.append(clarabel.NonnegativeConeT(G.shape[0]))
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = tol
    st.tol_ktratio = 1e-8
    sol = clarabel.DefaultSolver(sp.triu(sp.csc_matrix(H)).tocsc(), q, A, rhs, cones, st).solve()
    y = np.asarray(sol.z)
    p = E.shape[0]
    return np.asarray(sol.x), y[p:], y[:p], str(sol.status), np.asarray(sol.s)[p:]


def exact_reference(H, q, G=None, h=None, E=None, b=None):
    """The exact solution: Clarabel (tol 1e-10) picks the active set, a dense KKT solve finishes."""
    x, lam, nu, status, s = clarabel_solve(H, q, G, h, E, b)
    n = q.shape[0]
    act = np.zeros(0, dtype=bool) if G is None else lam > s
    if G is not None and act.any():
        act = _independent(G, E, lam, act)
    rows = [] if G is None else [G[act]]
    rhs = [] if G is None else [h[act]]
    if E is not None:
        rows.append(E)
        rhs.append(b)
    C = np.vstack(rows) if rows else np.zeros((0, n))
    k = C.shape[0]
    K = np.block([[H, C.T], [C, np.zeros((k, k))]])
    sol = np.linalg.solve(K, np.concatenate([-q] + rhs))
    return sol[:n], act, status


def _independent(G, E, lam, act):
    """The active rows, reduced to a linearly independent set when a degenerate vertex has more
    active rows than it has freedom (then the KKT matrix is singular): rows are kept in the order
    of decreasing λ while they raise the rank of [E; rows kept]. A non-degenerate set is
    returned unchanged."""
    C = np.vstack(([E] if E is not None else []) + [G[act]])
    if np.linalg.matrix_rank(C) == C.shape[0]:
        return act
    keep = np.zeros_like(act)
    base = [E] if E is not None else []
    rank = 0 if E is None else np.linalg.matrix_rank(E)
    for j in np.argsort(-lam):
        if not act[j]:
            continue
        r = np.linalg.matrix_rank(np.vstack(base + [G[keep | (np.arange(act.size) == j)]]))
        if r > rank:
            keep[j], rank = True, r
    return keep


def batch_reference(H, q, G=None, h=None, E=None, b=None):
    """exact_reference for every member of a torch batch (shared matrices broadcast)."""
    M = q.shape[0]
    pick = lambda x, i, nd: None if x is None else (x[i] if x.dim() == nd else x).numpy()
    out, acts = [], []
    for i in range(M):
        z, act, _ = exact_reference(pick(H, i, 3), q[i].numpy(), pick(G, i, 3), pick(h, i, 2),
                                    pick(E, i, 3), pick(b, i, 2))
        out.append(z)
        acts.append(act)
    return torch.as_tensor(np.stack(out)), acts


def kkt_residual(H, q, G, h, E, b, z, lam, nu):
    """max of stationarity, primal infeasibility, dual infeasibility and complementarity (absolute)."""
    mv = lambda A, x: torch.einsum("...ij,...j->...i", A, x) if A.dim() == 3 else x @ A.T
    rmv = lambda A, y: torch.einsum("...ij,...i->...j", A, y) if A.dim() == 3 else y @ A
    r = mv(H, z) + q
    out = []
    if G is not None:
        r = r + rmv(G, lam)
        slack = h - mv(G, z)
        out += [(-slack).clamp(min=0).amax(-1), (-lam).clamp(min=0).amax(-1), (lam * slack).abs().amax(-1)]
    if E is not None:
        r = r + rmv(E, nu)
        out.append((mv(E, z) - b).abs().amax(-1))
    out.append(r.abs().amax(-1))
    return torch.stack(out, -1).amax(-1)
