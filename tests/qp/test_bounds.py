"""The bound-only fast path (lo ≤ z ≤ hi, dense H): exact reference, gradients, warm starts, fallback."""

import functools
import sys

import pytest
import torch
from reference import batch_reference

import e2eqp_cli.qp._bounds as _bounds
import e2eqp_cli.qp._bounds_kernel as _bounds_kernel
import e2eqp_cli.qp._fast as _fast
from e2eqp_cli.qp import PRIMAL_INFEASIBLE, SOLVED, SolverOptions
from e2eqp_cli.qp import solve_qp as _solve_qp
from e2eqp_cli.qp._bounds import bound_structure
from e2eqp_cli.qp._checks import validate

f64 = torch.float64


def _counted(result, calls):
    """The fast entry's result, counted in `calls` when it took the call (not None)."""
    if result is not None:
        calls.append(1)
    return result

OPTS = SolverOptions()  # bound per test by the `impl` fixture
solve_qp = _solve_qp  # likewise (with options=OPTS)


@pytest.fixture(params=["torch", "kernel"], autouse=True)

def impl(request, monkeypatch):
    """Every test of this module runs on both implementations of the path: the batched torch
    one (the reference, CUDA's) and the compiled CPU kernel (shared H only): `solve_qp` and
    `OPTS` of this module are bound to SolverOptions(kernel=...) for the test."""
    opts = SolverOptions(kernel=request.param == "kernel")
    monkeypatch.setattr(sys.modules[__name__], "OPTS", opts)
    monkeypatch.setattr(sys.modules[__name__], "solve_qp", functools.partial(_solve_qp, options=opts))
    calls = []
    real, fast = _bounds_kernel.bound_kernel, _fast.solve
    monkeypatch.setattr(_bounds_kernel, "bound_kernel", lambda *a: calls.append(1) or real(*a))
    # the fast entry runs the same kernel (`qp/_fast.py`): a call it takes counts as the kernel's
    monkeypatch.setattr(_fast, "solve", lambda *a: _counted(fast(*a), calls))
    yield request.param
    if request.param == "torch":
        assert not calls  # the torch path really ran (tests/qp/test_kernel.py: the kernel does)


def _mpc(M, N=12, seed=0, umax=1.0, scale=2.0, batched_h=False):
    """Condensed double-integrator MPC with |u| ≤ umax: a mix of saturated and free inputs."""
    dt = 0.1
    A = torch.tensor([[1.0, dt], [0.0, 1.0]], dtype=f64)
    B = torch.tensor([[0.5 * dt * dt], [dt]], dtype=f64)
    Phi = torch.cat([torch.linalg.matrix_power(A, k + 1) for k in range(N)], 0)
    Gam = torch.zeros(2 * N, N, dtype=f64)
    for i in range(N):
        for j in range(i + 1):
            Gam[2 * i:2 * i + 2, j:j + 1] = torch.linalg.matrix_power(A, i - j) @ B
    H = 2 * (Gam.T @ Gam + 0.1 * torch.eye(N, dtype=f64))
    H = 0.5 * (H + H.T)
    g = torch.Generator().manual_seed(seed)
    x0 = torch.randn(M, 2, generator=g, dtype=f64) * scale
    q = 2 * x0 @ (Gam.T @ Phi).T
    I = torch.eye(N, dtype=f64)
    G, h = torch.cat([I, -I]), torch.full((2 * N,), umax, dtype=f64)
    if batched_h:
        s = 1 + 0.5 * torch.rand(M, 1, 1, generator=g, dtype=f64)
        H = H * s
    return H, q, G, h


def test_mpc_problem_takes_the_bound_path():
    H, q, G, h = _mpc(4)
    assert bound_structure(validate(H, q, G, h, None, None, None)) is not None


@pytest.mark.parametrize("batched_h", [False, True])
def test_matches_exact_reference_with_active_and_inactive_bounds(batched_h):
    H, q, G, h = _mpc(16, batched_h=batched_h)
    z, info = solve_qp(H, q, G, h, return_info=True)
    assert (info.status == SOLVED).all()
    n_act = info.active.sum(1)
    assert ((n_act > 0) & (n_act < 12)).sum() >= 4  # members with active and inactive bounds
    zr, acts = batch_reference(H, q, G, h)
    assert ((z - zr).norm(dim=1) / (1 + zr.norm(dim=1))).max() <= 1e-10
    for i, a in enumerate(acts):
        assert torch.equal(info.active[i], torch.as_tensor(a))


def test_agrees_with_the_general_path_including_gradients():
    H, q, G, h = _mpc(24, seed=3)
    w = torch.randn(q.shape, dtype=f64, generator=torch.Generator().manual_seed(1))
    out = {}
    for fast in (True, False):
        args = [x.clone().requires_grad_() for x in (H, q, G, h)]
        z, info = _solve_qp(*args, return_info=True, options=OPTS.replace(bounds_fast_path=fast))
        (z * w).sum().backward()
        out[fast] = (z.detach(), info.lam, info.active) + tuple(a.grad for a in args)
    for a, b in zip(out[True], out[False]):
        if a.dtype == torch.bool:
            assert torch.equal(a, b)
        else:
            assert (a - b).abs().max() <= 1e-9 * (1 + b.abs().max())


@pytest.mark.parametrize("wrt", ["H", "q", "G", "h"])
def test_gradcheck(wrt):
    H, q, G, h = _mpc(3, N=6, seed=3, scale=1.0)
    _, info = solve_qp(H, q, G, h, return_info=True)
    assert (info.active.sum(1) > 0).all() and (info.active.sum(1) < 6).all()
    args = dict(H=H, q=q, G=G, h=h)
    x0 = args[wrt].clone().requires_grad_()

    def f(x):
        a = dict(args)
        a[wrt] = 0.5 * (x + x.transpose(-1, -2)) if wrt == "H" else x
        return solve_qp(a["H"], a["q"], a["G"], a["h"])

    assert torch.autograd.gradcheck(f, (x0,), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_gradcheck_batched_h_and_per_member_bounds():
    H, q, G, h = _mpc(3, N=6, seed=4, scale=1.5, batched_h=True)
    h = h.expand(3, -1).clone()
    h[1, :6] = 0.5  # a tighter upper bound for member 1
    Hx, qx, hx = H.clone().requires_grad_(), q.clone().requires_grad_(), h.clone().requires_grad_()
    f = lambda H_, q_, h_: solve_qp(0.5 * (H_ + H_.transpose(-1, -2)), q_, G, h_)
    assert torch.autograd.gradcheck(f, (Hx, qx, hx), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_warm_start_converges_in_one_iteration_and_bad_warm_start_is_verified(impl):
    H, q, G, h = _mpc(32, seed=5)
    # the plain cold start (unconstrained violations, no FISTA steps), which iterates
    z0, info0 = _solve_qp(H, q, G, h, return_info=True, options=OPTS.replace(fista_steps=0))
    z1, info1 = solve_qp(H, q + 1e-10, G, h, warm_start=info0.active, return_info=True)
    assert (info1.iterations == 1).all() and (info0.iterations > 1).any()
    assert (z1 - z0).abs().max() <= 1e-9
    bad = torch.rand(32, 24, generator=torch.Generator().manual_seed(0)) < 0.5
    z2, info2 = solve_qp(H, q, G, h, warm_start=bad, return_info=True)
    assert (info2.status == SOLVED).all() and (z2 - z0).abs().max() <= 1e-9


def test_infeasible_member_falls_back_to_the_general_path():
    H, q, G, h = _mpc(3, N=6, seed=3, scale=1.0)
    h = h.expand(3, -1).clone()
    h[1, 0], h[1, 6] = -1.0, -1.0  # z_0 ≤ −1 and z_0 ≥ 1
    qx, hx = q.clone().requires_grad_(), h.clone().requires_grad_()
    z, info = solve_qp(H, qx, G, hx, return_info=True)
    assert info.status.tolist() == [SOLVED, PRIMAL_INFEASIBLE, SOLVED]
    zr, _ = batch_reference(H, q[[0, 2]], G, h[[0, 2]])
    assert (z[[0, 2]] - zr).abs().max() <= 1e-10
    z.sum().backward()
    assert (qx.grad[1] == 0).all() and qx.grad[0].abs().sum() > 0


def test_weakly_active_bound_is_held_in_the_gradient():
    # unconstrained optimum exactly on the bound z_0 = 1: weakly active, held (torch's convention)
    H = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=f64)
    zstar = torch.tensor([[1.0, -0.3]], dtype=f64)
    q = (-(zstar @ H)).requires_grad_()
    G = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=f64)
    h = torch.tensor([1.0, 1.0], dtype=f64)
    z, info = solve_qp(H, q, G, h, return_info=True)
    assert bool(info.active[0, 0]) and (z - zstar).abs().max() <= 1e-12
    z[0, 0].backward()
    assert q.grad.abs().max() == 0


def test_memoized_factor_follows_in_place_changes_and_new_tensors():
    # the shared factor of H (and the checks of H, G) are reused only for the same, unmodified tensor
    H, q, G, h = _mpc(8, seed=7)
    H = H.clone()
    z1 = solve_qp(H, q, G, h)
    H.mul_(2.0)  # in place: a new version
    z2 = solve_qp(H, q, G, h)
    zr, _ = batch_reference(H, q, G, h)
    assert (z2 - zr).abs().max() <= 1e-10 and (z2 - z1).abs().max() > 1e-3
    H2 = H.clone() * 0.5  # a different tensor, same shape
    zr2, _ = batch_reference(H2, q, G, h)
    assert (solve_qp(H2, q, G, h) - zr2).abs().max() <= 1e-10
    H2[0, 1] = float("nan")
    with pytest.raises(ValueError, match="H"):
        solve_qp(H2, q, G, h)


def test_cold_start_needs_one_round_and_gradients_through_a_reused_h(impl):
    H, q, G, h = _mpc(32, seed=5)
    _, info = solve_qp(H, q, G, h, return_info=True)
    # torch: FISTA's guess needs one round; the kernel starts from the clamp and iterates
    assert (info.status == SOLVED).all()
    assert info.iterations.float().mean() <= (1.5 if impl == "torch" else 4.0)
    # a learnable H used in several calls (a rollout): every call's gradient reaches it
    Hp = H.clone().requires_grad_()
    Hs = 1.0 * Hp
    w = torch.randn(q.shape, dtype=f64, generator=torch.Generator().manual_seed(4))
    loss = sum((solve_qp(Hs, q * s, G, h) * w).sum() for s in (1.0, 0.5, 0.25))
    (g,) = torch.autograd.grad(loss, Hp)
    with torch.no_grad():
        eps, D = 1e-6, torch.randn(H.shape, dtype=f64, generator=torch.Generator().manual_seed(5))
        D = 0.5 * (D + D.T)
        f = lambda A: sum((solve_qp(A, q * s, G, h) * w).sum() for s in (1.0, 0.5, 0.25))
        fd = (f(H + eps * D) - f(H - eps * D)) / (2 * eps)
    assert abs(float((g * D).sum()) - float(fd)) <= 1e-6 * (1 + abs(float(fd)))


def test_exact_warm_start_skips_fista_and_a_rebuilt_equal_h_reuses_the_factor(monkeypatch, impl):
    # a warm start equal to the answer's active set: one exact step, no FISTA, same answer
    H, q, G, h = _mpc(16, seed=11)
    z0, info0 = solve_qp(H, q, G, h, return_info=True)
    calls = []
    real = _bounds._cold_start
    monkeypatch.setattr(_bounds, "_cold_start", lambda *a: calls.append(1) or real(*a))
    H2 = H.clone()  # the same values in a new tensor (a policy rebuilding H every step)
    z1, info1 = solve_qp(H2, q, G, h, warm_start=info0.active, return_info=True)
    assert not calls and (info1.status == SOLVED).all() and (info1.iterations == 1).all()
    assert (z1 - z0).abs().max() <= 1e-12
    # a wrong warm guess still goes through FISTA and is verified
    z2, info2 = solve_qp(H2, q * 3.0, G, h, warm_start=info0.active, return_info=True)
    zr, _ = batch_reference(H2, q * 3.0, G, h)
    assert (info2.status == SOLVED).all() and (z2 - zr).abs().max() <= 1e-10


def test_memoized_boxes_follow_new_bounds():
    # the boxes derived from h are reused only for equal values of h
    H, q, G, h = _mpc(8, seed=13)
    h = h.clone()
    z1 = solve_qp(H, q, G, h)
    h.mul_(0.5)  # in place
    zr, _ = batch_reference(H, q, G, h)
    z2 = solve_qp(H, q, G, h)
    assert (z2 - zr).abs().max() <= 1e-10 and (z2 - z1).abs().max() > 1e-6
    h3 = h * 2.0  # a new tensor with the first values
    assert (solve_qp(H, q, G, h3) - z1).abs().max() <= 1e-12


def test_compaction_on_the_last_iteration(impl):
    # the torch loop compacts finished members away; when that happened on its last allowed
    # iteration, the remaining members' solve no longer lined up (a shape-mismatch crash).
    # cond(H) = 1e6 with many boxes of width ~1e-15 (the recipe that hit it)
    g = torch.Generator().manual_seed(9)
    n, M = 10, 32
    U, _ = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=f64))
    H = U @ torch.diag(torch.logspace(0, 6, n, dtype=f64)) @ U.T
    H = 0.5 * (H + H.T)
    I = torch.eye(n, dtype=f64)
    G = torch.cat([I, -I])
    c = 0.5 * torch.randn(M, n, generator=g, dtype=f64)
    narrow = torch.rand(M, n, generator=g, dtype=f64) < 0.4
    wd = torch.where(narrow, 1e-15 * (1 + c.abs()), torch.ones(M, n, dtype=f64))
    h = torch.cat([c + wd, -c], 1)
    q = 1e3 * torch.randn(M, n, generator=g, dtype=f64)
    z, info = solve_qp(H, q, G, h, return_info=True)
    assert (info.status == SOLVED).all()
    lo, hi = c, c + wd
    assert bool(((z >= lo - 1e-9) & (z <= hi + 1e-9)).all())
    assert float(info.dual_residual.max()) <= 1e-9
