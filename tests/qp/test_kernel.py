"""The compiled bound-path kernel against the torch path (member by member) and the exact reference."""

import functools
import sys

import pytest
import torch
from reference import batch_reference

import e2eqp_cli.qp._bounds_kernel as _bounds_kernel
import e2eqp_cli.qp._fast as _fast
from e2eqp_cli.qp import SOLVED, SolverOptions
from e2eqp_cli.qp import solve_qp as _solve_qp

solve_qp = _solve_qp  # rebound per test to SolverOptions(kernel=...) by `_use_kernel`



def _use_kernel(monkeypatch, on: bool):
    """This module's `solve_qp` with SolverOptions(kernel=on) (kernel vs torch bound path)."""
    monkeypatch.setattr(sys.modules[__name__], "solve_qp",
                        functools.partial(_solve_qp, options=SolverOptions(kernel=on)))

f64 = torch.float64


def _counted(result, calls):
    """The fast entry's result, counted in `calls` when it took the call (not None)."""
    if result is not None:
        calls.append(1)
    return result



def _rotated_H(n, decades, g):
    """A symmetric H = U diag(logspace(0, decades)) Uᵀ with a random orthogonal U (cond = 10^decades)."""
    U, _ = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=f64))
    H = U @ torch.diag(torch.logspace(0, decades, n, dtype=f64)) @ U.T
    return 0.5 * (H + H.T)


def _box_qp(M, n, seed, inf_frac=0.2, dtype=f64):
    """Dense PD H (shared), q and per-member bounds with some variables unbounded on one side."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(n, n, generator=g, dtype=f64)
    H = A @ A.T / n + 0.05 * torch.eye(n, dtype=f64)
    q = 3 * torch.randn(M, n, generator=g, dtype=f64)
    I = torch.eye(n, dtype=f64)
    G = torch.cat([I, -I])
    hi = torch.rand(M, n, generator=g, dtype=f64) + 0.1
    lo = torch.rand(M, n, generator=g, dtype=f64) + 0.1
    h = torch.cat([hi, lo], 1)
    drop = torch.rand(2 * n, generator=g) < inf_frac  # rows removed: one-sided or free variables
    G, h = G[~drop], h[:, ~drop]
    return H.to(dtype), q.to(dtype), G.to(dtype), h.to(dtype)


def _both(monkeypatch, *args, **kw):
    calls = []
    real, fast = _bounds_kernel.bound_kernel, _fast.solve
    monkeypatch.setattr(_bounds_kernel, "bound_kernel", lambda *a: calls.append(1) or real(*a))
    # the fast entry runs the same kernel (`qp/_fast.py`): a call it takes counts as the kernel's
    monkeypatch.setattr(_fast, "solve", lambda *a: _counted(fast(*a), calls))
    _use_kernel(monkeypatch, True)
    zk, ik = solve_qp(*args, return_info=True, **kw)
    assert calls, "the kernel must have run"
    _use_kernel(monkeypatch, False)
    zt, it = solve_qp(*args, return_info=True, **kw)
    _use_kernel(monkeypatch, True)
    return (zk, ik), (zt, it)


@pytest.mark.parametrize("n", [2, 3, 7, 20, 41])  # n = 1 is diagonal: the clamp path
def test_kernel_equals_torch_path_and_exact_reference(monkeypatch, n):
    for seed in range(3):
        H, q, G, h = _box_qp(24, n, seed=100 * n + seed)
        (zk, ik), (zt, it) = _both(monkeypatch, H, q, G, h)
        assert (ik.status == SOLVED).all() and (it.status == SOLVED).all()
        assert ik.active.any() and (~ik.active).any()  # active and inactive bounds
        assert torch.equal(ik.active, it.active)
        assert float((zk - zt).abs().max()) <= 1e-12 * (1 + float(zt.abs().max()))
        assert float((ik.lam - it.lam).abs().max()) <= 1e-10 * (1 + float(it.lam.abs().max()))
        # the in-kernel verification reports the torch path's residuals
        assert float((ik.primal_residual - it.primal_residual).abs().max()) <= 1e-14
        assert float((ik.dual_residual - it.dual_residual).abs().max()) <= 1e-14
        assert float(ik.dual_residual.max()) <= 1e-12
        zr, _ = batch_reference(H, q, G, h)
        assert float(((zk - zr).norm(dim=1) / (1 + zr.norm(dim=1))).max()) <= 1e-10


def test_kernel_gradients_equal_torch_path_and_finite_differences(monkeypatch):
    H, q, G, h = _box_qp(16, 12, seed=3)
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(9), dtype=f64)
    grads = {}
    for enabled in (True, False):
        _use_kernel(monkeypatch, enabled)
        Hp, qp, hp = (x.clone().requires_grad_() for x in (H, q, h))
        ((solve_qp(0.5 * (Hp + Hp.T), qp, G, hp) * w).sum()).backward()
        grads[enabled] = (Hp.grad, qp.grad, hp.grad)
    for a, b in zip(grads[True], grads[False]):
        assert float((a - b).abs().max()) <= 1e-10 * (1 + float(b.abs().max()))
    _use_kernel(monkeypatch, True)
    D = torch.randn(q.shape, generator=torch.Generator().manual_seed(10), dtype=f64)
    eps = 1e-6
    f = lambda x: float((solve_qp(H, x, G, h) * w).sum())
    fd = (f(q + eps * D) - f(q - eps * D)) / (2 * eps)
    assert abs(float((grads[True][1] * D).sum()) - fd) <= 1e-6 * (1 + abs(fd))


def test_kernel_gradcheck(monkeypatch):
    _use_kernel(monkeypatch, True)
    H, q, G, h = _box_qp(3, 6, seed=5)
    _, info = solve_qp(H, q, G, h, return_info=True)
    assert info.active.any(1).all() and (~info.active).any(1).all()
    for i, x in enumerate((q, h)):
        x0 = x.clone().requires_grad_()

        def f(v, i=i):
            a = [H, q, G, h]
            a[1 if i == 0 else 3] = v
            return solve_qp(*a)

        assert torch.autograd.gradcheck(f, (x0,), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_kernel_warm_start_and_weakly_active_refactor(monkeypatch):
    _use_kernel(monkeypatch, True)
    H, q, G, h = _box_qp(32, 10, seed=8)
    z0, i0 = solve_qp(H, q, G, h, return_info=True)
    z1, i1 = solve_qp(H, q, G, h, warm_start=i0.active, return_info=True)
    assert (i1.iterations == 1).all() and float((z1 - z0).abs().max()) <= 1e-12
    # a bad warm start is iterated away and verified
    bad = torch.rand(i0.active.shape, generator=torch.Generator().manual_seed(1)) < 0.5
    z2, i2 = solve_qp(H, q, G, h, warm_start=bad, return_info=True)
    assert (i2.status == SOLVED).all() and float((z2 - z0).abs().max()) <= 1e-10
    # the unconstrained optimum exactly on a bound: weakly active, held in the gradient
    H2 = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=f64)
    zs = torch.tensor([[1.0, -0.3]], dtype=f64)
    q2 = (-(zs @ H2)).requires_grad_()
    G2, h2 = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=f64), torch.tensor([1.0, 1.0], dtype=f64)
    z, info = solve_qp(H2, q2, G2, h2, return_info=True)
    assert bool(info.active[0, 0]) and float((z - zs).abs().max()) <= 1e-12
    z[0, 0].backward()
    assert float(q2.grad.abs().max()) == 0.0


def test_kernel_float32(monkeypatch):
    H, q, G, h = _box_qp(16, 9, seed=12)
    (zk, ik), (zt, it) = _both(monkeypatch, *(x.float() for x in (H, q, G, h)))
    assert zk.dtype == torch.float32 and (ik.status == SOLVED).all()
    assert torch.equal(ik.active, it.active) and float((zk - zt).abs().max()) <= 1e-5


def test_kernel_member_with_empty_box_goes_to_the_general_path(monkeypatch):
    _use_kernel(monkeypatch, True)
    H, q, G, h = _box_qp(4, 5, seed=2, inf_frac=0.0)
    h = h.clone()
    h[2, 0], h[2, 5] = -1.0, -1.0  # z_0 ≤ −1 and −z_0 ≤ −1... i.e. z_0 ≥ 1: empty
    z, info = solve_qp(H, q, G, h, return_info=True)
    assert info.status.tolist()[2] != SOLVED and (info.status[[0, 1, 3]] == SOLVED).all()
    zr, _ = batch_reference(H, q[[0, 1, 3]], G, h[[0, 1, 3]])
    assert float((z[[0, 1, 3]] - zr).abs().max()) <= 1e-10


def test_environment_switch_selects_the_torch_path():
    import subprocess
    import sys

    code = "import e2eqp_cli.qp._kernel as k, e2eqp_cli.qp as q; print(k.HAVE_NUMBA, q.SolverOptions().kernel)"
    out = {v: subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             env={**__import__("os").environ, "E2EQP_KERNEL": v}).stdout.split()
           for v in ("torch", "numba")}
    assert out["torch"] == ["True", "False"] and out["numba"] == ["True", "True"]


def test_ill_conditioned_members_settle_in_the_kernel(monkeypatch):
    # cond(H) = 1e6 with many active bounds: PDAS cycles on most members; the kernel's primal
    # active-set method settles them (none goes to the general path), and agrees with the torch
    # path (whichever route that takes: how many it hands over is not a contract)
    g = torch.Generator().manual_seed(0)
    n = 20
    H = _rotated_H(n, 6, g)
    q = 1e3 * torch.randn(64, n, generator=g, dtype=f64)
    I = torch.eye(n, dtype=f64)
    G, h = torch.cat([I, -I]), torch.ones(2 * n, dtype=f64)
    _use_kernel(monkeypatch, True)
    zk, ik = solve_qp(H, q, G, h, return_info=True)
    assert ik.path == "bounds-kernel" and not ik.fallback.any()  # every member settled in the kernel
    _use_kernel(monkeypatch, False)
    zt, it = solve_qp(H, q, G, h, return_info=True)
    assert (ik.status == SOLVED).all() and (it.status == SOLVED).all()
    assert float((zk - zt).abs().max()) <= 1e-10 * (1 + float(zt.abs().max()))
    assert float(ik.dual_residual.max()) <= 1e-9 and float(ik.primal_residual.max()) <= 1e-9


@pytest.mark.parametrize("enabled", [True, False])
def test_box_narrower_than_the_tolerance_gives_the_gradient_to_the_bound_it_rests_on(monkeypatch, enabled):
    # 0 ≤ z_0 ≤ 1e-10: both rows weakly active, the lower one carries λ > 0; dz/dh must be that
    # of the lower bound (finite differences: ∂z_0/∂h_hi = 0, ∂z_0/∂h_lo = −1)
    _use_kernel(monkeypatch, enabled)
    for Hm in ([[2.0, 0.5], [0.5, 1.0]], [[2.0, 0.0], [0.0, 1.0]]):  # bound path, clamp path
        H = torch.tensor(Hm, dtype=f64)
        q = torch.tensor([[5.0, 0.3]], dtype=f64)
        G = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=f64)
        h = torch.tensor([[1e-10, 0.0]], dtype=f64, requires_grad=True)
        z, info = solve_qp(H, q, G, h, return_info=True)
        assert bool(info.active[0].all()) and float(info.lam[0, 1]) > 1.0
        (g,) = torch.autograd.grad(z[0, 0], h)
        assert torch.allclose(g, torch.tensor([[0.0, -1.0]], dtype=f64), atol=1e-12)


def test_kernel_buffers_stay_on_the_cpu_under_a_default_device(monkeypatch):
    _use_kernel(monkeypatch, True)
    H, q, G, h = _box_qp(4, 6, seed=4)
    z0 = solve_qp(H, q, G, h)
    with torch.device("meta"):
        z1 = solve_qp(H, q, G, h)
    assert z1.device.type == "cpu" and torch.equal(z0, z1)


def test_kernel_self_check_passes():
    assert _bounds_kernel.ready(__import__("numpy").float64) and _bounds_kernel.ready(__import__("numpy").float32)


def test_float32_members_settle_in_the_kernel_with_float32_accuracy(monkeypatch):
    # float32's noise margins (100 eps = 1.2e-5) above its tolerance (1e-5) sent members whose
    # bound sits inside the margin to the general path (1 to 2 of 512 here, z off by 1e-2); the
    # kernel cuts its margins to tol/10: none leaves, z within 1e-4 of the float64 answer
    _use_kernel(monkeypatch, True)
    g = torch.Generator().manual_seed(1)
    n = 60
    H = _rotated_H(n, 0.5, g)
    q = 10 * torch.randn(512, n, generator=g, dtype=f64)
    I = torch.eye(n, dtype=f64)
    G, h = torch.cat([I, -I]), torch.rand(512, 2 * n, generator=g, dtype=f64) + 0.1
    z64 = solve_qp(H, q, G, h)
    z, info = solve_qp(H.float(), q.float(), G.float(), h.float(), return_info=True)
    assert info.path == "bounds-kernel" and not info.fallback.any() and (info.status == SOLVED).all()
    assert float(((z.double() - z64).abs().amax(-1) / (1 + z64.abs().amax(-1))).max()) <= 1e-4


def _star_calls(dispatcher):
    """The names of the functions `dispatcher`'s Python source calls as f(*args) (bytecode
    CALL_FUNCTION_EX: CPython compiles a call of more than 30 positional arguments so)."""
    import dis

    ins = list(dis.get_instructions(dispatcher.py_func))
    out = []
    for k, i in enumerate(ins):
        if i.opname == "CALL_FUNCTION_EX":
            j = k
            while j > 0 and ins[j].opname != "BUILD_LIST":
                j -= 1
            names = [x.argval for x in ins[max(0, j - 3):j] if x.opname in ("LOAD_GLOBAL", "LOAD_ATTR", "LOAD_METHOD")]
            out.append(names[-1] if names else "?")
    return out


def test_no_member_loop_calls_a_compiled_function_with_star_args():
    # numba lowers f(*args) by packing every argument into a tuple and out again: inside a
    # member loop (the functions compiled without reference counting, `_kernel._njit`) that was
    # a quarter of a member's time at n = 5 (forward_member, 34 arguments; bench/RESULTS.md
    # Round 14). A per-range driver (reference counted) may still call so, once per piece.
    import importlib
    import pkgutil

    import numba

    import e2eqp_cli.qp as qp

    seen, bad = 0, []
    for mi in pkgutil.iter_modules(qp.__path__):
        mod = importlib.import_module(f"e2eqp_cli.qp.{mi.name}")
        for name, d in vars(mod).items():
            if not (isinstance(d, numba.core.registry.CPUDispatcher) and d.py_func.__module__ == mod.__name__):
                continue
            seen += 1
            if d.targetoptions.get("_nrt", True) is False:
                bad += [f"{mi.name}.{name} -> {c}" for c in _star_calls(d)]
    assert seen > 20 and not bad, bad
