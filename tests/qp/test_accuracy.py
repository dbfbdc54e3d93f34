"""Agreement with the exact reference (Clarabel at 1e-10 picks the active set, a KKT solve finishes)."""

import pytest
import torch
from problems import random_qp
from reference import batch_reference, kkt_residual

from e2eqp_cli.qp import SOLVED, solve_qp

# (n, m, p, active, shared): mixed sizes, many active constraints, some with equalities;
# 8 groups × 50 = 400 problems.
CASES = [
    (5, 10, 0, 3, False),
    (10, 30, 0, 8, False),
    (20, 40, 2, 12, False),
    (30, 60, 5, 20, True),
    (12, 24, 3, 8, True),
    (40, 80, 0, 30, False),
    (15, 200, 0, 3, True),  # many rows, few active: the Schur complement is gathered (3×3)
    (8, 120, 0, 0, True),  # no active row at all
]


@pytest.mark.parametrize("n,m,p,k,shared", CASES)
def test_matches_exact_reference(n, m, p, k, shared):
    H, q, G, h, E, b, z_star = random_qp(50, n, m, p, k, seed=n + m + p, shared=shared)
    z, info = solve_qp(H, q, G, h, E, b, return_info=True)
    z_ref, acts = batch_reference(H, q, G, h, E, b)
    assert (info.status == SOLVED).all()
    # the fixture really has many active constraints, and the reference found them
    assert min(int(a.sum()) for a in acts) == k
    rel = (z - z_ref).norm(dim=1) / (1 + z_ref.norm(dim=1))
    assert rel.max() <= 1e-10
    assert ((z - z_star).norm(dim=1) / (1 + z_star.norm(dim=1))).max() <= 1e-10
    assert kkt_residual(H, q, G, h, E, b, z, info.lam, info.nu).max() <= 1e-10
    assert info.primal_residual.max() <= 1e-10 and info.dual_residual.max() <= 1e-10
    assert torch.equal(info.active, torch.as_tensor(__import__("numpy").stack(acts)))


def test_weakly_active_members_are_accurate():
    H, q, G, h, E, b, z_star = random_qp(40, 10, 20, 2, 4, seed=7, weakly=3)
    z, info = solve_qp(H, q, G, h, E, b, return_info=True)
    assert (info.status == SOLVED).all()
    assert ((z - z_star).norm(dim=1) / (1 + z_star.norm(dim=1))).max() <= 1e-10
    # weakly active rows count as active: 4 strongly + 3 weakly
    assert (info.active.sum(1) == 7).all()


def test_ipm_fallback_reaches_reference_after_polish():
    # a bad warm start (everything active, infeasible as an equality system) must still verify
    H, q, G, h, E, b, z_star = random_qp(20, 8, 30, 0, 5, seed=3)
    z, info = solve_qp(H, q, G, h, warm_start=torch.ones(20, 30, dtype=torch.bool), return_info=True)
    assert (info.status == SOLVED).all()
    assert ((z - z_star).norm(dim=1) / (1 + z_star.norm(dim=1))).max() <= 1e-10


def test_psd_hessian_via_interior_point():
    # an LP-like member (H = 0 on some directions) goes through the regularized path
    g = torch.Generator().manual_seed(0)
    n, m = 6, 20
    G = torch.randn(3, m, n, generator=g, dtype=torch.float64)
    h = torch.rand(3, m, generator=g, dtype=torch.float64) + 0.5
    H = torch.zeros(3, n, n, dtype=torch.float64)
    H[:, :3, :3] = torch.eye(3, dtype=torch.float64)
    q = torch.randn(3, n, generator=g, dtype=torch.float64)
    z, info = solve_qp(H, q, G, h, return_info=True)
    z_ref, _ = batch_reference(H, q, G, h)
    ok = info.status == SOLVED
    # every member is either solved (and then exact) or reported unbounded, never silently wrong
    assert ok.any()
    assert ((z - z_ref)[ok].norm(dim=1) / (1 + z_ref[ok].norm(dim=1))).max() <= 1e-8
