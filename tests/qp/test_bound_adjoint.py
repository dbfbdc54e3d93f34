"""The bound kernel's compiled adjoint (`_bound_batch`) against the torch path's adjoint, finite
differences and gradcheck; and the same bits for every thread count."""

import pytest
import torch

from e2eqp_cli.qp import SOLVED, SolverOptions, solve_qp

f64 = torch.float64
KERNEL, TORCH = SolverOptions(kernel=True), SolverOptions(kernel=False)


def _planted(M, n, seed, weak=True, narrow=True):
    """Dense PD H (shared), a box per member (scaled rows) and q planted so that z* has variables on their
    lower and upper bounds (λ > 0), free ones, and (weak) some on a bound with λ = 0 (weakly
    active: the adjoint refactors them in); member 0 gets (narrow) a box 1e-12 wide on z_0."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(n, n, generator=g, dtype=f64)
    H = A @ A.T / n + 0.1 * torch.eye(n, dtype=f64)
    lo = -0.2 - torch.rand(M, n, generator=g, dtype=f64)
    hi = 0.2 + torch.rand(M, n, generator=g, dtype=f64)
    kind = torch.randint(0, 5 if weak else 3, (M, n), generator=g)  # 0 free, 1 lo, 2 hi, 3/4 weak
    zs = lo + (hi - lo) * (0.1 + 0.8 * torch.rand(M, n, generator=g, dtype=f64))
    zs = torch.where((kind == 1) | (kind == 3), lo, torch.where((kind == 2) | (kind == 4), hi, zs))
    lam = 0.5 + torch.rand(M, n, generator=g, dtype=f64)
    mu = torch.where(kind == 1, lam, torch.where(kind == 2, -lam, torch.zeros_like(lam)))  # Hz + q = μ
    if narrow:
        lo[0, 0], hi[0, 0], zs[0, 0], mu[0, 0] = 0.0, 1e-12, 0.0, 2.0  # rests on the lower bound
    q = mu - zs @ H
    su, sl = 0.5 + torch.rand(n, generator=g, dtype=f64), 0.5 + torch.rand(n, generator=g, dtype=f64)
    G = torch.cat([torch.diag(su), -torch.diag(sl)])  # rows c_j e_iᵀ with c_j ≠ ±1
    return H, q, G, torch.cat([hi * su, -lo * sl], 1), kind


def _grads(H, q, G, h, w, opts):
    Hp, qp, hp = (x.clone().requires_grad_() for x in (H, q, h))
    z, info = solve_qp(0.5 * (Hp + Hp.T), qp, G, hp, return_info=True, options=opts)
    (z * w).sum().backward()
    return z.detach(), info, (Hp.grad, qp.grad, hp.grad)


@pytest.mark.parametrize("n,M", [(3, 17), (8, 40), (20, 64), (33, 24)])
def test_compiled_adjoint_equals_the_torch_adjoint(n, M):
    H, q, G, h, kind = _planted(M, n, seed=n)
    w = torch.randn(M, n, generator=torch.Generator().manual_seed(1), dtype=f64)
    zk, ik, gk = _grads(H, q, G, h, w, KERNEL)
    zt, it, gt = _grads(H, q, G, h, w, TORCH)
    assert ik.path == "bounds-kernel" and it.path == "bounds-torch"
    assert (ik.status == SOLVED).all() and (it.status == SOLVED).all()
    # the fixture: both sides strongly active, free variables, weakly active rows, a narrow box
    assert bool(ik.active[:, :n].any()) and bool(ik.active[:, n:].any()) and bool((~ik.active).any())
    weak = ik.active & (ik.lam == 0)
    assert bool(weak.any()) and bool(ik.active[0, 0]) and bool(ik.active[0, n])
    assert torch.equal(ik.active, it.active)
    for a, b in zip(gk, gt):
        assert float((a - b).abs().max()) <= 1e-10 * (1 + float(b.abs().max()))


@pytest.mark.parametrize("n", [5, 14])
def test_compiled_adjoint_against_finite_differences(n):
    # no weakly active rows (the derivative is classical), both bounds strongly active
    H, q, G, h, _ = _planted(12, n, seed=100 + n, weak=False, narrow=False)
    w = torch.randn(12, n, generator=torch.Generator().manual_seed(2), dtype=f64)
    _, info, (gH, gq, gh) = _grads(H, q, G, h, w, KERNEL)
    assert info.path == "bounds-kernel" and (info.lam[info.active] > 0.1).all()
    g = torch.Generator().manual_seed(3)
    f = lambda H_, q_, h_: float((solve_qp(H_, q_, G, h_, options=KERNEL) * w).sum())
    eps = 1e-6
    for grad, which in ((gq, 1), (gh, 2), (gH, 0)):
        base = [H, q, h]
        D = torch.randn(base[which].shape, generator=g, dtype=f64)
        if which == 0:
            D = 0.5 * (D + D.T)
        up, dn = list(base), list(base)
        up[which], dn[which] = base[which] + eps * D, base[which] - eps * D
        fd = (f(*up) - f(*dn)) / (2 * eps)
        assert abs(float((grad * D).sum()) - fd) <= 1e-7 * (1 + abs(fd))


def test_compiled_adjoint_gradcheck():
    H, q, G, h, _ = _planted(4, 6, seed=7, weak=False, narrow=False)
    _, info = solve_qp(H, q, G, h, return_info=True, options=KERNEL)
    assert info.path == "bounds-kernel" and info.active.any(1).all() and (~info.active).any(1).all()
    f = lambda q_, h_: solve_qp(H, q_, G, h_, options=KERNEL)
    assert torch.autograd.gradcheck(f, (q.clone().requires_grad_(), h.clone().requires_grad_()),
                                    eps=1e-6, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_two_threads_give_the_same_bits(dtype):
    H, q, G, h, _ = (x.to(dtype) if torch.is_tensor(x) and x.is_floating_point() else x
                     for x in _planted(301, 12, seed=5))
    w = torch.randn(301, 12, generator=torch.Generator().manual_seed(4), dtype=dtype)
    out = {}
    for t in (1, 2, 3):
        z, info, grads = _grads(H, q, G, h, w, SolverOptions(threads=t))
        assert info.path == "bounds-kernel"
        out[t] = (z, info.lam, info.active, info.iterations, info.status) + grads
    for t in (2, 3):
        assert all(torch.equal(a, b) for a, b in zip(out[1], out[t]))


def test_failed_members_keep_a_zero_gradient_in_the_compiled_adjoint():
    # member 1's box is empty: flagged, handed to the general path, zero gradient; the others'
    # gradients are those of the torch path
    H, q, G, h, _ = _planted(6, 7, seed=11, narrow=False)
    h = h.clone()
    h[1, 2], h[1, 7 + 2] = -1.0, -1.0  # z_2 ≤ −1 and z_2 ≥ 1
    w = torch.randn(6, 7, generator=torch.Generator().manual_seed(5), dtype=f64)
    _, ik, gk = _grads(H, q, G, h, w, KERNEL)
    _, it, gt = _grads(H, q, G, h, w, TORCH)
    assert ik.status[1] != SOLVED and bool(ik.fallback[1]) and (ik.status[[0, 2, 3, 4, 5]] == SOLVED).all()
    assert float(gk[1][1].abs().max()) == 0.0 and float(gk[2][1].abs().max()) == 0.0
    for a, b in zip(gk, gt):
        assert float((a - b).abs().max()) <= 1e-10 * (1 + float(b.abs().max()))


@pytest.mark.parametrize("threads", [1, 2])
def test_a_failed_refactor_is_tried_again_by_a_second_backward(threads):
    # the compiled adjoint on its own arrays: the forward kept the factor of "every variable
    # held" (kk = 0); the active rows free z_2, and H_22 = −1 has no Cholesky factor, so the
    # member is not ok. A second backward (retain_graph) must see that again, not reuse the
    # failed factor as if it were the kept one
    import numpy as np

    from e2eqp_cli.qp import _bound_batch, _fast_batch
    from e2eqp_cli.qp._threads import launch

    M, n = 4, 3
    H = np.diag([1.0, 1.0, -1.0])
    col, coef = np.arange(n), np.ones(n)
    active = np.tile(np.array([True, True, False]), (M, 1))
    lam, g = np.ones((M, n)), np.arange(1.0, 1.0 + M * n).reshape(M, n)
    held, useA, kk = np.ones((M, n), np.bool_), np.zeros(M, np.bool_), np.zeros(M, np.int64)
    idx, L = np.zeros((M, n), np.int64), np.zeros((M, n, n))
    state = (H, H.copy(), held, useA, kk, idx, L, active, lam, col, coef, g)
    for call in range(2):
        if threads == 1:
            _, _, ok, bad = _fast_batch.adjoint_batch(*state)
        else:
            ok = np.empty(M, np.bool_)
            launch(_bound_batch.adjoint_parallel, state + (np.empty((M, n)), np.empty((M, n)), ok),
                   threads, M)
            bad = int((~ok).sum())
        assert not ok.any() and bad == M, f"backward {call + 1}: a failed factor reported ok"
