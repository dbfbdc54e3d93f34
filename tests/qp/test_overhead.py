"""The per-call shortcuts of `solve_qp` on the bound-kernel path (memos on shared H, G, h; the
backward's all-kept test; the cached default options) never return a stale or masked answer."""

from __future__ import annotations

import torch
from reference import batch_reference

from e2eqp_cli.qp import SOLVED, solve_qp

f64 = torch.float64


def _box_qp(M, n, seed):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(n, n, generator=g, dtype=f64)
    H = A @ A.T + n * torch.eye(n, dtype=f64)
    q = 4 * torch.randn(M, n, generator=g, dtype=f64)
    I = torch.eye(n, dtype=f64)
    return H, q, torch.cat([I, -I]), torch.ones(2 * n, dtype=f64)


def _check(H, q, G, h):
    z, info = solve_qp(H, q, G, h, return_info=True)
    assert info.path == "bounds-kernel" and bool((info.status == SOLVED).all())
    zr, _ = batch_reference(H, q, G, h)
    assert float((z - zr).abs().max()) <= 1e-10
    return z


def test_in_place_changes_of_shared_h_g_and_h_are_seen():
    H, q, G, h = _box_qp(6, 7, 0)
    z0 = _check(H, q, G, h)
    H.mul_(3.0)  # in place: same object, new values
    z1 = _check(H, q, G, h)
    assert float((z1 - z0).abs().max()) > 1e-3  # the change matters
    with torch.no_grad():
        H.data[0, 0] += 5.0  # behind the version counter (as gradcheck perturbs)
    _check(H, q, G, h)
    G[:7].mul_(2.0)  # upper bounds become 0.5
    z3 = _check(H, q, G, h)
    assert float(z3.max()) <= 0.5 + 1e-12
    h.data[7:] = 0.25  # lower bounds −0.25, through .data
    z4 = _check(H, q, G, h)
    assert float(z4.min()) >= -0.25 - 1e-12


def test_backward_masks_a_failed_member_and_keeps_the_others():
    # member 1 has an empty box (lo > hi): infeasible, zero gradient; the others match finite
    # differences of the exact reference
    H, q, G, h = _box_qp(3, 5, 1)
    hb = h.expand(3, -1).clone()
    hb[1, 0], hb[1, 5] = -1.0, -1.0  # z_0 ≤ −1 and z_0 ≥ 1
    qq = q.clone().requires_grad_()
    z, info = solve_qp(H, qq, G, hb, return_info=True)
    assert int(info.status[1]) != SOLVED and bool((info.status[[0, 2]] == SOLVED).all())
    w = torch.randn(3, 5, generator=torch.Generator().manual_seed(2), dtype=f64)
    (z * w).sum().backward()
    assert float(qq.grad[1].abs().max()) == 0.0
    eps = 1e-6
    for i in (0, 2):
        for j in range(5):
            dq = torch.zeros(1, 5, dtype=f64)
            dq[0, j] = eps
            zp, _ = batch_reference(H, q[i:i + 1] + dq, G, hb[i:i + 1])
            zm, _ = batch_reference(H, q[i:i + 1] - dq, G, hb[i:i + 1])
            fd = float(((zp - zm)[0] * w[i]).sum()) / (2 * eps)
            assert abs(float(qq.grad[i, j]) - fd) <= 1e-6
