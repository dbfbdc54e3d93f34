"""The QP families of the side-by-side benchmark (bench/qp.py --peers) and their exact references.

Every family is float64 with a shared H (the rollout case) and returns (H, q, G, h, E, b) with
q, h, b per member (h shared only for the projection, whose bounds do not move):

- projection: min ½‖z‖² − vᵀz, z ≥ 0 (n = 64), bound-only;
- di_mpc: condensed double-integrator MPC, N = 20, |u| ≤ 1 (20 variables, 40 bound rows);
- sparse_mpc: the 6-state 2-input MPC, N = 30, sparse form (states as variables, dynamics as
  equalities), |u| ≤ 1 (240 variables, 180 equalities, 120 bound rows);
- chain_hard: a 3-mass spring chain (6 states, 2 inputs), condensed, N = 20, |u| ≤ 1 and
  |position| ≤ 1.2 on every predicted step (40 variables, 200 general rows, G dense);
- chain_soft: the same with the position bounds softened as in `policies/mpc.py` (one slack per
  bounded position shared over the horizon, cost ρ(1ᵀs + sᵀs), s ≥ 0): 43 variables, 203 rows;
- random: a random dense QP, n = 40, 80 inequalities, 8 equalities, feasible by construction.

The sizes above are the defaults (`DEFAULT_SIZES`); `make(..., n=, m=, p=, proj_n=, di_N=,
sparse_N=, chain_N=)` and a seed give other problems of the same families.

The exact reference of a member is `tests/qp/reference.exact_reference` (tight Clarabel picks
the active set, a dense KKT solve on it finishes); its gradient of L = wᵀz is the implicit one on
that active set: [u; v] = K_A⁻¹ [w; 0], ∂L/∂q = −u, ∂L/∂h_A = v_A, ∂L/∂b = v_E.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "qp"))
from reference import clarabel_solve, exact_reference  # noqa: E402

f64 = torch.float64
FAMILIES = ("projection", "di_mpc", "sparse_mpc", "chain_hard", "chain_soft", "random")
BOUND_ONLY = ("projection", "di_mpc", "sparse_mpc")


def _prediction(A, B, N):
    nx, nu = B.shape
    Phi = torch.cat([torch.linalg.matrix_power(A, k + 1) for k in range(N)], 0)
    Gam = torch.zeros(N * nx, N * nu, dtype=f64)
    for i in range(N):
        for j in range(i + 1):
            Gam[i * nx:(i + 1) * nx, j * nu:(j + 1) * nu] = torch.linalg.matrix_power(A, i - j) @ B
    return Phi, Gam


def _condensed_cost(A, B, N, Q, R):
    Phi, Gam = _prediction(A, B, N)
    Qb, Rb = torch.block_diag(*[Q] * N), torch.block_diag(*[R] * N)
    H = 2 * (Gam.T @ Qb @ Gam + Rb)
    return 0.5 * (H + H.T), 2 * (Gam.T @ Qb @ Phi), Phi, Gam


def double_integrator(dt=0.1):
    return (torch.tensor([[1.0, dt], [0.0, 1.0]], dtype=f64),
            torch.tensor([[0.5 * dt * dt], [dt]], dtype=f64))


def six_state(dt=0.1):
    g = torch.Generator().manual_seed(6)
    K = torch.randn(3, 3, generator=g, dtype=f64)
    K = -(K @ K.T + torch.eye(3, dtype=f64))
    Ac = torch.zeros(6, 6, dtype=f64)
    Ac[:3, 3:] = torch.eye(3, dtype=f64)
    Ac[3:, :3] = K
    Ac[3:, 3:] = -0.1 * torch.eye(3, dtype=f64)
    A = torch.linalg.matrix_exp(Ac * dt)
    B = torch.zeros(6, 2, dtype=f64)
    B[3, 0] = B[5, 1] = dt
    B[4, :] = 0.5 * dt
    return A, B


def spring_chain(dt=0.1, k=1.0, c=0.1):
    """Three unit masses in a row, springs wall–1–2–3–wall (stiffness k), damping c; forces on
    masses 1 and 3. x = (p1, p2, p3, v1, v2, v3); zero-order hold."""
    K = k * torch.tensor([[-2.0, 1.0, 0.0], [1.0, -2.0, 1.0], [0.0, 1.0, -2.0]], dtype=f64)
    Ac = torch.zeros(8, 8, dtype=f64)  # the state block and the input block, for the ZOH
    Ac[:3, 3:6] = torch.eye(3, dtype=f64)
    Ac[3:6, :3] = K
    Ac[3:6, 3:6] = -c * torch.eye(3, dtype=f64)
    Ac[3, 6] = Ac[5, 7] = 1.0
    Ed = torch.linalg.matrix_exp(Ac * dt)
    return Ed[:6, :6].contiguous(), Ed[:6, 6:].contiguous()


def _feasible(H, q, G, h, E=None, b=None):
    _, _, _, status, _ = clarabel_solve(H, q, G, h, E, b, tol=1e-8)
    return status == "Solved"


def _chain(M, seed, soft, N=20, pmax=1.2, rho=100.0):
    A, B = spring_chain()
    Hu, F, Phi, Gam = _condensed_cost(A, B, N, torch.eye(6, dtype=f64), 0.1 * torch.eye(2, dtype=f64))
    nU = Gam.shape[1]
    S = torch.zeros(3 * N, 6 * N, dtype=f64)  # the positions of every predicted state
    for k in range(N):
        S[3 * k:3 * k + 3, 6 * k:6 * k + 3] = torch.eye(3, dtype=f64)
    P = S @ Gam  # (3N, nU)
    I = torch.eye(nU, dtype=f64)
    g = torch.Generator().manual_seed(seed)
    xs, hs = [], []
    Gu = torch.cat([I, -I])
    while len(xs) < M:
        x0 = torch.cat([torch.rand(64, 3, generator=g, dtype=f64) * 2.0 - 1.0,
                        torch.randn(64, 3, generator=g, dtype=f64) * 1.2], 1)
        px = x0 @ (S @ Phi).T  # (·, 3N): positions without input
        hpos = torch.cat([pmax - px, pmax + px], 1)
        for i in range(64):
            h_i = torch.cat([torch.ones(2 * nU, dtype=f64), hpos[i]])
            if soft or _feasible(Hu.numpy(), (x0[i] @ F.T).numpy(), torch.cat([Gu, P, -P]).numpy(), h_i.numpy()):
                xs.append(x0[i])
                hs.append(h_i)
            if len(xs) == M:
                break
    x0, h = torch.stack(xs), torch.stack(hs)
    q = x0 @ F.T
    G = torch.cat([Gu, P, -P])
    if not soft:
        return Hu, q, G, h, None, None
    # z = (U, s): |position| ≤ pmax + s per mass (one slack per bounded position), s ≥ 0
    n = nU + 3
    H = torch.zeros(n, n, dtype=f64)
    H[:nU, :nU] = Hu
    H[nU:, nU:] = 2 * rho * torch.eye(3, dtype=f64)
    slack = torch.eye(3, dtype=f64).repeat(N, 1)  # row of position (k, j) → slack j
    Gs = torch.zeros(2 * nU + 6 * N + 3, n, dtype=f64)
    Gs[:2 * nU, :nU] = Gu
    Gs[2 * nU:2 * nU + 3 * N, :nU], Gs[2 * nU:2 * nU + 3 * N, nU:] = P, -slack
    Gs[2 * nU + 3 * N:2 * nU + 6 * N, :nU], Gs[2 * nU + 3 * N:2 * nU + 6 * N, nU:] = -P, -slack
    Gs[2 * nU + 6 * N:, nU:] = -torch.eye(3, dtype=f64)
    hs_ = torch.cat([h, torch.zeros(M, 3, dtype=f64)], 1)
    qs = torch.cat([q, torch.full((M, 3), rho, dtype=f64)], 1)
    return H, qs, Gs, hs_, None, None


def _sparse_mpc(M, g, N=30):
    A, B = six_state()
    nx, nu = B.shape
    nX, nU = N * nx, N * nu
    Q, R = torch.eye(nx, dtype=f64), 0.1 * torch.eye(nu, dtype=f64)
    H = 2 * torch.block_diag(torch.block_diag(*[Q] * N), torch.block_diag(*[R] * N))
    E = torch.zeros(nX, nX + nU, dtype=f64)
    for k in range(N):
        E[k * nx:(k + 1) * nx, k * nx:(k + 1) * nx] = torch.eye(nx, dtype=f64)
        E[k * nx:(k + 1) * nx, nX + k * nu:nX + (k + 1) * nu] = -B
        if k:
            E[k * nx:(k + 1) * nx, (k - 1) * nx:k * nx] = -A
    x0 = torch.randn(M, nx, generator=g, dtype=f64) * 2.0
    b = torch.zeros(M, nX, dtype=f64)
    b[:, :nx] = x0 @ A.T
    G = torch.zeros(2 * nU, nX + nU, dtype=f64)
    G[:nU, nX:] = torch.eye(nU, dtype=f64)
    G[nU:, nX:] = -torch.eye(nU, dtype=f64)
    q = torch.zeros(M, nX + nU, dtype=f64)
    return H, q, G, torch.ones(M, 2 * nU, dtype=f64), E, b


def _random(M, g, n=40, m=80, p=8):
    X = torch.randn(n, n, generator=g, dtype=f64)
    H = X @ X.T / n + 0.1 * torch.eye(n, dtype=f64)
    G = torch.randn(m, n, generator=g, dtype=f64)
    E = torch.randn(p, n, generator=g, dtype=f64)
    z0 = torch.randn(M, n, generator=g, dtype=f64)
    slack = torch.rand(M, m, generator=g, dtype=f64) * (torch.rand(M, m, generator=g) > 0.3)
    h = z0 @ G.T + slack
    b = z0 @ E.T
    q = 3 * torch.randn(M, n, generator=g, dtype=f64)
    return (H, q, G, h, E, b) if p else (H, q, G, h, None, None)


#: the default sizes (the families of Rounds 6–7; old numbers stay comparable): n, m, p of the
#: random QP, n of the projection, the horizon N of each MPC family
DEFAULT_SIZES = {"n": 40, "m": 80, "p": 8, "proj_n": 64, "di_N": 20, "sparse_N": 30, "chain_N": 20}


def make(name: str, M: int, seed: int = 0, **sizes):
    """(H, q, G, h, E, b) of family `name` with M members. `sizes` overrides DEFAULT_SIZES
    (n, m, p for random; proj_n; di_N, sparse_N, chain_N: the MPC horizons), so the families can
    be re-measured on problems not seen before."""
    unknown = set(sizes) - set(DEFAULT_SIZES)
    if unknown:
        raise ValueError(f"unknown size(s) {sorted(unknown)}; known: {', '.join(DEFAULT_SIZES)}")
    sz = DEFAULT_SIZES | {k: v for k, v in sizes.items() if v is not None}
    g = torch.Generator().manual_seed(seed)
    if name == "projection":
        nn = sz["proj_n"]
        I = torch.eye(nn, dtype=f64)
        return I, -torch.randn(M, nn, generator=g, dtype=f64), -I, torch.zeros(M, nn, dtype=f64), None, None
    if name == "di_mpc":
        A, B = double_integrator()
        N = sz["di_N"]
        H, F, _, _ = _condensed_cost(A, B, N, torch.eye(2, dtype=f64), 0.1 * torch.eye(1, dtype=f64))
        x0 = torch.randn(M, 2, generator=g, dtype=f64) * torch.tensor([4.0, 2.0], dtype=f64)
        I = torch.eye(N, dtype=f64)
        return H, x0 @ F.T, torch.cat([I, -I]), torch.ones(M, 2 * N, dtype=f64), None, None
    if name == "sparse_mpc":
        return _sparse_mpc(M, g, N=sz["sparse_N"])
    if name == "chain_hard":
        return _chain(M, seed, soft=False, N=sz["chain_N"])
    if name == "chain_soft":
        return _chain(M, seed, soft=True, N=sz["chain_N"])
    if name == "random":
        return _random(M, g, n=sz["n"], m=sz["m"], p=sz["p"])
    raise ValueError(f"unknown family {name!r}; known: {', '.join(FAMILIES)}")


def smooth(H, q, G, h, E=None, b=None, tau: float = 1e-7) -> bool:
    """Whether the solution map is differentiable at this member: strict complementarity (every
    row has λ > τ or slack > τ, relative to the data's scale) and linearly independent active
    rows with E (LICQ). Judged from tight Clarabel, independently of the solvers measured."""
    _, lam, _, _, s = clarabel_solve(H, q, G, h, E, b)
    scale = 1.0 + max(float(np.abs(lam).max(initial=0.0)), float(np.abs(h).max(initial=0.0)))
    if bool(((lam <= tau * scale) & (s <= tau * scale)).any()):
        return False
    C = np.vstack(([E] if E is not None else []) + [G[lam > s]])
    return C.shape[0] == 0 or np.linalg.matrix_rank(C) == C.shape[0]


def reference(data, k: int, w: torch.Tensor, *, smooth_out: list | None = None):
    """Exact z (k, n) and the exact gradients of L = Σ wᵢᵀzᵢ with respect to q, h, b of the
    first k members (active set from tight Clarabel, KKT solve on it); also the mean fraction of
    inequality rows active. With `smooth_out` (a list), one bool per member is appended to it:
    whether z*(q, h, b) is differentiable there (`smooth`); at a degenerate member no gradient
    exists and the one returned is one of several one-sided ones."""
    H, q, G, h, E, b = (None if x is None else x.numpy() for x in data)
    zs, gq, gh, gb, frac = [], [], [], [], []
    n = q.shape[1]
    for i in range(k):
        z, act, _ = exact_reference(H, q[i], G, h[i], None if E is None else E, None if b is None else b[i])
        if smooth_out is not None:
            smooth_out.append(smooth(H, q[i], G, h[i], E, None if b is None else b[i]))
        C = np.vstack([G[act]] + ([E] if E is not None else []))
        kk = C.shape[0]
        K = np.block([[H, C.T], [C, np.zeros((kk, kk))]])
        sol = np.linalg.solve(K, np.concatenate([w[i].numpy(), np.zeros(kk)]))
        u, v = sol[:n], sol[n:]
        ghi = np.zeros(G.shape[0])
        na = int(act.sum())
        ghi[act] = v[:na]
        zs.append(z)
        gq.append(-u)
        gh.append(ghi)
        gb.append(v[na:])
        frac.append(act.mean())
    t = lambda x: torch.as_tensor(np.stack(x))
    return t(zs), t(gq), t(gh), (t(gb) if E is not None else None), float(np.mean(frac))
