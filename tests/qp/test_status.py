"""Failures are data: infeasible and unbounded members are flagged, never raised, gradients zeroed."""

import torch

from e2eqp_cli.qp import DUAL_INFEASIBLE, MAX_ITER, PRIMAL_INFEASIBLE, SOLVED, solve_qp

f64 = torch.float64


def test_primal_infeasible_member_is_flagged_in_a_batch():
    # member 1 asks for z ≤ -1 and z ≥ 1; members 0 and 2 are fine
    H = torch.eye(2, dtype=f64)
    q = torch.tensor([[1.0, -1.0], [0.5, 0.5], [-2.0, 0.0]], dtype=f64, requires_grad=True)
    G = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=f64)
    h = torch.tensor([[1.0, 1.0], [-1.0, -1.0], [1.0, 1.0]], dtype=f64, requires_grad=True)
    z, info = solve_qp(H, q, G, h, return_info=True)
    assert info.status.tolist() == [SOLVED, PRIMAL_INFEASIBLE, SOLVED]
    assert torch.allclose(z[0], torch.tensor([-1.0, 1.0], dtype=f64), atol=1e-12)
    assert torch.allclose(z[2], torch.tensor([1.0, 0.0], dtype=f64), atol=1e-12)
    z.sum().backward()
    assert (q.grad[1] == 0).all() and (h.grad[1] == 0).all()
    assert q.grad[0].abs().sum() > 0


def test_infeasible_dense_problem():
    # Gz ≤ h with rows a and −a and h summing to a negative number: empty set
    g = torch.Generator().manual_seed(0)
    a = torch.randn(4, 5, generator=g, dtype=f64)
    G = torch.cat([a, -a], 0)
    h = torch.cat([torch.zeros(4, dtype=f64), -torch.ones(4, dtype=f64)])
    A = torch.randn(5, 5, generator=g, dtype=f64)
    _, info = solve_qp(A @ A.T + torch.eye(5, dtype=f64), torch.randn(2, 5, generator=g, dtype=f64), G, h,
                       return_info=True)
    assert (info.status == PRIMAL_INFEASIBLE).all()


def test_infeasible_equalities():
    E = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=f64)
    b = torch.tensor([[1.0, 2.0]], dtype=f64)
    _, info = solve_qp(torch.eye(2, dtype=f64), torch.zeros(1, 2, dtype=f64), E=E, b=b, return_info=True)
    assert int(info.status) == PRIMAL_INFEASIBLE


def test_unbounded_is_dual_infeasible():
    # min −z1 s.t. z ≥ 0 with H = diag(0, 1): z1 → ∞
    H = torch.diag(torch.tensor([0.0, 1.0], dtype=f64))
    q = torch.tensor([[-1.0, 0.0]], dtype=f64)
    G = -torch.eye(2, dtype=f64)
    _, info = solve_qp(H, q, G, torch.zeros(2, dtype=f64), return_info=True)
    assert int(info.status) == DUAL_INFEASIBLE


def test_max_iter_is_reported():
    # an LP that needs many IPM iterations, cut to one
    g = torch.Generator().manual_seed(1)
    G = torch.randn(40, 6, generator=g, dtype=f64)
    h = torch.rand(40, generator=g, dtype=f64) + 0.1
    H = torch.zeros(6, 6, dtype=f64)
    z, info = solve_qp(H, torch.randn(1, 6, generator=g, dtype=f64), G, h, max_iter=1, return_info=True)
    assert int(info.status) == MAX_ITER
    assert int(info.iterations) >= 1


def test_unconstrained_singular_h_bounded_and_unbounded():
    # no G, no E, H = diag(1, 0): q = (1, 0) has the minimizers (−1, t); q = (1, 1) is unbounded
    H = torch.diag(torch.tensor([1.0, 0.0], dtype=f64))
    z, info = solve_qp(H, torch.tensor([[1.0, 0.0], [1.0, 1.0]], dtype=f64), return_info=True)
    assert info.status.tolist() == [SOLVED, DUAL_INFEASIBLE]
    assert abs(float(z[0, 0]) + 1.0) <= 1e-9 and float(info.dual_residual[0]) <= 1e-9


def test_a_failed_member_leaves_the_others_and_shared_gradients_finite():
    # member 1 is unbounded (H = e0 e0ᵀ, z ≥ 0, q_1 < 0 on a free direction): its z is huge or
    # non-finite; the shared H and every other member's gradient must stay finite and exact
    n = 4
    H = torch.zeros(n, n, dtype=f64)
    H[0, 0] = 1.0
    H = H.requires_grad_()
    q = torch.ones(3, n, dtype=f64)
    q[1, 1] = -1.0
    q = q.requires_grad_()
    h = torch.zeros(3, n, dtype=f64, requires_grad=True)
    z, info = solve_qp(H, q, -torch.eye(n, dtype=f64), h, return_info=True)
    assert info.status.tolist() == [SOLVED, DUAL_INFEASIBLE, SOLVED]
    gH, gq, gh = torch.autograd.grad(z[[0, 2]].sum(), (H, q, h))
    assert all(bool(torch.isfinite(g).all()) for g in (gH, gq, gh))
    assert float(gq[1].abs().max()) == 0.0 and float(gh[1].abs().max()) == 0.0
    assert torch.allclose(gh[[0, 2]], -torch.ones(2, n, dtype=f64))  # z = −h on the held bounds
