"""Elimination of shared equalities: the sparse MPC form becomes the condensed one, exactly."""

import pytest
import torch
from problems import random_qp
from reference import batch_reference, kkt_residual

import e2eqp_cli.qp._eliminate as _eliminate
from e2eqp_cli.qp import PRIMAL_INFEASIBLE, SOLVED, SolverOptions, solve_qp

f64 = torch.float64


def _di():
    dt = 0.1
    A = torch.tensor([[1.0, dt], [0.0, 1.0]], dtype=f64)
    B = torch.tensor([[0.5 * dt * dt], [dt]], dtype=f64)
    return A, B


def _sparse_and_condensed(M, N=15, seed=0, umax=1.0, r=0.1):
    """Double-integrator MPC written twice: w = (x_1..x_N, u_0..u_{N-1}) with the dynamics as
    equalities, and condensed in u (states substituted by hand). Same cost, same bounds."""
    A, B = _di()
    nx, nu = 2, 1
    nX, nU = N * nx, N * nu
    g = torch.Generator().manual_seed(seed)
    x0 = torch.randn(M, nx, generator=g, dtype=f64) * 2.0
    Q = torch.diag(torch.tensor([1.0, 0.5], dtype=f64))
    H = 2 * torch.block_diag(torch.block_diag(*[Q] * N), r * torch.eye(nU, dtype=f64))
    E = torch.zeros(nX, nX + nU, dtype=f64)
    for k in range(N):
        E[k * nx:(k + 1) * nx, k * nx:(k + 1) * nx] = torch.eye(nx, dtype=f64)
        E[k * nx:(k + 1) * nx, nX + k:nX + k + 1] = -B
        if k:
            E[k * nx:(k + 1) * nx, (k - 1) * nx:k * nx] = -A
    b = torch.zeros(M, nX, dtype=f64)
    b[:, :nx] = x0 @ A.T
    I = torch.eye(nU, dtype=f64)
    G = torch.zeros(2 * nU, nX + nU, dtype=f64)
    G[:nU, nX:], G[nU:, nX:] = I, -I
    h = torch.full((2 * nU,), umax, dtype=f64)
    q = torch.zeros(M, nX + nU, dtype=f64)
    # condensed: x = Φ x0 + Γ u
    Phi = torch.cat([torch.linalg.matrix_power(A, k + 1) for k in range(N)], 0)
    Gam = torch.zeros(nX, nU, dtype=f64)
    for i in range(N):
        for j in range(i + 1):
            Gam[i * nx:(i + 1) * nx, j:j + 1] = torch.linalg.matrix_power(A, i - j) @ B
    Qb = torch.block_diag(*[Q] * N)
    Hc = 2 * (Gam.T @ Qb @ Gam + r * torch.eye(nU, dtype=f64))
    Hc = 0.5 * (Hc + Hc.T)
    qc = 2 * x0 @ (Gam.T @ Qb @ Phi).T
    return (H, q, G, h, E, b), (Hc, qc, torch.cat([I, -I]), h), nX


def test_sparse_mpc_equals_condensed_and_takes_the_bound_path(monkeypatch):
    sparse, cond, nX = _sparse_and_condensed(16)
    plan = _eliminate.plan_for(sparse[4], sparse[2])
    assert plan is not None and torch.equal(plan.basic, torch.arange(nX))  # the states
    z, info = solve_qp(*sparse, return_info=True)
    assert info.path in ("eliminated/bounds-kernel", "eliminated/bounds-torch"), \
        "the eliminated sparse MPC must take the bound fast path"
    zc, infoc = solve_qp(*cond, return_info=True)
    assert (info.status == SOLVED).all()
    act = infoc.active
    assert act.any(1).sum() >= 4 and (~act).any(1).all()  # saturated and free inputs
    assert torch.equal(info.active, act)
    assert float((z[:, nX:] - zc).abs().max()) <= 1e-10 * (1 + float(zc.abs().max()))
    zref, _ = batch_reference(*sparse)
    assert float((z - zref).abs().max() / zref.abs().max()) <= 1e-10
    # the equality multipliers complete an exact KKT point of the original problem
    assert float(kkt_residual(*sparse, z, info.lam, info.nu).max()) <= 1e-10
    assert float(info.primal_residual.max()) <= 1e-12 and float(info.dual_residual.max()) <= 1e-10


def test_random_qps_with_untouched_variables_match_the_exact_reference():
    for seed in range(6):
        n, m, p = 10, 12, 3
        H, q, G, h, E, b, _ = random_qp(8, n, m, p, 4, seed=seed, shared=True, untouched=4)
        assert _eliminate.plan_for(E, G) is not None
        z, info = solve_qp(H, q, G, h, E, b, return_info=True)
        zref, acts = batch_reference(H, q, G, h, E, b)
        assert all(a.sum() == 4 for a in acts)
        assert (info.status == SOLVED).all()
        assert float(((z - zref).norm(dim=1) / zref.norm(dim=1)).max()) <= 1e-10
        assert float(kkt_residual(H, q, G, h, E, b, z, info.lam, info.nu).max()) <= 1e-10


def test_same_answer_with_and_without_elimination():
    H, q, G, h, E, b, _ = random_qp(6, 9, 10, 2, 3, seed=3, shared=True, untouched=3)
    z1, i1 = solve_qp(H, q, G, h, E, b, return_info=True)
    z2, i2 = solve_qp(H, q, G, h, E, b, return_info=True, options=SolverOptions(eliminate=False))
    assert float((z1 - z2).abs().max()) <= 1e-10
    assert float((i1.nu - i2.nu).abs().max()) <= 1e-8 * (1 + float(i2.nu.abs().max()))
    assert torch.equal(i1.active, i2.active)


def _sym(X):
    return 0.5 * (X + X.transpose(-1, -2))


@pytest.mark.parametrize("wrt", ["H", "q", "G", "h", "E", "b"])
def test_gradcheck_through_the_elimination(wrt):
    H, q, G, h, E, b, _ = random_qp(3, 6, 8, 2, 2, seed=21, shared=True, untouched=2)
    _, info = solve_qp(H, q, G, h, E, b, return_info=True)
    assert (info.active.sum(1) == 2).all() and (~info.active).sum(1).min() > 0
    args = dict(H=H, q=q, G=G, h=h, E=E, b=b)
    x0 = args[wrt].clone().requires_grad_()

    def f(x):
        a = dict(args)
        a[wrt] = _sym(x) if wrt == "H" else x
        return solve_qp(a["H"], a["q"], a["G"], a["h"], a["E"], a["b"])

    assert torch.autograd.gradcheck(f, (x0,), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_not_applied_where_it_would_change_the_inequalities():
    # every variable bounded: no untouched basis, so the general path solves it
    H, q, G, h, E, b, _ = random_qp(4, 6, 8, 2, 3, seed=4, shared=True)
    assert _eliminate.plan_for(E, G) is None
    # rank-deficient E (a repeated row): not eliminated, still solved exactly
    H, q, G, h, E, b, _ = random_qp(4, 8, 8, 2, 3, seed=5, shared=True, untouched=4)
    E2, b2 = torch.cat([E, E[:1]]), torch.cat([b, b[:, :1]], 1)
    assert _eliminate.plan_for(E2, G) is None
    z, info = solve_qp(H, q, G, h, E2, b2, return_info=True)
    zref, _ = batch_reference(H, q, G, h, E, b)
    assert (info.status == SOLVED).all()
    assert float((z - zref).abs().max() / zref.abs().max()) <= 1e-9
    # batched E: not eliminated
    assert _eliminate.plan_for(E.expand(4, -1, -1), G) is None


def test_infeasible_member_is_flagged_and_gets_no_gradient():
    sparse, _, nX = _sparse_and_condensed(3, N=6)
    H, q, G, h, E, b = sparse
    h = h.expand(3, -1).clone()
    nU = G.shape[0] // 2
    h[1, 0], h[1, nU] = -1.0, -1.0  # u_0 ≤ −1 and −u_0 ≤ −1: empty
    b = b.clone().requires_grad_()
    z, info = solve_qp(H, q, G, h, E, b, return_info=True)
    assert int(info.status[1]) == PRIMAL_INFEASIBLE
    assert (info.status[[0, 2]] == SOLVED).all()
    z.sum().backward()
    assert float(b.grad[1].abs().max()) == 0.0 and float(b.grad[0].abs().max()) > 0


def test_equality_only_problem_is_the_closed_form():
    # min ½‖z‖² s.t. Ez = b: z = Eᵀ(EEᵀ)⁻¹b
    g = torch.Generator().manual_seed(7)
    E = torch.randn(3, 7, generator=g, dtype=f64)
    b = torch.randn(5, 3, generator=g, dtype=f64)
    H, q = torch.eye(7, dtype=f64), torch.zeros(5, 7, dtype=f64)
    z, info = solve_qp(H, q, None, None, E, b, return_info=True)
    zc = b @ torch.linalg.solve(E @ E.T, E)
    assert float((z - zc).abs().max()) <= 1e-12
    nuc = -b @ torch.linalg.inv(E @ E.T).T  # H z + Eᵀν = 0 → ν = −(EEᵀ)⁻¹ b
    assert float((info.nu - nuc).abs().max()) <= 1e-11


def test_h_singular_on_the_null_space_keeps_the_full_kkt_system():
    # H = diag(1, 0, 0) with z_1 + z_2 = 1: a family of minimizers; not eliminated, and the
    # general path returns one of them (a KKT point of the original problem)
    H = torch.diag(torch.tensor([1.0, 0.0, 0.0], dtype=f64))
    E, b = torch.tensor([[0.0, 1.0, 1.0]], dtype=f64), torch.tensor([[1.0], [3.0]], dtype=f64)
    G, h = torch.tensor([[1.0, 0.0, 0.0]], dtype=f64), torch.tensor([-0.5], dtype=f64)
    q = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=f64)
    plan = _eliminate.plan_for(E, G)
    assert plan is not None and _eliminate.reduce(plan, H, q, G, h.expand(2, 1), b) is None
    z, info = solve_qp(H, q, G, h, E, b, return_info=True)
    assert (info.status == SOLVED).all()
    assert torch.allclose(z[:, 0], torch.tensor([-0.5, -1.0], dtype=f64), atol=1e-9)
    assert torch.allclose(z[:, 1] + z[:, 2], b[:, 0], atol=1e-9)
    assert float(kkt_residual(H, q, G, h, E, b, z, info.lam, info.nu).max()) <= 1e-8


def test_float32_sparse_mpc_is_close_to_float64():
    sparse, _, nX = _sparse_and_condensed(8, N=10)
    z64 = solve_qp(*sparse)
    s32 = [x.float() for x in sparse]
    z32, info = solve_qp(*s32, return_info=True)
    assert z32.dtype == torch.float32 and (info.status == SOLVED).all()
    assert float((z32.double() - z64).abs().max()) <= 1e-4 * (1 + float(z64.abs().max()))


@pytest.mark.parametrize("kernel", [True, False])
def test_float32_eliminated_batch_is_float32_accurate(kernel):
    # a (35, 85, 22) batch: the reduction and the map back in float32 torch ops gave z off by up to
    # 2e-2 (relative) with status SOLVED and residuals above the tolerance (a fuzz run); the layer
    # now solves an eliminated float32 batch in float64 and rounds
    H, q, G, h, E, b, _ = random_qp(8, 35, 85, 22, 10, seed=7, shared=True, untouched=22)
    assert _eliminate.plan_for(E, G) is not None
    s32 = [x.float() for x in (H, q, G, h, E, b)]
    r64 = [x.double() for x in s32]  # the float32 data, exactly
    qx = s32[1].clone().requires_grad_()
    opts = SolverOptions(kernel=kernel)
    z, info = solve_qp(s32[0], qx, *s32[2:], return_info=True, options=opts)
    assert z.dtype == torch.float32 and info.path.startswith("eliminated/") and (info.status == SOLVED).all()
    zref, _ = batch_reference(*r64)
    err = (z.double() - zref).abs().amax(1) / (1 + zref.abs().amax(1))
    assert float(err.max()) <= 1e-6 and float(info.primal_residual.max()) <= 1e-5
    w = torch.randn(z.shape, generator=torch.Generator().manual_seed(1), dtype=f64)
    (z * w.float()).sum().backward()
    q64 = r64[1].clone().requires_grad_()
    (solve_qp(r64[0], q64, *r64[2:], options=opts) * w).sum().backward()
    assert qx.grad.dtype == torch.float32
    assert float((qx.grad.double() - q64.grad).abs().max()) <= 1e-5 * (1 + float(q64.grad.abs().max()))


def test_float32_eliminated_batch_on_the_torch_path_is_verified_at_the_options_tol():
    # a fuzz run's (60, 132, 7) float32 batch (tests/assets): with kernels off, the float64 solve of
    # the eliminated problem verified at float32's 1e-5 accepted interior-point iterates of members
    # 2, 15 and 21 with z off by 1.7e-2 (dual residual 2e-4 in the original coordinates)
    from pathlib import Path

    import numpy as np

    D = np.load(Path(__file__).resolve().parents[1] / "assets" / "qp_eliminated_float32_ipm.npz")
    s32 = [torch.from_numpy(D[k]) for k in ("H", "q", "G", "h", "E", "b")]
    z, info = solve_qp(*s32, return_info=True, options=SolverOptions(kernel=False))
    assert z.dtype == torch.float32 and info.path.startswith("eliminated/") and (info.status == SOLVED).all()
    zref, _ = batch_reference(*(x.double() for x in s32))
    err = (z.double() - zref).abs().amax(1) / (1 + zref.abs().amax(1))
    assert float(err.max()) <= 1e-6 and float(info.dual_residual.max()) <= 1e-5
