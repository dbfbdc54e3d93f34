"""Behavioural contracts: warm starts, float32, options that change the result."""

import torch
from problems import random_qp

from e2eqp_cli.qp import SOLVED, solve_qp

f64 = torch.float64


def test_warm_start_from_previous_call_converges_in_one_iteration():
    H, q, G, h, E, b, z_star = random_qp(32, 10, 20, 1, 6, seed=4, shared=True)
    z0, info0 = solve_qp(H, q, G, h, E, b, return_info=True)
    z1, info1 = solve_qp(H, q + 1e-9, G, h, E, b, warm_start=info0.active, return_info=True)
    assert (info1.iterations == 1).all() and (info0.iterations > 1).any()
    assert (z1 - z0).abs().max() <= 1e-7


def test_wrong_warm_start_is_verified_not_trusted():
    H, q, G, h, E, b, z_star = random_qp(32, 10, 20, 1, 6, seed=4, shared=True)
    g = torch.Generator().manual_seed(0)
    bad = torch.rand(32, 20, generator=g) < 0.5
    z, info = solve_qp(H, q, G, h, E, b, warm_start=bad, return_info=True)
    assert (info.status == SOLVED).all()
    assert ((z - z_star).norm(dim=1) / (1 + z_star.norm(dim=1))).max() <= 1e-10


def test_float32_solves_and_differentiates():
    H, q, G, h, E, b, z_star = random_qp(16, 8, 16, 2, 4, seed=9)
    c = lambda x: x.float()
    qf = c(q).requires_grad_()
    z, info = solve_qp(c(H), qf, c(G), c(h), c(E), c(b), return_info=True)
    assert z.dtype == torch.float32 and (info.status == SOLVED).all()
    assert ((z.double() - z_star).norm(dim=1) / (1 + z_star.norm(dim=1))).max() <= 1e-4
    z.sum().backward()
    assert qf.grad.dtype == torch.float32 and torch.isfinite(qf.grad).all()


def test_max_iter_option_changes_the_result():
    g = torch.Generator().manual_seed(1)
    G = torch.randn(40, 6, generator=g, dtype=f64)
    h = torch.rand(40, generator=g, dtype=f64) + 0.1
    H = torch.zeros(6, 6, dtype=f64)
    q = torch.randn(1, 6, generator=g, dtype=f64)
    _, i1 = solve_qp(H, q, G, h, max_iter=1, return_info=True)
    _, i2 = solve_qp(H, q, G, h, max_iter=100, return_info=True)
    assert int(i1.status) != SOLVED and int(i2.status) == SOLVED
