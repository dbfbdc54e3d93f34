"""The compiled dual path's reduced coordinates (shared E eliminated once per call), its in-kernel
verification and its float32 mode, against Clarabel + an exact KKT solve, the torch path and
finite differences, over several sizes (p = 0, m = 0, n = p, rank-deficient E)."""

import numpy as np
import pytest
import torch
from reference import batch_reference

import e2eqp_cli.qp._dual as _dual
from e2eqp_cli.qp import SOLVED, SolverOptions, solve_qp
from e2eqp_cli.qp._checks import validate
from e2eqp_cli.qp.solver import residuals

f64 = torch.float64
KERNEL, TORCH = SolverOptions(kernel=True), SolverOptions(kernel=False)


def _qp(M, n, m, p, seed, active=0.3):
    """Shared PD H, dense G and E; per-member q, h, b, feasible by construction (z0 on about
    `active` of the rows)."""
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(n, n, generator=g, dtype=f64)
    H = X @ X.T / n + 0.1 * torch.eye(n, dtype=f64)
    G = torch.randn(m, n, generator=g, dtype=f64)
    E = torch.randn(p, n, generator=g, dtype=f64)
    z0 = torch.randn(M, n, generator=g, dtype=f64)
    h = z0 @ G.T + torch.rand(M, m, generator=g, dtype=f64) * (torch.rand(M, m, generator=g) > active)
    q = 3 * torch.randn(M, n, generator=g, dtype=f64)
    return H, q, (G if m else None), (h if m else None), (E if p else None), (z0 @ E.T if p else None)


def _rel(a, b):
    return float(((a - b).abs().amax(-1) / (1 + b.abs().amax(-1))).max())


def _kkt_grads(H, q, G, h, E, b, w, act):
    """(∂/∂q, ∂/∂h, ∂/∂b) of Σ wᵢᵀzᵢ on the reference active sets (implicit function theorem)."""
    n = H.shape[0]
    out = ([], [], [])
    for i in range(q.shape[0]):
        a = act[i] if G is not None else np.zeros(0, dtype=bool)
        rows = ([G.numpy()[a]] if G is not None else []) + ([E.numpy()] if E is not None else [])
        C = np.vstack(rows) if rows else np.zeros((0, n))
        k, ka = C.shape[0], int(a.sum())
        K = np.block([[H.numpy(), C.T], [C, np.zeros((k, k))]])
        s = np.linalg.solve(K, np.concatenate([w[i].numpy(), np.zeros(k)]))
        gh = np.zeros(a.shape[0])
        gh[a] = s[n:n + ka]
        out[0].append(-s[:n])
        out[1].append(gh)
        out[2].append(s[n + ka:])
    return tuple(torch.as_tensor(np.array(x)) for x in out)


@pytest.mark.parametrize("n, m, p, active", [(20, 40, 4, 0.3), (40, 80, 8, 0.3), (30, 60, 0, 0.3),
                                             (12, 0, 5, 0.3), (8, 12, 6, 0.0)])
def test_reduced_path_is_exact_with_exact_gradients(n, m, p, active):
    H, q, G, h, E, b = _qp(12, n, m, p, seed=n + m + p, active=active)
    f = _dual.factor_for(validate(H, q, G, h, E, b, None))
    assert (f.pe, f.pk, f.r) == (p, 0, n - p)  # equalities eliminated, members in n − p variables
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(1), dtype=f64)
    args = [None if x is None else x.clone().requires_grad_() for x in (q, h, b)]
    # (layer elimination off: with m = 0 it would take the batch before this path)
    z, info = solve_qp(H, args[0], G, args[1], E, args[2], return_info=True,
                       options=KERNEL.replace(eliminate=False))
    assert info.path == "dual-kernel" and not bool(info.fallback.any()) and bool((info.status == SOLVED).all())
    zr, act = batch_reference(H, q, G, h, E, b)
    if m:
        assert info.active.any(1).all() and (~info.active).any(1).all()  # both branches
    assert _rel(z.detach(), zr) <= 1e-10
    (z * w).sum().backward()
    refs = _kkt_grads(H, q, G, h, E, b, w, act)
    for got, ref in zip(args, refs):
        if got is not None:
            assert _rel(got.grad, ref) <= 1e-8
    # the residuals the kernel verified with are those of solver.residuals
    pres, dres = residuals(validate(H, q, G, h, E, b, None), z.detach(), info.lam, info.nu)
    assert float((info.primal_residual - pres).abs().max()) <= 1e-13
    assert float((info.dual_residual - dres).abs().max()) <= 1e-13


def test_equalities_that_fix_z_leave_no_variable():
    H, q, G, h, E, b = _qp(5, 6, 10, 6, seed=3)  # n = p: z = E⁻¹b, feasible by construction
    f = _dual.factor_for(validate(H, q, G, h, E, b, None))
    assert f.r == 0
    z, info = solve_qp(H, q, G, h, E, b, return_info=True, options=KERNEL.replace(eliminate=False))
    assert info.path == "dual-kernel" and not bool(info.fallback.any())
    assert _rel(z, torch.linalg.solve(E, b.T).T) <= 1e-12


def test_reduced_path_matrix_gradients_match_the_torch_path():
    H, q, G, h, E, b = _qp(8, 15, 30, 3, seed=4)
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(5), dtype=f64)
    out = {}
    for name, opts in (("kernel", KERNEL), ("torch", TORCH)):
        xs = [x.clone().requires_grad_() for x in (H, q, G, h, E, b)]
        z, info = solve_qp(*xs, return_info=True, options=opts)
        (z * w).sum().backward()
        out[name] = [z.detach(), info.lam, info.nu] + [x.grad for x in xs]
    for a, c in zip(out["kernel"], out["torch"]):
        assert float((a - c).abs().max()) <= 1e-9 * (1 + float(c.abs().max()))


def test_gradcheck_through_the_elimination():
    H, q, G, h, E, b = _qp(2, 6, 8, 2, seed=6)

    def f(q_, h_, E_, b_):
        return solve_qp(H, q_, G, h_, E_, b_, options=KERNEL)

    xs = [x.clone().requires_grad_() for x in (q, h, E, b)]
    assert torch.autograd.gradcheck(f, xs, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_rank_deficient_E_is_kept_as_rows_and_its_members_still_solve():
    H, q, G, h, E, b = _qp(6, 10, 16, 2, seed=7)
    Ed, bd = torch.cat([E, 2 * E[:1]]), torch.cat([b, 2 * b[:, :1]], 1)  # a dependent third row
    f = _dual.factor_for(validate(H, q, G, h, Ed, bd, None))
    assert (f.pe, f.pk, f.r) == (0, 3, 10)
    z, info = solve_qp(H, q, G, h, Ed, bd, return_info=True, options=KERNEL)
    assert bool((info.status == SOLVED).all()) and bool(info.fallback.all())  # degenerate: torch path
    zr, _ = batch_reference(H, q, G, h, E, b)
    assert _rel(z, zr) <= 1e-9


def test_weakly_active_row_held_by_the_adjoint():
    # min ½‖z − c‖² with z₀ ≤ 0 and c₀ = 0: the row is active with λ = 0; the gradient holds it
    # (the torch path's convention), through the adjoint's Gram–Schmidt extension
    n = 4
    H = torch.eye(n, dtype=f64)
    G = torch.tensor([[1.0, 0, 0, 0], [0, 1.0, 0, 0]], dtype=f64)
    E = torch.tensor([[0, 0, 1.0, 1.0]], dtype=f64)
    q = -torch.tensor([[0.0, 2.0, 1.0, 0.5], [0.0, -1.0, 0.0, 2.0]], dtype=f64)
    h, b = torch.zeros(2, 2, dtype=f64), torch.ones(2, 1, dtype=f64)
    grads = []
    for opts in (KERNEL, TORCH):
        qx = q.clone().requires_grad_()
        z, info = solve_qp(H, qx, G, h, E, b, return_info=True, options=opts)
        assert bool(info.active[:, 0].all())
        z.sum().backward()
        grads.append(qx.grad)
    assert float(grads[0][:, 0].abs().max()) == 0.0  # z₀ held at its bound
    assert torch.allclose(grads[0], grads[1], atol=1e-12)


@pytest.mark.parametrize("n, m, p", [(40, 80, 8), (20, 40, 0)])
def test_float32_is_the_rounded_float64_solve(n, m, p):
    H, q, G, h, E, b = _qp(32, n, m, p, seed=8)
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(9), dtype=f64)
    xs32 = [None if x is None else x.float() for x in (H, q, G, h, E, b)]
    xs = [x if x is None else x.double() for x in xs32]  # the float32 data, exactly
    q32 = xs32[1].clone().requires_grad_()
    z32, info = solve_qp(xs32[0], q32, *xs32[2:], return_info=True, options=KERNEL)
    assert z32.dtype == torch.float32 and info.path == "dual-kernel" and not bool(info.fallback.any())
    (z32 * w.float()).sum().backward()
    q64 = xs[1].clone().requires_grad_()
    z64 = solve_qp(xs[0], q64, *xs[2:], options=KERNEL)
    (z64 * w).sum().backward()
    assert torch.equal(z32, z64.detach().float())  # exactly the float64 answer, rounded
    assert _rel(q32.grad.double(), q64.grad) <= 1e-6
    zr, _ = batch_reference(*xs)
    assert _rel(z32.double(), zr) <= 1e-6
