"""Closed forms: projection onto z ≥ 0 is relu, unconstrained and equality-only QPs are linear solves."""

import torch

from e2eqp_cli.qp import SOLVED, solve_qp

f64 = torch.float64


def test_projection_is_relu_and_gradient_is_mask():
    g = torch.Generator().manual_seed(0)
    v = torch.randn(128, 64, generator=g, dtype=f64, requires_grad=True)
    I = torch.eye(64, dtype=f64)
    z, info = solve_qp(I, -v, -I, torch.zeros(64, dtype=f64), return_info=True)
    assert (z - torch.relu(v)).abs().max() <= 1e-9
    assert torch.equal(info.active, v <= 0)
    assert (info.lam - torch.relu(-v)).abs().max() <= 1e-9
    w = torch.randn(128, 64, generator=g, dtype=f64)
    (z * w).sum().backward()
    assert (v.grad - w * (v > 0)).abs().max() <= 1e-12


def test_projection_dense_path_agrees():
    # the same projection written with a non-diagonal (but equal) H goes through PDAS
    g = torch.Generator().manual_seed(1)
    v = torch.randn(16, 10, generator=g, dtype=f64, requires_grad=True)
    Q, _ = torch.linalg.qr(torch.randn(10, 10, generator=g, dtype=f64))
    I = torch.eye(10, dtype=f64)
    # z = Q y: min ½‖Qy − v‖² s.t. −Qy ≤ 0  ⇔  H = I in y, q = −Qᵀv, G = −Q
    y = solve_qp(I, -(v @ Q), -Q, torch.zeros(10, dtype=f64))
    z = y @ Q.T
    assert (z - torch.relu(v)).abs().max() <= 1e-9
    z.sum().backward()
    assert (v.grad - (v > 0).to(f64)).abs().max() <= 1e-9


def test_relu_at_zero_follows_weakly_active_convention():
    v = torch.tensor([[-1.0, 0.0, 2.0]], dtype=f64, requires_grad=True)
    I = torch.eye(3, dtype=f64)
    z = solve_qp(I, -v, -I, torch.zeros(3, dtype=f64))
    z.sum().backward()
    # weakly active (v = 0) is treated as active: gradient 0, torch's relu'(0)
    assert v.grad.tolist() == [[0.0, 0.0, 1.0]]


def test_unconstrained_and_equality_only():
    g = torch.Generator().manual_seed(2)
    A = torch.randn(4, 6, 6, generator=g, dtype=f64)
    H = A @ A.transpose(1, 2) + torch.eye(6, dtype=f64)
    q = torch.randn(4, 6, generator=g, dtype=f64)
    z = solve_qp(H, q)
    assert (z - torch.linalg.solve(H, -q.unsqueeze(-1)).squeeze(-1)).abs().max() <= 1e-12
    E = torch.randn(2, 6, generator=g, dtype=f64)
    b = torch.randn(4, 2, generator=g, dtype=f64)
    z, info = solve_qp(H, q, E=E, b=b, return_info=True)
    K = torch.zeros(4, 8, 8, dtype=f64)
    K[:, :6, :6] = H
    K[:, :6, 6:] = E.T
    K[:, 6:, :6] = E
    sol = torch.linalg.solve(K, torch.cat([-q, b], 1).unsqueeze(-1)).squeeze(-1)
    assert (info.status == SOLVED).all()
    assert (z - sol[:, :6]).abs().max() <= 1e-12
    assert (info.nu - sol[:, 6:]).abs().max() <= 1e-10
