"""Backward: gradcheck w.r.t. every argument, shared-matrix sums, agreement with cvxpylayers."""

import numpy as np
import pytest
import torch
from problems import random_qp

from e2eqp_cli.qp import SOLVED, solve_qp

f64 = torch.float64


def _fixture(shared):
    H, q, G, h, E, b, _ = random_qp(3, 6, 10, 2, 3, seed=11, shared=shared)
    _, info = solve_qp(H, q, G, h, E, b, return_info=True)
    # both derivative branches are exercised: active and inactive rows in every member
    assert (info.active.sum(1) == 3).all() and (~info.active).sum(1).min() > 0
    assert (info.status == SOLVED).all()
    return H, q, G, h, E, b


def _sym(X):
    return 0.5 * (X + X.transpose(-1, -2))


@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("wrt", ["H", "q", "G", "h", "E", "b"])
def test_gradcheck_each_argument(wrt, shared):
    H, q, G, h, E, b = _fixture(shared)
    args = dict(H=H, q=q, G=G, h=h, E=E, b=b)
    x0 = args[wrt].clone().requires_grad_()

    def f(x):
        a = dict(args)
        a[wrt] = _sym(x) if wrt == "H" else x  # H stays symmetric under perturbation
        return solve_qp(a["H"], a["q"], a["G"], a["h"], a["E"], a["b"])

    assert torch.autograd.gradcheck(f, (x0,), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_shared_matrix_gradient_is_batch_sum():
    H, q, G, h, E, b = _fixture(shared=True)
    Hs, Gs = H.clone().requires_grad_(), G.clone().requires_grad_()
    solve_qp(Hs, q, Gs, h, E, b).square().sum().backward()
    gH = torch.zeros_like(H)
    gG = torch.zeros_like(G)
    for i in range(q.shape[0]):
        Hi, Gi = H.clone().requires_grad_(), G.clone().requires_grad_()
        solve_qp(Hi, q[i:i + 1], Gi, h[i:i + 1], E, b[i:i + 1]).square().sum().backward()
        gH += Hi.grad
        gG += Gi.grad
    assert (Hs.grad - gH).abs().max() <= 1e-12
    assert (Gs.grad - gG).abs().max() <= 1e-12


def test_gradient_matches_finite_differences_dense_g():
    # the Schur-complement trap: compare against central differences on a dense-G problem
    H, q, G, h, E, b, _ = random_qp(4, 12, 30, 3, 8, seed=5)
    w = torch.randn(4, 12, dtype=f64, generator=torch.Generator().manual_seed(0))
    Gv = G.clone().requires_grad_()
    (solve_qp(H, q, Gv, h, E, b) * w).sum().backward()
    D = torch.randn_like(G)
    eps = 1e-6
    fd = ((solve_qp(H, q, G + eps * D, h, E, b) * w).sum() - (solve_qp(H, q, G - eps * D, h, E, b) * w).sum()) / (2 * eps)
    assert abs(float((Gv.grad * D).sum()) - float(fd)) <= 1e-6 * (1 + abs(float(fd)))


def test_gradient_agrees_with_cvxpylayers():
    try:
        import cvxpy as cp
        from cvxpylayers.torch import CvxpyLayer
    except ImportError:
        pytest.skip("cvxpylayers is not importable (install the `bench` extra)")
    H, q, G, h, E, b, _ = random_qp(3, 5, 8, 1, 2, seed=2)
    n, m, p = 5, 8, 1
    x = cp.Variable(n)
    L = cp.Parameter((n, n))
    qp_, Gp, hp, Ep, bp = cp.Parameter(n), cp.Parameter((m, n)), cp.Parameter(m), cp.Parameter((p, n)), cp.Parameter(p)
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(L.T @ x) + qp_ @ x), [Gp @ x <= hp, Ep @ x == bp])
    layer = CvxpyLayer(prob, parameters=[L, qp_, Gp, hp, Ep, bp], variables=[x])
    Lc = torch.linalg.cholesky(H)
    w = torch.randn(3, n, dtype=f64, generator=torch.Generator().manual_seed(1))
    ours = [t.clone().requires_grad_() for t in (Lc, q, G, h, E, b)]
    (solve_qp(ours[0] @ ours[0].transpose(1, 2), *ours[1:]) * w).sum().backward()
    theirs = [t.clone().requires_grad_() for t in (Lc, q, G, h, E, b)]
    (z_c,) = layer(*theirs, solver_args={"eps": 1e-12, "max_iters": 10000})
    (z_c * w).sum().backward()
    for a, c in zip(ours, theirs):
        assert np.allclose(a.grad.numpy(), c.grad.numpy(), atol=1e-5, rtol=1e-4)


def test_no_grad_returns_no_graph_and_batch_of_one_keeps_dim():
    H, q, G, h, E, b = _fixture(shared=True)
    qq = q[:1].clone().requires_grad_()
    with torch.no_grad():
        z = solve_qp(H, qq, G, h[:1], E, b[:1])
    assert z.grad_fn is None and z.shape == (1, 6)
    z = solve_qp(H, qq, G, h[:1], E, b[:1])
    assert z.grad_fn is not None and z.shape == (1, 6)


def test_gradient_on_an_ill_conditioned_fully_determined_active_set():
    # n active rows with cond(C) = 1e3 (cond(K) ~ 1e6) fix z, so ∂z/∂q = 0 exactly; the backward
    # solve's tiny diagonal shift left 4.5e-7 here before its refinement step
    g = torch.Generator().manual_seed(3)
    n = 6
    U, _ = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=f64))
    V, _ = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=f64))
    C = U @ torch.diag(torch.logspace(0, -3, n, dtype=f64)) @ V.T
    zs = torch.randn(2, n, generator=g, dtype=f64)
    H = torch.eye(n, dtype=f64) + 0.1 * torch.ones(n, n, dtype=f64)
    lam = torch.rand(2, n, generator=g, dtype=f64) + 0.5
    q = (-(zs @ H) - lam @ C).requires_grad_()
    G = torch.cat([C, torch.randn(3, n, generator=g, dtype=f64)])
    h = torch.cat([zs @ C.T, zs @ G[n:].T + 1.0], 1)
    z, info = solve_qp(H, q, G, h, return_info=True)
    assert info.active.sum(1).tolist() == [n, n] and (info.status == SOLVED).all()
    assert float((z - zs).abs().max()) <= 1e-12
    (gq,) = torch.autograd.grad(z.sum(), q)
    assert float(gq.abs().max()) <= 1e-10


@pytest.mark.parametrize("extra_row", [False, True])
@pytest.mark.parametrize("width", [0.0, 1e-13])
def test_two_sided_constraint_gives_its_gradient_to_the_side_that_holds(extra_row, width):
    # 0.3 ≤ z_0 ≤ 0.3 + width with a dense H: both rows active (a zero-width box is not eligible
    # for the bound path; an extra general row sends everything to the general path). The side
    # whose multiplier is positive must carry dz/dh alone (one-sided finite differences).
    H = torch.tensor([[2.0, 0.5, 0.1], [0.5, 1.0, 0.2], [0.1, 0.2, 1.5]], dtype=f64)
    for q0, expect in ((5.0, [0.0, -1.0]), (-5.0, [1.0, 0.0])):
        G = torch.tensor([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]], dtype=f64)
        hv = [0.3 + width, -0.3, 5.0, 5.0]
        if extra_row:
            G, hv = torch.cat([G, torch.ones(1, 3, dtype=f64)]), hv + [100.0]
        h = torch.tensor([hv], dtype=f64, requires_grad=True)
        q = torch.tensor([[q0, 0.3, 0.1]], dtype=f64)
        z, info = solve_qp(H, q, G, h, return_info=True)
        assert bool(info.active[0, :2].all()) and int(info.status[0]) == SOLVED
        (gh,) = torch.autograd.grad(z[0, 0], h)
        assert torch.allclose(gh[0, :2], torch.tensor(expect, dtype=f64), atol=1e-9), gh
