"""The fast entry of `solve_qp` for a shared-H bound batch (`qp/_fast.py`, `qp/_fast_batch.py`):
taken where it applies, exact against Clarabel + KKT and finite differences, the same answers as
the general route, the same bits for every thread count, and whole calls handed to the general
route where a member is not verified or the input is malformed."""

from __future__ import annotations

import pytest
import torch
from reference import batch_reference
from routes import no_route, without

from e2eqp_cli.errors import NonFiniteError, ShapeError
from e2eqp_cli.qp import PRIMAL_INFEASIBLE, SOLVED, SolverOptions, _fast, layer, solve_qp

f64 = torch.float64


def _box_qp(M, n, seed, dt=f64, scale=3.0):
    """A dense PD H, |z| ≤ 1 written as rows ±2·e_i ≤ 2 (scaled rows), q large enough that about
    half of the bounds hold."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(n, n, generator=g, dtype=f64)
    H = A @ A.T / n + 0.5 * torch.eye(n, dtype=f64)
    q = scale * torch.randn(M, n, generator=g, dtype=f64)
    I = torch.eye(n, dtype=f64)
    G = torch.cat([2 * I, -2 * I])
    h = 2 * torch.ones(M, 2 * n, dtype=f64)
    h[:, n:] += torch.rand(M, n, generator=g, dtype=f64)  # lower bounds −1 … −1.5
    return tuple(x.to(dt) for x in (H, q, G, h))


def _general(*args, **kw):
    """The same call through the general route (the fast entry declines)."""
    return without(_fast, *args, **kw)


def test_fast_entry_is_exact_and_matches_finite_differences(general_route_off):
    H, q, G, h = _box_qp(6, 9, 0)
    qq, hh = q.clone().requires_grad_(), h.clone().requires_grad_()
    z, info = solve_qp(H, qq, G, hh, return_info=True)
    assert info.path == "bounds-kernel" and bool((info.status == SOLVED).all())
    assert bool(info.active.any(1).all()) and bool((~info.active[:, :9] & ~info.active[:, 9:]).any(1).all())
    zr, _ = batch_reference(H, q, G, h)
    assert float((z.detach() - zr).abs().max()) <= 1e-10
    w = torch.randn(6, 9, generator=torch.Generator().manual_seed(1), dtype=f64)
    (z * w).sum().backward()
    eps = 1e-6
    for x, grad in ((q, qq.grad), (h, hh.grad)):
        for i, j in ((0, 0), (2, 4), (5, 8), (3, 11), (1, 17)):
            if j >= x.shape[1]:
                continue
            d = torch.zeros_like(x)
            d[i, j] = eps
            args = lambda s: (H, q + s * d, G, h) if x is q else (H, q, G, h + s * d)
            fd = float(((batch_reference(*args(1))[0] - batch_reference(*args(-1))[0])[i] * w[i]).sum()) / (2 * eps)
            assert abs(float(grad[i, j]) - fd) <= 1e-7


def test_fast_entry_gradcheck_in_H_q_G_h(monkeypatch):
    H, q, G, h = _box_qp(3, 5, 2, scale=2.0)
    with monkeypatch.context() as mp:  # the unperturbed call takes the fast entry
        mp.setattr(layer, "validate", no_route)
        _, info = solve_qp(H, q, G, h, return_info=True)
    assert bool(info.active.any()) and bool((~info.active).any())
    # (gradcheck's perturbations of G's zero entries leave the bound structure: those calls take
    # the general route, the analytic gradient is the fast entry's)

    def f(H_, q_, G_, h_):
        return solve_qp(0.5 * (H_ + H_.T), q_, G_, h_)

    ins = tuple(x.clone().requires_grad_() for x in (H, q, G, h))
    assert torch.autograd.gradcheck(f, ins, eps=1e-6, atol=1e-7)


def test_fast_entry_agrees_with_the_general_route():
    H, q, G, h = _box_qp(40, 12, 3)
    for shared_h in (False, True):
        hx = h[0].clone() if shared_h else h
        out = []
        for solve in (solve_qp, _general):
            leaves = [x.clone().requires_grad_() for x in (H, q, G, hx)]
            z, info = solve(*leaves, return_info=True)
            (z * torch.arange(12, dtype=f64)).sum().backward()
            out.append((z.detach(), info, [x.grad for x in leaves]))
        (za, ia, ga), (zb, ib, gb) = out
        assert float((za - zb).abs().max()) <= 1e-13
        assert torch.equal(ia.active, ib.active) and torch.equal(ia.status, ib.status)
        assert float((ia.lam - ib.lam).abs().max()) <= 1e-12
        for a, b in zip(ga, gb):
            assert a.shape == b.shape and float((a - b).abs().max()) <= 1e-11


@pytest.mark.parametrize("dt", [torch.float64, torch.float32])
@pytest.mark.parametrize("diagonal", [False, True])
def test_fast_entry_same_bits_for_every_thread_count(dt, diagonal, general_route_off):
    H, q, G, h = _box_qp(301, 10, 4, dt=dt)
    if diagonal:  # the compiled clamp, split over threads too
        H = torch.diag(torch.diagonal(H))
    res = []
    for th in (1, 2, 3):
        qq, hh = q.clone().requires_grad_(), h.clone().requires_grad_()
        z, info = solve_qp(H, qq, G, hh, return_info=True, options=SolverOptions(threads=th))
        (z * z).sum().backward()
        res.append((z.detach(), info.lam, info.active, info.iterations, qq.grad, hh.grad))
    for other in res[1:]:
        assert all(torch.equal(a, b) for a, b in zip(res[0], other))


def test_fast_entry_float32_accuracy(general_route_off):
    H, q, G, h = _box_qp(64, 10, 5)
    z32 = solve_qp(*(x.float() for x in (H, q, G, h)))
    zr, _ = batch_reference(*(x.float().double() for x in (H, q, G, h)))
    assert z32.dtype == torch.float32 and float((z32.double() - zr).abs().max()) <= 1e-5


def test_warm_start_gives_the_same_answer(general_route_off):
    H, q, G, h = _box_qp(20, 8, 6)
    _, info = solve_qp(H, q, G, h, return_info=True)
    warm = info.active.clone()
    warm[::2] = ~warm[::2]  # half of the guesses wrong
    z, iw = solve_qp(H, q * 1.05, G, h, warm_start=warm, return_info=True)
    zr, _ = batch_reference(H, q * 1.05, G, h)
    assert float((z - zr).abs().max()) <= 1e-10 and bool((iw.status == SOLVED).all())


def test_an_unverified_member_hands_the_call_to_the_general_route():
    H, q, G, h = _box_qp(4, 6, 7)
    h = h.clone()
    h[2, 0], h[2, 6] = -2.0, -2.0  # member 2: z_0 ≤ −1 and z_0 ≥ 1, an empty box
    z, info = solve_qp(H, q, G, h, return_info=True)
    assert int(info.status[2]) != SOLVED and bool(info.fallback[2]) and not bool(info.fallback[[0, 1, 3]].any())
    zr, _ = batch_reference(H, q[[0, 1, 3]], G, h[[0, 1, 3]])
    assert float((z[[0, 1, 3]] - zr).abs().max()) <= 1e-10


def test_malformed_input_still_raises_the_general_routes_errors():
    H, q, G, h = _box_qp(3, 4, 8)
    bad = q.clone()
    bad[1, 2] = float("nan")
    with pytest.raises(NonFiniteError, match="q: contains NaN"):
        solve_qp(H, bad, G, h)
    with pytest.raises(ShapeError, match="warm_start"):
        solve_qp(H, q, G, h, warm_start=torch.zeros(3, 7, dtype=torch.bool))
    Ha = H.clone()
    Ha[0, 1] += 1.0
    with pytest.raises(ValueError, match="symmetric"):
        solve_qp(Ha, q, G, h)


def test_in_place_changes_reach_the_fast_entry():
    # H made diagonal in place: the separable clamp takes the call; G made non-bound in place:
    # the dual path; back to the original values: the fast entry again, exact each time
    H, q, G, h = _box_qp(5, 6, 9)
    H0, G0 = H.clone(), G.clone()
    assert solve_qp(H, q, G, h, return_info=True)[1].path == "bounds-kernel"
    with torch.no_grad():
        H.data.copy_(torch.diag(torch.diagonal(H0)))
    z, info = solve_qp(H, q, G, h, return_info=True)
    assert info.path == "separable"
    assert float((z - batch_reference(H, q, G, h)[0]).abs().max()) <= 1e-10
    H.data.copy_(H0)
    G.data[0, 1] = 0.5
    z, info = solve_qp(H, q, G, h, return_info=True)
    assert info.path != "bounds-kernel"
    assert float((z - batch_reference(H, q, G, h)[0]).abs().max()) <= 1e-9
    G.data.copy_(G0)
    z, info = solve_qp(H, q, G, h, return_info=True)
    assert info.path == "bounds-kernel"
    assert float((z - batch_reference(H, q, G, h)[0]).abs().max()) <= 1e-10


@pytest.mark.parametrize("diagonal", [False, True])
def test_fast_entry_takes_strided_inputs_and_refuses_a_second_derivative(diagonal):
    H, q, G, h = _box_qp(7, 6, 11)
    if diagonal:
        H = torch.diag(torch.diagonal(H))
    w = torch.randn(7, 6, generator=torch.Generator().manual_seed(2), dtype=f64)
    qq, hh = q.clone().requires_grad_(), h.clone().requires_grad_()
    z, info = solve_qp(H, qq, G, hh, return_info=True)
    assert info.path == ("separable" if diagonal else "bounds-kernel")
    gq, gh = torch.autograd.grad((z * w).sum(), (qq, hh))
    # strided views (transposes of contiguous tensors): the same bits through the same entry
    qs, hs = q.T.contiguous().T.requires_grad_(), h.T.contiguous().T.requires_grad_()
    assert not qs.is_contiguous() and not hs.is_contiguous()
    zs, info_s = solve_qp(H, qs, G, hs, return_info=True)
    assert info_s.path == info.path and torch.equal(zs.detach(), z.detach())
    gqs, ghs = torch.autograd.grad((zs * w).sum(), (qs, hs))
    assert torch.equal(gqs, gq) and torch.equal(ghs, gh)
    # create_graph=True: the first derivative is the same; differentiating it again (through a
    # loss whose gradient in z depends on z, so that the backward's input requires grad) raises
    ref = torch.autograd.grad((solve_qp(H, qq, G, hh) ** 2 * w).sum(), qq)[0]
    z2 = solve_qp(H, qq, G, hh)
    g1 = torch.autograd.grad((z2 ** 2 * w).sum(), qq, create_graph=True)[0]
    assert torch.equal(g1.detach(), ref) and g1.requires_grad
    with pytest.raises(RuntimeError, match="differentiate twice"):
        g1.sum().backward()


def _diag_qp(M, n, seed):
    """A positive diagonal H (the clamp), rows 2·e_i ≤ 2 and −e_i ≤ 0.5 (scaled, both sides)."""
    g = torch.Generator().manual_seed(seed)
    H = torch.diag(0.5 + torch.rand(n, generator=g, dtype=f64))
    q = 2 * torch.randn(M, n, generator=g, dtype=f64)
    I = torch.eye(n, dtype=f64)
    h = torch.cat([2 * torch.ones(M, n, dtype=f64), 0.5 * torch.ones(M, n, dtype=f64)], 1)
    return H, q, torch.cat([2 * I, -I]), h


def test_diagonal_H_takes_the_compiled_clamp_exactly(general_route_off):
    H, q, G, h = _diag_qp(30, 7, 10)
    qq, hh = q.clone().requires_grad_(), h.clone().requires_grad_()
    z, info = solve_qp(H, qq, G, hh, return_info=True)
    assert info.path == "separable" and info.fallback is None and bool((info.status == SOLVED).all())
    assert bool(info.active.any()) and bool((~info.active).any())
    assert float((z.detach() - batch_reference(H, q, G, h)[0]).abs().max()) <= 1e-12
    assert float(info.dual_residual.max()) <= 1e-14 and float(info.primal_residual.max()) <= 1e-14
    w = torch.randn(30, 7, generator=torch.Generator().manual_seed(1), dtype=f64)
    (z * w).sum().backward()
    # closed form: dz/dq = −1/d on free variables, 0 on held ones; dz/dh = 1/c on the holding row
    d = torch.diagonal(H)
    held_up, held_lo = info.active[:, :7], info.active[:, 7:]
    free = ~(held_up | held_lo)
    assert torch.allclose(qq.grad, torch.where(free, -w / d, torch.zeros_like(w)), atol=1e-14, rtol=0)
    gh = torch.cat([torch.where(held_up, w / 2, 0.0), torch.where(held_lo, -w, 0.0)], 1)
    assert torch.allclose(hh.grad, gh, atol=1e-14, rtol=0)


def test_diagonal_H_gradcheck_and_the_general_route_agree(monkeypatch):
    H, q, G, h = _diag_qp(4, 5, 11)
    with monkeypatch.context() as mp:
        mp.setattr(layer, "validate", no_route)
        assert solve_qp(H, q, G, h, return_info=True)[1].path == "separable"
    ins = tuple(x.clone().requires_grad_() for x in (q, h))
    assert torch.autograd.gradcheck(lambda q_, h_: solve_qp(H, q_, G, h_), ins, eps=1e-6, atol=1e-8)
    za, ia = solve_qp(H, q, G, h, return_info=True)
    zb, ib = _general(H, q, G, h, return_info=True)
    assert torch.equal(za, zb) and torch.equal(ia.lam, ib.lam) and torch.equal(ia.active, ib.active)


@pytest.mark.parametrize("kernel", [True, False])
def test_a_box_with_equal_bounds_from_scaled_rows_is_not_empty(kernel):
    # s₁z ≤ s₁c and −s₂z ≤ −s₂c: lo = hi = c, but h / coef rounds to hi < lo by an ulp for some
    # (s₁, s₂, c) (found by a fuzz run: PRIMAL_INFEASIBLE with z = c and a zero residual). Within the
    # tolerance the box holds c; one wider than that is empty, as before
    import numpy as np

    rng = np.random.default_rng(0)
    cases = []
    while len(cases) < 4:
        s1, s2, c = rng.uniform(0.5, 2), rng.uniform(0.5, 2), rng.standard_normal()
        if (s1 * c) / s1 < (-s2 * c) / -s2:  # upper below lower after rounding
            cases.append((s1, s2, c))
    G = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]], dtype=f64)
    # G is shared, so each member's scaling is carried into h: hi = (s₁c)/s₁, lo = (s₂c)/s₂ (rounded)
    h = torch.tensor([[(s1 * c) / s1, (-s2 * c) / s2, 10.0] for s1, s2, c in cases], dtype=f64)
    q = torch.tensor([[0.3, -1.0]] * 4, dtype=f64)
    H = torch.diag(torch.tensor([2.0, 1.0], dtype=f64))
    opts = SolverOptions(threads=1, kernel=kernel)
    z, info = solve_qp(H, q, G, h, return_info=True, options=opts)
    assert info.path == "separable" and (info.status == SOLVED).all()
    assert torch.allclose(z[:, 0], torch.tensor([c for *_, c in cases], dtype=f64), rtol=0, atol=1e-15)
    assert float(info.primal_residual.max()) <= 1e-15 and bool((z[:, 1] == 1.0).all())
    h2 = h.clone()
    h2[:, 1] = -h2[:, 0] - 1e-6  # lo above hi by 1e-6, beyond tol (1e-9)
    _, info2 = solve_qp(H, q, G, h2, return_info=True, options=opts)
    assert (info2.status == PRIMAL_INFEASIBLE).all()


def test_diagonal_H_with_an_empty_box_is_flagged_by_the_general_route():
    H, q, G, h = _diag_qp(3, 4, 12)
    h = h.clone()
    h[1, 0], h[1, 4] = -2.0, -1.5  # member 1: z_0 ≤ −1 and z_0 ≥ 1.5
    z, info = solve_qp(H, q, G, h, return_info=True)
    assert int(info.status[1]) == PRIMAL_INFEASIBLE and bool((info.status[[0, 2]] == SOLVED).all())
