"""The compiled dual path's bound-QP dual (m ≤ n − p rows, `_dual_bound`) against Clarabel, the
exact implicit gradient, gradcheck and the Goldfarb–Idnani kernel it stands in for."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from reference import batch_reference
from test_dual import _exact_grad, _qp

import e2eqp_cli.qp._dual as _dual
import e2eqp_cli.qp._dual_bound as _dual_bound
from e2eqp_cli.qp import SOLVED, SolverOptions, solve_qp

f64 = torch.float64
OPTS = SolverOptions(kernel=True, threads=1)


def _spy(monkeypatch):
    """The batch sizes of the calls the bound-QP dual answered (not None)."""
    assert _dual.ready()  # its smoke test (one member) before the spy
    calls = []
    real = _dual_bound.solve
    monkeypatch.setattr(_dual_bound, "solve", lambda *a: (lambda r: calls.append(a[4].shape[0] if r else -1) or r)(real(*a)))
    return calls


def _run(args, opts=OPTS, w=None, enabled=True, warm=None):
    """z, info and the gradients of wᵀz in every tensor of args (all leaves), with the bound-QP
    dual on (`enabled`) or off."""
    opts = opts.replace(dual_bound=enabled)
    xs = [x.clone().requires_grad_() for x in args]
    z, info = solve_qp(*xs, return_info=True, options=opts, warm_start=warm)
    w = torch.ones_like(z) if w is None else w
    (z * w).sum().backward()
    return z.detach(), info, [x.grad for x in xs]


@pytest.mark.parametrize("n,m,p", [(12, 6, 3), (10, 7, 0), (16, 16, 0)])
def test_exact_solution_and_gradients_against_clarabel(monkeypatch, n, m, p):
    calls = _spy(monkeypatch)
    H, q, G, h, E, b = _qp(10, n=n, m=m, p=p, seed=5)
    if not p:
        E = b = None
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(6), dtype=f64)
    z, info, grads = _run((H, q, G, h, E, b) if p else (H, q, G, h), w=w)
    assert calls == [10] and (info.status == SOLVED).all() and info.path == "dual-kernel"
    assert info.active.any(1).any() and (~info.active).any(1).all()
    zr, _ = batch_reference(H, q, G, h, E, b)
    assert float(((z - zr).abs().amax(1) / (1 + zr.abs().amax(1))).max()) <= 1e-10
    gq, gh = grads[1], grads[3]
    for i in range(10):
        ref = _exact_grad(*(None if x is None else x.numpy() for x in (H, q[i], G, h[i], E, None if b is None else b[i])),
                          w[i].numpy())
        got = (gq[i], gh[i]) + ((grads[5][i],) if p else ())
        for a, r in zip(got, ref):
            assert float((a - torch.as_tensor(r)).abs().max()) <= 1e-8 * (1 + float(np.abs(r).max()))


def test_gradcheck_in_every_input(monkeypatch):
    calls = _spy(monkeypatch)
    H, q, G, h, E, b = _qp(3, n=7, m=4, p=2, seed=7)
    args = [x.clone().requires_grad_() for x in (H, q, G, h, E, b)]

    def f(H, q, G, h, E, b):
        return solve_qp(0.5 * (H + H.T), q, G, h, E, b, options=OPTS)

    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-6, rtol=1e-5)
    assert calls and all(c == 3 for c in calls)


def test_same_answer_and_gradients_as_goldfarb_idnani_also_with_a_weakly_active_row(monkeypatch):
    H, q, G, h, E, b = _qp(8, n=12, m=6, p=3, seed=8)
    z, info = solve_qp(H, q, G, h, E, b, return_info=True, options=OPTS)
    i, j = next((i, j) for i in range(8) for j in range(6) if not info.active[i, j])
    h = h.clone()
    h[i, j] = G[j] @ z[i]  # row j of member i now holds with λ = 0: weakly active
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(9), dtype=f64)
    calls = _spy(monkeypatch)
    # warm-started from the set without row j, the dual holds λ_j = 0 (its slack, the dual's
    # multiplier, is 0 ≥ 0): the adjoint must still hold the row at equality, as the layer does
    opts = SolverOptions(kernel=True, threads=1)
    zd, infd, gd = _run((H, q, G, h, E, b), opts, w, True, warm=info.active)
    zg, infg, gg = _run((H, q, G, h, E, b), opts, w, False, warm=info.active)
    assert calls == [8]  # the second call took the Goldfarb–Idnani kernel
    assert bool(infd.active[i, j]) and torch.equal(infd.active, infg.active)
    for a, c in [(zd, zg), (infd.lam, infg.lam), (infd.nu, infg.nu)] + list(zip(gd, gg)):
        assert float((a - c).abs().max()) <= 1e-10 * (1 + float(c.abs().max()))


def test_rows_of_very_different_scales(monkeypatch):
    """Rows scaled by 1e-3 … 1e3 (cond(C Cᵀ) ~ 1e12): the rows are normalized first, so the dual is
    still taken, and it agrees with Goldfarb–Idnani."""
    H, q, G, h, E, b = _qp(12, n=12, m=6, p=3, seed=14)
    sc = torch.logspace(-3, 3, 6, dtype=f64)
    G, h = G * sc[:, None], h * sc
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(15), dtype=f64)
    calls = _spy(monkeypatch)
    zd, infd, gd = _run((H, q, G, h, E, b), w=w, enabled=True)
    zg, infg, gg = _run((H, q, G, h, E, b), w=w, enabled=False)
    assert calls == [12] and torch.equal(infd.active, infg.active) and infd.active.any()
    for a, c in [(zd, zg), (infd.lam, infg.lam), (infd.nu, infg.nu)] + list(zip(gd, gg)):
        assert float((a - c).abs().max()) <= 1e-9 * (1 + float(c.abs().max()))


@pytest.mark.parametrize("warm", [True, False])
def test_a_loose_big_m_row_does_not_loosen_the_other_rows(warm):
    """One inactive row with h = 1e13 (a big-M bound) scales the dual's linear term, and the bound
    kernel's margins with it; the per-row check sends such a member to Goldfarb–Idnani instead of
    accepting a row violated by 0.05 (found in review; the batch-wide relative residual is 5e-15)."""
    H = torch.eye(4, dtype=f64)
    G = torch.tensor([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 1.0, 1.0]], dtype=f64)
    q = -torch.ones(1, 4, dtype=f64)  # the unconstrained minimizer (1, 1, 1, 1)
    h = torch.tensor([[0.0, 5.0, 0.95, 1e13]], dtype=f64)  # rows 0 and 2 bind, row 3 is loose
    ws = torch.tensor([[True, False, False, False]]) if warm else None
    z, info = solve_qp(H, q, G, h, return_info=True, warm_start=ws, options=OPTS)
    assert (info.status == SOLVED).all() and float((z @ G.T - h).max()) <= 1e-12
    assert float((z - torch.tensor([[0.0, 1.0, 0.95, 1.0]], dtype=f64)).abs().max()) <= 1e-12


def test_threads_and_float32(monkeypatch):
    calls = _spy(monkeypatch)
    H, q, G, h, E, b = _qp(64, n=12, m=6, p=3, seed=10)
    z1, i1, g1 = _run((H, q, G, h, E, b))
    z2, i2, g2 = _run((H, q, G, h, E, b), opts=SolverOptions(kernel=True, threads=2))
    assert calls == [64, 64]
    assert torch.equal(z1, z2) and torch.equal(i1.lam, i2.lam) and all(torch.equal(a, c) for a, c in zip(g1, g2))
    z32, i32, g32 = _run(tuple(x.float() for x in (H, q, G, h, E, b)))
    assert calls == [64, 64, 64] and z32.dtype == torch.float32 and (i32.status == SOLVED).all()
    assert float((z32.double() - z1).abs().max()) <= 1e-5 * (1 + float(z1.abs().max()))
    for a, c in zip(g32, g1):
        assert float((a.double() - c).abs().max()) <= 1e-4 * (1 + float(c.abs().max()))


def test_warm_start_from_the_last_active_set(monkeypatch):
    calls = _spy(monkeypatch)
    H, q, G, h, E, b = _qp(16, n=12, m=6, p=3, seed=11)
    z, info = solve_qp(H, q, G, h, E, b, return_info=True, options=OPTS)
    zw, infw = solve_qp(H, q, G, h, E, b, return_info=True, options=OPTS, warm_start=info.active)
    assert calls == [16, 16] and torch.equal(infw.active, info.active)
    assert float((zw - z).abs().max()) <= 1e-12 and int(infw.iterations.sum()) <= int(info.iterations.sum())


def test_where_it_does_not_apply_the_goldfarb_idnani_kernel_answers(monkeypatch):
    calls = _spy(monkeypatch)
    # more rows than n − p: D = C Cᵀ is singular, no bound-QP dual
    H, q, G, h, E, b = _qp(6, n=9, m=14, p=2, seed=12)
    assert not _dual._Factor(H, G, E).db.ok
    solve_qp(H, q, G, h, E, b, options=OPTS)
    # nearly dependent rows: cond(D) beyond COND
    G2 = G[:4].clone()
    G2[1] = G2[0] + 1e-5 * G2[1]
    assert not _dual._Factor(H, G2, E).db.ok
    solve_qp(H, q, G2, h[:, :4], E, b, options=OPTS)
    assert calls == []
    # rows of full rank are always feasible, so the dual is never unbounded here; a member the
    # bound kernel does not settle (a limit of one set solve) sends the batch to Goldfarb–Idnani
    # (and on to the torch path where that is limited too), which answers exactly
    H, q, G, h, E, b = _qp(6, n=12, m=6, p=3, seed=13)
    z, info = solve_qp(H, q, G, h, E, b, return_info=True,
                       options=SolverOptions(kernel=True, threads=1, kernel_pdas_iter=0, kernel_steps=1))
    assert calls == [-1] and (info.status == SOLVED).all()
    zr, _ = batch_reference(H, q, G, h, E, b)
    assert float((z - zr).abs().max()) <= 1e-9


def test_random_problems_agree_with_goldfarb_idnani(monkeypatch):
    """Random sizes, sparsity, row scales, curvature, warm starts and thread counts: the bound-QP
    dual and Goldfarb–Idnani give the same z, statuses and gradients in every input."""
    taken = 0
    for seed in range(12):
        g, rng = torch.Generator().manual_seed(seed), np.random.default_rng(seed)
        n = int(rng.integers(3, 16))
        p = int(rng.integers(0, max(1, n // 3)))
        m, M = int(rng.integers(1, n - p + 1)), int(rng.integers(1, 24))
        X = torch.randn(n, n, generator=g, dtype=f64)
        H = X @ X.T / n + float(rng.choice([1e-3, 0.1, 1.0])) * torch.eye(n, dtype=f64)
        G = torch.randn(m, n, generator=g, dtype=f64)
        if seed % 3 == 0:
            G = G * (torch.rand(m, n, generator=g) < 0.4)
            G[G.abs().sum(1) == 0, 0] = 1.0
        if seed % 4 == 1:
            G = G * torch.logspace(-2, 2, m, dtype=f64)[:, None]
        E = torch.randn(p, n, generator=g, dtype=f64) if p else None
        z0 = torch.randn(M, n, generator=g, dtype=f64)
        h = z0 @ G.T + torch.rand(M, m, generator=g, dtype=f64) * (torch.rand(M, m, generator=g) > 0.4)
        q = float(rng.choice([0.1, 3.0, 30.0])) * torch.randn(M, n, generator=g, dtype=f64)
        b = z0 @ E.T if p else None
        w = torch.randn(M, n, generator=g, dtype=f64)
        warm = torch.rand(M, m, generator=g) < 0.3 if seed % 2 else None
        opts = SolverOptions(kernel=True, threads=1 + seed % 2)
        args = (H, q, G, h, E, b) if p else (H, q, G, h)
        calls = _spy(monkeypatch)
        zd, infd, gd = _run(args, opts, w, True, warm=warm)
        zg, infg, gg = _run(args, opts, w, False, warm=warm)
        monkeypatch.undo()
        taken += calls == [M]
        assert torch.equal(infd.status, infg.status), seed
        for a, c in [(zd, zg)] + list(zip(gd, gg)):
            assert float((a - c).abs().max()) <= 1e-8 * (1 + float(c.abs().max())), seed
    assert taken >= 10
