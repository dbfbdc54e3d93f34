"""float32 through the general torch path (kernels off, as on CUDA or for a batched H).

The path runs its iterations in float64 on the upcast data and rounds the answer, so a float32
batch must come back solved with z and gradients at float32 accuracy. The references are exact
active-set solutions in float64 of the *float32-rounded* data (what the solver was given), so the
bounds below measure the solver, not the rounding of the data.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from reference import clarabel_solve, exact_reference

from e2eqp_cli.qp import SOLVED, SolverOptions, solve_qp

f64, f32 = torch.float64, torch.float32
TORCH = SolverOptions(kernel=False)
# float32 accuracy: rounding the answer of an exact solve costs eps32 ≈ 6e-8 relative; measured
# 3e-8…4e-6 on z and 4e-8…4e-7 on gradients (random sizes, bench families); 1e-5 leaves room
# for cond(K) without admitting a wrong active set (relative errors ~1e-1 and more)
RTOL = 1e-5


def _random_dense(M, n, m, p, seed, batched_h=False):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(M if batched_h else 1, n, n, generator=g, dtype=f64)
    H = X @ X.transpose(1, 2) / n + 0.1 * torch.eye(n, dtype=f64)
    H = H if batched_h else H[0]
    G, E = torch.randn(m, n, generator=g, dtype=f64), torch.randn(p, n, generator=g, dtype=f64)
    z0 = torch.randn(M, n, generator=g, dtype=f64)
    h = z0 @ G.T + torch.rand(M, m, generator=g, dtype=f64) + 0.05
    return H, 3 * torch.randn(M, n, generator=g, dtype=f64), G, h, E, z0 @ E.T


def _chain_mpc(M, N=12, pmax=1.0, seed=0, k=2, soft=False, rho=100.0):
    """Condensed MPC of k masses on springs in a row (2k states, inputs on the end masses),
    |u| ≤ 1 and |position| ≤ pmax on every predicted step; x0 kept where the QP is feasible
    (Clarabel). soft: |position_j| ≤ pmax + s_j with one slack per mass, s ≥ 0, cost
    ρ(1ᵀs + sᵀs) (as `policies/mpc.py` softens state bounds)."""
    dt, nx = 0.1, 2 * k
    K = -2 * torch.eye(k, dtype=f64) + torch.diag(torch.ones(k - 1, dtype=f64), 1) + torch.diag(torch.ones(k - 1, dtype=f64), -1)
    Ac = torch.zeros(nx + 2, nx + 2, dtype=f64)
    Ac[:k, k:nx] = torch.eye(k, dtype=f64)
    Ac[k:nx, :k] = K
    Ac[k:nx, k:nx] = -0.1 * torch.eye(k, dtype=f64)
    Ac[k, nx] = Ac[nx - 1, nx + 1] = 1.0
    Ed = torch.linalg.matrix_exp(Ac * dt)
    A, B = Ed[:nx, :nx], Ed[:nx, nx:]
    Phi = torch.cat([torch.linalg.matrix_power(A, j + 1) for j in range(N)])
    Gam = torch.zeros(nx * N, 2 * N, dtype=f64)
    for i in range(N):
        for j in range(i + 1):
            Gam[nx * i:nx * i + nx, 2 * j:2 * j + 2] = torch.linalg.matrix_power(A, i - j) @ B
    H = 2 * (Gam.T @ Gam + 0.1 * torch.eye(2 * N, dtype=f64))
    H = 0.5 * (H + H.T)
    S = torch.zeros(k * N, nx * N, dtype=f64)
    for j in range(N):
        S[k * j:k * j + k, nx * j:nx * j + k] = torch.eye(k, dtype=f64)
    P = S @ Gam
    I = torch.eye(2 * N, dtype=f64)
    G = torch.cat([I, -I, P, -P])
    g = torch.Generator().manual_seed(seed)
    qs, hs = [], []
    while len(qs) < M:
        x0 = torch.cat([torch.rand(k, generator=g, dtype=f64) * 2 * pmax - pmax, torch.randn(k, generator=g, dtype=f64)])
        px = S @ Phi @ x0
        h = torch.cat([torch.ones(4 * N, dtype=f64), pmax - px, pmax + px])
        q = 2 * Gam.T @ Phi @ x0
        if soft or clarabel_solve(H.numpy(), q.numpy(), G.numpy(), h.numpy(), tol=1e-8)[3] == "Solved":
            qs.append(q)
            hs.append(h)
    q, h = torch.stack(qs), torch.stack(hs)
    if not soft:
        return H, q, G, h, None, None
    nU = 2 * N
    slack = torch.eye(k, dtype=f64).repeat(N, 1)  # position row (step, mass j) → slack j
    Z = torch.zeros
    Gs = torch.cat([torch.cat([G[:2 * nU], Z(2 * nU, k, dtype=f64)], 1),
                    torch.cat([P, -slack], 1), torch.cat([-P, -slack], 1),
                    torch.cat([Z(k, nU, dtype=f64), -torch.eye(k, dtype=f64)], 1)])
    Hs = torch.block_diag(H, 2 * rho * torch.eye(k, dtype=f64))
    return (Hs, torch.cat([q, torch.full((M, k), rho, dtype=f64)], 1), Gs,
            torch.cat([h, Z(M, k, dtype=f64)], 1), None, None)


def _exact(data, w):
    """Exact z and gradients of L = Σ wᵢᵀzᵢ (q, h, b) on each member's active set, and the
    fraction of active rows."""
    H, q, G, h, E, b = (None if x is None else x.numpy() for x in data)
    M, n = q.shape
    zs, gq, gh, gb, frac = [], [], [], [], []
    for i in range(M):
        Hi = H[i] if H.ndim == 3 else H
        z, act, _ = exact_reference(Hi, q[i], G, h[i], E, None if b is None else b[i])
        C = np.vstack([G[act]] + ([E] if E is not None else []))
        k = C.shape[0]
        sol = np.linalg.solve(np.block([[Hi, C.T], [C, np.zeros((k, k))]]),
                              np.concatenate([w[i].numpy(), np.zeros(k)]))
        ghi = np.zeros(G.shape[0])
        ghi[act] = sol[n:n + int(act.sum())]
        zs.append(z), gq.append(-sol[:n]), gh.append(ghi), gb.append(sol[n + int(act.sum()):]), frac.append(act.mean())
    t = lambda x: torch.as_tensor(np.stack(x))
    return t(zs), t(gq), t(gh), t(gb), float(np.mean(frac))


def _rel(a, ref):
    return float((a.double() - ref).abs().max() / (1 + ref.abs().max()))


@pytest.mark.parametrize("family", ["random_shared_h", "random_batched_h", "hard_state_bounds", "soft_state_bounds"])
def test_float32_general_torch_path_is_float32_accurate(family):
    # before the float64 iterations: 6/8 (random) and 3/8 (soft) members unsolved, NaN in z
    if family.endswith("state_bounds"):
        data64 = _chain_mpc(8, N=14, pmax=0.8, k=3, soft=family.startswith("soft"))
    else:
        data64 = _random_dense(8, 24, 50, 5, seed=3, batched_h=family == "random_batched_h")
    data = [None if x is None else x.to(f32) for x in data64]
    rounded = [None if x is None else x.to(f64) for x in data]  # what the solver is given
    w = torch.randn(8, data[1].shape[1], generator=torch.Generator().manual_seed(1), dtype=f64)
    zr, gq, gh, gb, frac = _exact(rounded, w)
    assert 0.02 < frac < 0.8  # active and inactive rows: both derivative branches
    leaf = [None if x is None else x.clone().requires_grad_(i in (1, 3, 5)) for i, x in enumerate(data)]
    z, info = solve_qp(*leaf, options=TORCH, return_info=True)
    assert info.path == "general-torch" and z.dtype == f32
    assert (info.status == SOLVED).all(), info.status.tolist()
    assert torch.isfinite(z).all()
    (z * w.to(f32)).sum().backward()
    assert leaf[1].grad.dtype == f32 and leaf[3].grad.dtype == f32
    assert _rel(z.detach(), zr) <= RTOL
    assert _rel(leaf[1].grad, gq) <= RTOL
    assert _rel(leaf[3].grad, gh) <= RTOL
    if leaf[5] is not None:
        assert _rel(leaf[5].grad, gb) <= RTOL


def test_float32_failed_member_is_flagged_with_finite_z_and_zero_gradient():
    H, q, G, h, E, b = (x.to(f32) for x in _random_dense(4, 12, 20, 2, seed=5))
    # two rows h₀ − 2 ≤ g₀ᵀz ≤ h₀ (feasible: z0 has slack ≤ 1.05 on row 0), made contradictory
    # for member 1: g₀ᵀz ≤ −1e3 and g₀ᵀz ≥ 0
    G = torch.cat([G[:1], -G[:1], G])
    h = torch.cat([h[:, :1], 2 - h[:, :1], h], 1)
    h[1, 0], h[1, 1] = -1e3, 0.0
    qq = q.clone().requires_grad_()
    z, info = solve_qp(H, qq, G, h, E, b, options=TORCH, return_info=True)
    st = info.status.tolist()
    assert st[1] != SOLVED and all(s == SOLVED for i, s in enumerate(st) if i != 1), st
    assert torch.isfinite(z).all() and torch.isfinite(info.lam).all() and torch.isfinite(info.nu).all()
    z.sum().backward()
    assert torch.isfinite(qq.grad).all() and bool((qq.grad[1] == 0).all())
    ref = torch.as_tensor(exact_reference(H.double().numpy(), q[0].double().numpy(), G.double().numpy(),
                                          h[0].double().numpy(), E.double().numpy(), b[0].double().numpy())[0])
    assert _rel(z[0].detach(), ref) <= RTOL
