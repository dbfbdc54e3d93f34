"""The QP layer on a device: the path a CUDA batch takes, checked where it runs.

By default this runs on the CPU with the compiled kernels off (``SolverOptions(kernel=False)``),
which is the code a CUDA batch takes (the kernels are CPU-only). ``E2EQP_TEST_DEVICE=cuda``
runs the same checks on the GPU (``bench/gpu.py`` does that); asking for CUDA where there is
none fails, it is never skipped. References are independent of the solver: planted solutions
(`problems.random_qp`: z*, the active set and the multipliers chosen first, the data built
around them), the closed form of a box projection, and central finite differences through
``torch.autograd.gradcheck``.
"""

from __future__ import annotations

import os

import pytest
import torch
from problems import random_qp

from e2eqp_cli.qp import SOLVED, SolverOptions, solve_qp

f64, f32 = torch.float64, torch.float32
DEVICE = torch.device(os.environ.get("E2EQP_TEST_DEVICE", "cpu"))
OPTS = SolverOptions(kernel=False) if DEVICE.type == "cpu" else None


def test_device_is_there():
    # a requested device that is absent is a failure, not a skip
    if DEVICE.type == "cuda":
        assert torch.cuda.is_available(), "E2EQP_TEST_DEVICE=cuda but torch sees no CUDA device"
    torch.zeros(1, device=DEVICE)


def _on(data, dtype=f64):
    return tuple(None if x is None else x.to(device=DEVICE, dtype=dtype) for x in data)


def _solve(*data, **kw):
    return solve_qp(*data, return_info=True, options=OPTS, **kw)


@pytest.mark.parametrize("shared", [True, False], ids=["shared_H", "batched_H"])
def test_planted_general_qp(shared):
    H, q, G, h, E, b, zs = random_qp(24, 12, 20, 3, n_active=6, seed=5, shared=shared)
    z, info = _solve(*_on((H, q, G, h, E, b)))
    assert z.device.type == DEVICE.type
    assert bool((info.status == SOLVED).all())
    assert float((z.cpu() - zs).abs().max()) < 1e-9


def test_float32_at_float32_accuracy():
    H, q, G, h, E, b, zs = random_qp(16, 10, 16, 2, n_active=5, seed=9, shared=True)
    z, info = _solve(*_on((H, q, G, h, E, b), f32))
    assert z.dtype == f32 and bool(torch.isfinite(z).all())
    assert bool((info.status == SOLVED).all())
    # the data rounded to float32 moves z* by about cond · 6e-8; a wrong active set moves it by O(1)
    rel = (z.cpu().double() - zs).abs().max() / (1 + zs.abs().max())
    assert float(rel) < 1e-4


def test_gradients_against_finite_differences():
    H, q, G, h, E, b, _ = random_qp(3, 5, 7, 1, n_active=3, seed=2, shared=True)
    H, G, E = _on((H, G, E))
    w = torch.randn(3, 5, generator=torch.Generator().manual_seed(0), dtype=f64).to(DEVICE)

    def f(q, h, b):
        return (solve_qp(H, q, G, h, E, b, options=OPTS) * w).sum()

    args = tuple(x.to(DEVICE).clone().requires_grad_() for x in (q, h, b))
    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_box_projection_closed_form():
    g = torch.Generator().manual_seed(3)
    n = 9
    q = torch.randn(32, n, generator=g, dtype=f64) * 2
    G = torch.cat([torch.eye(n), -torch.eye(n)]).to(f64)
    h = torch.ones(32, 2 * n, dtype=f64)
    qd = q.clone().to(DEVICE).requires_grad_()
    z, info = _solve(torch.eye(n, dtype=f64, device=DEVICE), qd, G.to(DEVICE), h.to(DEVICE))
    assert bool((info.status == SOLVED).all())
    assert float((z.detach().cpu() - (-q).clamp(-1, 1)).abs().max()) < 1e-12
    z.sum().backward()
    # dz/dq = −1 on the free coordinates, 0 on the clamped ones
    assert torch.equal(qd.grad.cpu(), -((-q).abs() < 1).to(f64))


def test_infeasible_member_is_flagged_and_finite():
    H, q, G, h, E, b, zs = random_qp(6, 6, 8, 1, n_active=3, seed=4, shared=True)
    # member 0: z_0 ≤ −1 and −z_0 ≤ −1 cannot both hold
    G = torch.cat([G, torch.zeros(2, 6, dtype=f64)])
    G[-2, 0], G[-1, 0] = 1.0, -1.0
    h = torch.cat([h, torch.full((6, 2), 1e3, dtype=f64)], 1)
    h[0, -2:] = -1.0
    qd = q.clone().to(DEVICE).requires_grad_()
    z, info = _solve(*_on((H,)), qd, *_on((G, h, E, b)))
    st = info.status.cpu()
    assert int(st[0]) != SOLVED and bool((st[1:] == SOLVED).all())
    assert bool(torch.isfinite(z).all())
    assert float((z[1:].detach().cpu() - zs[1:]).abs().max()) < 1e-9
    z.sum().backward()
    assert bool(torch.isfinite(qd.grad).all()) and float(qd.grad[0].abs().max()) == 0.0
