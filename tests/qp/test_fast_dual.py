"""The fused dual entry of `solve_qp` (`qp/_fast_dual.py`): taken where the general route would
take the compiled dual path, exact against Clarabel + KKT, the same bits as the general route
(z, info, every gradient), and declined wherever the general route decides otherwise."""

from __future__ import annotations

import gc

import numpy as np
import pytest
import torch
from reference import batch_reference
from routes import taken, without
from test_dual import _exact_grad, _qp

from e2eqp_cli.errors import NonFiniteError
from e2eqp_cli.qp import (
    PRIMAL_INFEASIBLE,
    SOLVED,
    SolverOptions,
    _dual,
    _fast_dual,
    solve_qp,
)

f64 = torch.float64
KERNEL = SolverOptions(kernel=True)


def _general(*args, **kw):
    """The same call through the general route (the fused entry declines)."""
    return without(_fast_dual, *args, **kw)


def test_fused_entry_takes_the_call_and_is_exact(general_route_off):
    H, q, G, h, E, b = _qp(12, seed=21)
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(2), dtype=f64)
    qx, hx, bx = (x.clone().requires_grad_() for x in (q, h, b))
    z, info = solve_qp(H, qx, G, hx, E, bx, return_info=True, options=KERNEL)
    assert info.path == "dual-kernel" and bool((info.status == SOLVED).all()) and not bool(info.fallback.any())
    assert bool(info.active.any(1).all()) and bool((~info.active).any(1).all())
    zr, _ = batch_reference(H, q, G, h, E, b)
    assert float(((z.detach() - zr).abs().amax(1) / (1 + zr.abs().amax(1))).max()) <= 1e-10
    (z * w).sum().backward()
    for i in range(12):
        gq, gh, gb = _exact_grad(*(x.numpy() for x in (H, q[i], G, h[i], E, b[i])), w[i].numpy())
        for got, ref in ((qx.grad[i], gq), (hx.grad[i], gh), (bx.grad[i], gb)):
            assert float((got - torch.as_tensor(ref)).abs().max()) <= 1e-8 * (1 + float(np.abs(ref).max()))


@pytest.mark.parametrize("shared_rhs", [False, True])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_same_bits_as_the_general_route(shared_rhs, dtype):
    H, q, G, h, E, b = _qp(9, seed=22, dtype=dtype)
    if shared_rhs:  # one h and b for the whole batch: their gradients are sums over it
        h, b = h[0], b[0]
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(3), dtype=f64).to(dtype)
    assert taken(H, q, G, h, E, b, options=KERNEL)
    out = []
    for call in (solve_qp, _general):
        args = [x.clone().requires_grad_() for x in (H, q, G, h, E, b)]
        z, info = call(*args, return_info=True, options=KERNEL)
        (z * w).sum().backward()
        out.append([z.detach(), info.status, info.iterations, info.primal_residual, info.dual_residual,
                    info.lam, info.nu, info.active, info.fallback] + [a.grad for a in args])
        assert info.path == "dual-kernel" and z.dtype == dtype
    for a, c in zip(*out):
        assert a.dtype == c.dtype and a.shape == c.shape and torch.equal(a, c)


def test_in_place_changes_of_shared_matrices_are_seen(general_route_off):
    H, q, G, h, E, b = _qp(6, seed=26)
    H, G, E = H.clone(), G.clone(), E.clone()
    solve_qp(H, q, G, h, E, b, options=KERNEL)
    for A, i, j, s in ((G, 0, 1, 0.7), (E, 0, 2, -0.4), (H, 1, 1, 0.5)):
        A[i, j] += s  # the same tensors, new values (also behind autograd's version counter)
        z = solve_qp(H, q, G, h, E, b, options=KERNEL)
        zr, _ = batch_reference(H, q, G, h, E, b)
        assert float((z - zr).abs().max()) <= 1e-9


def test_a_second_derivative_is_refused_and_the_first_is_the_same(general_route_off):
    H, q, G, h, E, b = _qp(5, seed=27)
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(3), dtype=f64)
    qq = q.clone().requires_grad_()
    ref = torch.autograd.grad((solve_qp(H, qq, G, h, E, b, options=KERNEL) ** 2 * w).sum(), qq)[0]
    z = solve_qp(H, qq, G, h, E, b, options=KERNEL)
    g1 = torch.autograd.grad((z ** 2 * w).sum(), qq, create_graph=True)[0]
    assert torch.equal(g1.detach(), ref) and g1.requires_grad
    with pytest.raises(RuntimeError, match="differentiate twice"):
        g1.sum().backward()


def test_warm_start_and_two_threads_through_the_fused_entry(general_route_off):
    H, q, G, h, E, b = _qp(40, seed=27)
    z0, i0 = solve_qp(H, q, G, h, E, b, return_info=True, options=KERNEL)
    z1, i1 = solve_qp(H, q, G, h, E, b, warm_start=i0.active, return_info=True, options=KERNEL)
    assert bool((i1.iterations < i0.iterations).all()) and float((z1 - z0).abs().max()) <= 1e-12
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(5), dtype=f64)
    grads = []
    for t in (1, 2):
        qx = q.clone().requires_grad_()
        (solve_qp(H, qx, G, h, E, b, options=KERNEL.replace(threads=t)) * w).sum().backward()
        grads.append(qx.grad)
    assert torch.equal(grads[0], grads[1])


def test_declines_where_the_general_route_decides():
    H, q, G, h, E, b = _qp(5, seed=28)
    assert taken(H, q, G, h, E, b, options=KERNEL)
    # NaN or inf in a right-hand side: the general route's error, naming it
    hn = h.clone()
    hn[2, 3] = float("inf")
    assert not taken(H, q, G, hn, E, b, options=KERNEL)
    with pytest.raises(NonFiniteError, match=r"h: contains NaN or inf"):
        solve_qp(H, q, G, hn, E, b, options=KERNEL)
    # an infeasible member the kernel certifies (`_dual_cert`): the entry keeps the call, the member
    # PRIMAL_INFEASIBLE with a zero gradient, as the general route leaves it
    Gi = torch.cat([G, -G[:1]])
    hi = torch.cat([h, torch.full((5, 1), 1e3, dtype=f64)], 1)
    hi[3, -1] = -hi[3, 0] - 1.0
    assert taken(H, q, Gi, hi, E, b, options=KERNEL)
    out = []
    for call in (solve_qp, _general):
        qx, hx = q.clone().requires_grad_(), hi.clone().requires_grad_()
        z, info = call(H, qx, Gi, hx, E, b, return_info=True, options=KERNEL)
        assert info.status.tolist() == [SOLVED] * 3 + [PRIMAL_INFEASIBLE, SOLVED] and not bool(info.fallback.any())
        (z * (1 + torch.arange(5.0, dtype=f64))[:, None]).sum().backward()
        assert float(qx.grad[3].abs().max()) == 0.0 and float(hx.grad[3].abs().max()) == 0.0
        out.append((z.detach(), info.lam, qx.grad, hx.grad))
    for a, c in zip(*out):
        assert torch.allclose(a, c, rtol=0, atol=1e-12)
    # an ill-conditioned H with equalities: `_refine` polishes it on the general route
    ev, V = torch.linalg.eigh(H)
    Hc = V @ torch.diag(torch.logspace(-3, 3, H.shape[0], dtype=f64)) @ V.T
    Hc = 0.5 * (Hc + Hc.T)
    assert not taken(Hc, q, G, h, E, b, options=KERNEL)
    assert taken(Hc, q, G, h, None, None, options=KERNEL)  # without equalities no refinement
    # an E the layer eliminates through variables no inequality touches
    Gz = G.clone()
    Gz[:, 0] = 0.0
    Ez = torch.zeros(1, G.shape[1], dtype=f64)
    Ez[0, 0] = 1.0
    assert not taken(H, q, Gz, h, Ez, b[:, :1], options=KERNEL)
    assert solve_qp(H, q, Gz, h, Ez, b[:, :1], return_info=True, options=KERNEL)[1].path.startswith("eliminated/")
    # bound-only G without E is a bound path's; kernels off is the torch path's
    n = H.shape[0]
    Gb = torch.cat([torch.eye(n, dtype=f64), -torch.eye(n, dtype=f64)])
    assert not _fast_dual.solve(H, q, Gb, torch.ones(2 * n, dtype=f64), None, None, None, KERNEL, False)
    assert not taken(H, q, G, h, E, b, options=SolverOptions(kernel=False))


def test_no_state_is_kept_after_backward():
    H, q, G, h, E, b = _qp(8, seed=29)
    gc.collect()
    before = sum(1 for o in gc.get_objects() if isinstance(o, _fast_dual._DualState))
    for _ in range(3):
        qx = q.clone().requires_grad_()
        solve_qp(H, qx, G, h, E, b, options=KERNEL).sum().backward()
    del qx
    gc.collect()
    assert sum(1 for o in gc.get_objects() if isinstance(o, _fast_dual._DualState)) == before


@pytest.mark.parametrize("threads", [1, 2])
def test_a_batch_with_an_unverified_member_is_handed_over_with_one_kernel_pass(monkeypatch, threads):
    H, q, G, h, E, b = _qp(6, seed=30)
    G = torch.cat([G, -G[:1]])
    h = torch.cat([h, torch.full((6, 1), 1e3, dtype=f64)], 1)
    # member 4 infeasible by 1e-8: within the margin of the kernel's certificate (10 tol times the
    # member's scale, `_dual_cert`), so not verified there; the torch path flags it
    h[4, -1] = -h[4, 0] - 1e-8
    opts = KERNEL.replace(threads=threads)
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(6), dtype=f64)
    out = []
    for call in (solve_qp, _general):
        calls = []
        real = _dual.kernel_solve
        monkeypatch.setattr(_dual, "kernel_solve", lambda *a, real=real: calls.append(1) or real(*a))
        qx, hx = q.clone().requires_grad_(), h.clone().requires_grad_()
        z, info = call(H, qx, G, hx, E, b, return_info=True, options=opts)
        (z * w).sum().backward()
        monkeypatch.setattr(_dual, "kernel_solve", real)
        assert len(calls) == 1  # the fused entry's pass is the general route's: not run twice
        assert info.path == "dual-kernel" and int(info.status[4]) == PRIMAL_INFEASIBLE
        assert bool(info.fallback[4]) and int(info.fallback.sum()) == 1
        out.append([z.detach(), info.status, info.iterations, info.lam, info.active, qx.grad, hx.grad])
    for a, c in zip(*out):
        assert torch.equal(a, c)
    ok = [0, 1, 2, 3, 5]
    zr, _ = batch_reference(H, q[ok], G, h[ok], E, b[ok])
    assert float((out[0][0][ok] - zr).abs().max()) <= 1e-9
    assert float(out[0][5][4].abs().max()) == 0.0  # the infeasible member: a zero gradient


def test_an_eliminated_call_and_its_reduced_solve_keep_their_factors(monkeypatch):
    # the layer eliminates E through the variables G leaves untouched and solves the reduced QP
    # through solve_qp again: the outer decision (decline) must not evict the inner factor
    H, q, G, h, E, b = _qp(5, n=6, m=9, p=2, seed=31)
    G = G.clone()
    G[:, :2] = 0.0
    zf = b @ torch.linalg.pinv(E).T  # E zf = b: h from a point that satisfies the equalities
    h = zf @ G.T + torch.rand(h.shape, generator=torch.Generator().manual_seed(3), dtype=f64) * (h > h.median())
    builds = []
    real = _dual._Factor.__init__
    monkeypatch.setattr(_dual._Factor, "__init__", lambda self, *a, **k: builds.append(1) or real(self, *a, **k))
    for _ in range(5):
        z, info = solve_qp(H, q, G, h, E, b, return_info=True, options=KERNEL)
    assert info.path == "eliminated/dual-kernel" and len(builds) == 1
    zr, _ = batch_reference(H, q, G, h, E, b)
    assert float((z - zr).abs().max()) <= 1e-9


def test_a_factor_does_not_alias_the_callers_matrices():
    # the factor memoized by the values of A must not see A's later in-place changes: the next call
    # with an equal-valued B verifies against B's values (every member solved by the kernel)
    H, q, G, h, E, b = _qp(6, seed=32)
    A, B = H.clone(), H.clone()
    z0, i0 = solve_qp(A, q, G, h, E, b, return_info=True, options=KERNEL)
    A.mul_(100.0)
    z1, i1 = solve_qp(B, q, G, h, E, b, return_info=True, options=KERNEL)
    assert not bool(i1.fallback.any()) and torch.equal(i1.iterations, i0.iterations)
    assert torch.equal(z1, z0)
