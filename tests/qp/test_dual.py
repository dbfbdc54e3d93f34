"""The compiled dual active-set path (shared H, general G and E) against Clarabel, the torch path,
finite differences and gradcheck; infeasible and degenerate members; warm starts; threads."""

import numpy as np
import pytest
import torch
from reference import batch_reference, exact_reference
from routes import no_route

import e2eqp_cli.qp._dual as _dual
from e2eqp_cli.qp import PRIMAL_INFEASIBLE, SOLVED, SolverOptions, layer, solve_qp

f64 = torch.float64
KERNEL, TORCH = SolverOptions(kernel=True), SolverOptions(kernel=False)


def _qp(M, n=9, m=14, p=2, seed=0, dtype=f64, on_z0=0.2):
    """Shared PD H, dense G and E; per-member q, h, b, feasible by construction (z0 on a fraction
    on_z0 of the rows: at ~20 % no optimum is an over-determined vertex): active and inactive rows."""
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(n, n, generator=g, dtype=f64)
    H = X @ X.T / n + 0.1 * torch.eye(n, dtype=f64)
    G = torch.randn(m, n, generator=g, dtype=f64)
    E = torch.randn(p, n, generator=g, dtype=f64)
    z0 = torch.randn(M, n, generator=g, dtype=f64)
    h = z0 @ G.T + torch.rand(M, m, generator=g, dtype=f64) * (torch.rand(M, m, generator=g, dtype=f64) > on_z0)
    q = 3 * torch.randn(M, n, generator=g, dtype=f64)
    return tuple(x.to(dtype) for x in (H, q, G, h, E, z0 @ E.T))


def _spy(monkeypatch):
    _dual.ready()  # the self-check's own kernel calls, when this test is the process's first
    calls = []
    real = _dual.kernel_solve  # the kernel call of the fused entry and of the general route
    monkeypatch.setattr(_dual, "kernel_solve", lambda *a: calls.append(a[1].shape[0]) or real(*a))
    return calls


def _exact_grad(H, q, G, h, E, b, w):
    """∂(wᵀz)/∂q, ∂/∂h, ∂/∂b of one member on the reference active set (implicit function)."""
    z, act, _ = exact_reference(H, q, G, h, E, b)
    C = np.vstack([G[act]] + ([E] if E is not None else []))
    k, n = C.shape[0], H.shape[0]
    K = np.block([[H, C.T], [C, np.zeros((k, k))]])
    s = np.linalg.solve(K, np.concatenate([w, np.zeros(k)]))
    gh = np.zeros(G.shape[0])
    gh[act] = s[n:n + int(act.sum())]
    return -s[:n], gh, s[n + int(act.sum()):]


def test_exact_solution_and_gradients_against_clarabel(monkeypatch):
    calls = _spy(monkeypatch)
    H, q, G, h, E, b = _qp(12, seed=1)
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(2), dtype=f64)
    qx, hx, bx = (x.clone().requires_grad_() for x in (q, h, b))
    z, info = solve_qp(H, qx, G, hx, E, bx, return_info=True, options=KERNEL)
    assert calls == [12] and (info.status == SOLVED).all()
    assert info.active.any(1).all() and (~info.active).any(1).all()  # both branches exercised
    zr, _ = batch_reference(H, q, G, h, E, b)
    assert float(((z - zr).abs().amax(1) / (1 + zr.abs().amax(1))).max()) <= 1e-10
    (z * w).sum().backward()
    for i in range(12):
        gq, gh, gb = _exact_grad(*(x.numpy() for x in (H, q[i], G, h[i], E, b[i])), w[i].numpy())
        for got, ref in ((qx.grad[i], gq), (hx.grad[i], gh), (bx.grad[i], gb)):
            assert float((got - torch.as_tensor(ref)).abs().max()) <= 1e-8 * (1 + float(np.abs(ref).max()))


def test_same_answers_as_the_torch_path_including_gradients_of_shared_matrices():
    H, q, G, h, E, b = _qp(10, seed=3)
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(4), dtype=f64)
    out = {}
    for name, opts in (("kernel", KERNEL), ("torch", TORCH)):
        args = [x.clone().requires_grad_() for x in (H, q, G, h, E, b)]
        z, info = solve_qp(*args, return_info=True, options=opts)
        (z * w).sum().backward()
        out[name] = [z.detach(), info.lam, info.nu] + [a.grad for a in args]
        assert torch.equal(info.active, out.setdefault("active", info.active))
    for a, c in zip(out["kernel"], out["torch"]):
        assert float((a - c).abs().max()) <= 1e-9 * (1 + float(c.abs().max()))


@pytest.mark.parametrize("wrt", ["H", "q", "G", "h", "E", "b"])
def test_gradcheck(monkeypatch, wrt):
    calls = _spy(monkeypatch)
    H, q, G, h, E, b = _qp(3, n=5, m=7, p=1, seed=5)
    args = dict(H=H, q=q, G=G, h=h, E=E, b=b)
    with monkeypatch.context() as mp:  # the unperturbed call takes the fused entry (`_fast_dual`)
        mp.setattr(layer, "validate", no_route)
        solve_qp(*args.values(), options=KERNEL)
    x0 = args[wrt].clone().requires_grad_()

    def f(x):
        a = dict(args)
        a[wrt] = 0.5 * (x + x.T) if wrt == "H" else x
        return solve_qp(*a.values(), options=KERNEL)

    assert torch.autograd.gradcheck(f, (x0,), eps=1e-6, atol=1e-6, rtol=1e-5)
    assert calls  # the kernel path ran (H, G, E stay shared under gradcheck)


def test_infeasible_member_is_flagged_and_the_others_solve(monkeypatch):
    H, q, G, h, E, b = _qp(5, seed=6)
    G = torch.cat([G, -G[:1]])
    h = torch.cat([h, torch.full((5, 1), 1e3, dtype=f64)], 1)  # −g₀ᵀz ≤ 1000: inactive
    h[3, -1] = -h[3, 0] - 1.0  # member 3: g₀ᵀz ≥ h₀ + 1 and g₀ᵀz ≤ h₀: empty
    qx = q.clone().requires_grad_()
    z, info = solve_qp(H, qx, G, h, E, b, return_info=True, options=KERNEL)
    assert int(info.status[3]) == PRIMAL_INFEASIBLE
    ok = [0, 1, 2, 4]
    assert (info.status[ok] == SOLVED).all()
    zr, _ = batch_reference(H, q[ok], G, h[ok], E, b[ok])
    assert float((z[ok] - zr).abs().max()) <= 1e-9
    z.sum().backward()
    assert float(qx.grad[3].abs().max()) == 0.0 and bool(torch.isfinite(qx.grad).all())


@pytest.mark.parametrize("delta, gap, z2", [(4e-7, 1e-6, -2.5), (1e-9, 3e-8, None)])
def test_a_nearly_dependent_row_is_no_certificate(delta, gap, z2):
    # z₁ ≤ 0 and −z₁ + δz₂ ≤ −gap: the second row is within the kernel's dependence test of −(the
    # first), and its certificate is the gap; but the rows are not parallel, and z₂ = −gap/δ meets
    # both (min ½|z|² − z₁, |z₂| ≤ 100: z = (0, −gap/δ), found by a review). Not infeasible. (At δ = 1e-9 the answer z = (0, −30) and a point
    # 1.5e-8 off the second row are alike to the tolerance, relative to |h| = 100: only the status.)
    from reference import clarabel_solve

    H = torch.eye(2, dtype=f64)
    G = torch.tensor([[1.0, 0.0], [-1.0, delta], [0.0, 1.0], [0.0, -1.0]], dtype=f64)
    h = torch.tensor([[0.0, -gap, 100.0, 100.0]], dtype=f64).repeat(2, 1)
    q = torch.tensor([[-1.0, 0.0]], dtype=f64).repeat(2, 1)
    z, info = solve_qp(H, q, G, h, return_info=True, options=KERNEL)
    assert (info.status == SOLVED).all()
    if z2 is None:
        return
    x = clarabel_solve(H.numpy(), q[0].numpy(), G.numpy(), h[0].numpy())[0]
    assert abs(x[1] - z2) < 1e-6 * abs(z2) and float((z - torch.as_tensor(x)).abs().max()) <= 1e-6 * abs(z2)


def test_degenerate_rows_and_dependent_equalities():
    # a duplicated inequality (both copies active at the solution) and a repeated equality: the
    # kernel skips the dependent copies; the answer and the gradient stay the reference's
    H, q, G, h, E, b = _qp(6, seed=7)
    zr, acts = batch_reference(H, q, G, h, E, b)
    Gd, hd = torch.cat([G, G[:3]]), torch.cat([h, h[:, :3]], 1)
    Ed, bd = torch.cat([E, E[:1]]), torch.cat([b, b[:, :1]], 1)
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(8), dtype=f64)
    for GG, hh, EE, bb in ((Gd, hd, E, b), (G, h, Ed, bd)):
        qx = q.clone().requires_grad_()
        z, info = solve_qp(H, qx, GG, hh, EE, bb, return_info=True, options=KERNEL)
        assert (info.status == SOLVED).all()
        assert float((z - zr).abs().max()) <= 1e-9
        (z * w).sum().backward()
        for i in range(6):
            gq, _, _ = _exact_grad(*(x.numpy() for x in (H, q[i], G, h[i], E, b[i])), w[i].numpy())
            assert float((qx.grad[i] - torch.as_tensor(gq)).abs().max()) <= 1e-8 * (1 + float(np.abs(gq).max()))


def test_warm_start_exact_and_wrong_give_the_same_answer(monkeypatch):
    H, q, G, h, E, b = _qp(16, seed=9)
    z0, i0 = solve_qp(H, q, G, h, E, b, return_info=True, options=KERNEL)
    z1, i1 = solve_qp(H, q, G, h, E, b, warm_start=i0.active, return_info=True, options=KERNEL)
    assert (i1.iterations < i0.iterations).all() and float((z1 - z0).abs().max()) <= 1e-12
    bad = torch.rand(i0.active.shape, generator=torch.Generator().manual_seed(1)) < 0.5
    z2, i2 = solve_qp(H, q, G, h, E, b, warm_start=bad, return_info=True, options=KERNEL)
    assert (i2.status == SOLVED).all() and float((z2 - z0).abs().max()) <= 1e-10


def test_two_threads_give_the_same_bits():
    H, q, G, h, E, b = _qp(64, seed=10)
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(3), dtype=f64)
    out = []
    for t in (1, 2):
        qx = q.clone().requires_grad_()
        z = solve_qp(H, qx, G, h, E, b, options=KERNEL.replace(threads=t))
        (z * w).sum().backward()
        out.append((z.detach(), qx.grad))
    assert torch.equal(out[0][0], out[1][0]) and torch.equal(out[0][1], out[1][1])


def test_float32(monkeypatch):
    calls = _spy(monkeypatch)
    H, q, G, h, E, b = _qp(16, seed=11)
    z32, info = solve_qp(*(x.float() for x in (H, q, G, h, E, b)), return_info=True, options=KERNEL)
    assert calls and z32.dtype == torch.float32 and (info.status == SOLVED).all()
    zr, _ = batch_reference(H, q, G, h, E, b)
    assert float(((z32.double() - zr).abs().amax(1) / (1 + zr.abs().amax(1))).max()) <= 1e-4


def test_self_check_passes():
    assert _dual.ready()


def _vertex_qp(M, n, m, seed):
    """`_qp` without equalities, z0 on ~30 % of the rows: many optima are vertices with more active
    rows than variables, where the kernel meets violated rows dependent on its set."""
    return _qp(M, n, m, 0, seed, on_z0=0.3)[:4]


@pytest.mark.parametrize("n, seed", [(3, 1), (4, 1), (4, 4), (4, 5), (6, 1)])
def test_over_determined_vertices_are_solved_by_the_kernel(n, seed):
    # A violated row dependent on the active set, with no multiplier to release, was taken as a
    # certificate of infeasibility, and the member went to the torch path: 1 of these 256 members
    # in each batch did (measured). Where the set's rows and h say the row holds on the set's face
    # (`_dual_kernel._implied`), it is rounding, and the kernel solves the member itself.
    H, q, G, h = _vertex_qp(256, n, 4 * n, seed)
    z, info = solve_qp(H, q, G, h, return_info=True, options=KERNEL)
    assert info.path == "dual-kernel" and not bool(info.fallback.any()) and (info.status == SOLVED).all()
    zr, acts = batch_reference(H, q, G, h)
    assert max(int(a.sum()) for a in acts) == n  # (the reference's set, reduced to independent rows)
    assert int(((h - z @ G.T).abs() < 1e-9).sum(1).max()) > n  # over-determined vertices present
    assert float(((z - zr).abs().amax(1) / (1 + zr.abs().amax(1))).max()) <= 1e-10


def test_a_dependent_violated_row_is_rounding_only_where_its_certificate_says_so():
    # `_implied` on a closed form: rows c₀ = (1, 0), c₁ = (0, 1) active, c₂ = −c₀ − 2c₁ (r = (−1, −2)):
    # on the face c₀ᵀw = h₀, c₁ᵀw = h₁, c₂ᵀw = −h₀ − 2h₁, so row 2 holds there iff −h₀ − 2h₁ ≤ h₂
    from e2eqp_cli.qp._dual_kernel import _fold, _implied

    eps = float(np.finfo(np.float64).eps)
    rr, act, cn = np.array([-1.0, -2.0]), np.array([0, 1]), np.array([1.0, 1.0, np.sqrt(5.0)])
    h = np.array([0.3, 0.7, -1.7])  # −h₀ − 2h₁ = −1.7 = h₂: the vertex of all three rows
    thr = 100 * eps * (1 + np.abs(h))

    def implied(h2, sp, exact_y, slack=1e3 * eps):
        hh = np.array([h[0], h[1], h2])
        return _implied(rr, hh, thr, cn, act, 2, 3, 2, eps, 1.0, sp, exact_y, slack)

    assert implied(-1.7, 1e-14, True) and implied(-1.7, 1e-14, False)  # rounding at the vertex
    assert implied(-1.6, 1e-14, False)  # h₂ above −1.7: the row holds with slack on the face
    assert not implied(-1.7 - 1e-9, 1e-14, False)  # below: no point of the face satisfies it
    # float32 data: a face missed by less than the tolerance (scale 1 + 0.3 + 1.4 + 1.7 = 4.4)
    assert implied(-1.7 - 4e-5, 1e-14, False, slack=1e-5) and not implied(-1.7 - 5e-5, 1e-14, False, slack=1e-5)
    # at the set's exact y, a violation beyond the certificate and the rows' rounding carried
    # through r is not rounding
    allowed = thr[2] + 100 * eps * np.sqrt(5.0) + sum(abs(r) * (thr[i] + 100 * eps) for r, i in zip(rr, act))
    assert implied(-1.7, 0.9 * allowed, True) and not implied(-1.7, 1.1 * allowed, True)
    assert implied(-1.7, 1.1 * allowed, False)  # during the iteration y carries its own rounding
    assert implied(-1.7 - 2e-5, 2e-5 + 0.9 * allowed, True, slack=1e-5)
    assert not implied(-1.7 - 2e-5, 2e-5 + 1.1 * allowed, True, slack=1e-5)
    # p's multiplier so far moves onto the set's rows (y unchanged): λ_A + λ_p r, refused below 0
    lam = np.array([3.0, 5.0])
    assert _fold(lam, rr, act, 2, 3, 2.0) and np.allclose(lam, [1.0, 1.0])
    assert not _fold(np.array([3.0, 3.0]), rr, act, 2, 3, 2.0)  # λ₁ = 3 − 4 < 0
    assert _fold(np.array([3.0, 3.0]), rr, act, 2, 1, 2.0)  # row 1 an equality (index ≥ m): any sign


def test_float32_over_determined_vertices_stay_in_the_kernel():
    # rounded to float32, rows through one vertex miss each other by ~1e-7: the kernel took the
    # certificate of such a miss as infeasibility and sent 95 of these 512 members to the torch
    # path (measured); within a tenth of the tolerance it is the data's rounding
    H, q, G, h = _vertex_qp(512, 8, 40, 1)
    z, info = solve_qp(*(x.float() for x in (H, q, G, h)), return_info=True, options=KERNEL)
    kept = ~info.fallback
    assert info.path == "dual-kernel" and int((~kept).sum()) <= 10 and (info.status[kept] == SOLVED).all()
    zr, _ = batch_reference(H, q, G, h)  # the float64 answer of the data before rounding
    assert float(((z[kept].double() - zr[kept]).abs().amax(1) / (1 + zr[kept].abs().amax(1))).max()) <= 5e-5


def test_a_final_set_with_a_multiplier_of_the_wrong_sign_is_not_verified():
    from e2eqp_cli.qp._dual_kernel import _signs_ok

    act = np.array([0, 3, 5])
    assert _signs_ok(np.array([2.0, 0.0, -1e-12]), act, 3, 6, 1e-9)  # rounding of a weakly active row
    assert not _signs_ok(np.array([2.0, 0.0, -0.059]), act, 3, 6, 1e-9)
    assert _signs_ok(np.array([2.0, 0.0, -0.059]), act, 3, 5, 1e-9)  # row 5 an equality (index ≥ m)
    # a sparse degenerate batch (bench/dual_sizes.py's (8, 40, 0), density 0.3, seed 0: its masks
    # drawn in float32) where one member's final set had λ = −5.9e-2 with z optimal (measured):
    # handed to the torch path, which returns λ ≥ 0
    g = torch.Generator().manual_seed(0)
    X = torch.randn(8, 8, generator=g, dtype=f64)
    H = X @ X.T / 8 + 0.1 * torch.eye(8, dtype=f64)
    G = torch.randn(40, 8, generator=g, dtype=f64)
    G = G * (torch.rand(40, 8, generator=g, dtype=torch.float32) < 0.3)
    G[G.abs().sum(1) == 0, 0] = 1.0
    z0 = torch.randn(2048, 8, generator=g, dtype=f64)
    h = z0 @ G.T + torch.rand(2048, 40, generator=g, dtype=f64) * (
        torch.rand(2048, 40, generator=g, dtype=torch.float32) > 0.3)
    q = 3 * torch.randn(2048, 8, generator=g, dtype=f64)
    sl = slice(430, 438)
    z, info = solve_qp(H, q[sl], G, h[sl], return_info=True, options=KERNEL)
    assert float(info.lam.min()) >= -1e-9 * (1 + float(info.lam.abs().max())) and (info.status == SOLVED).all()
    assert bool(info.fallback[4]) and int(info.fallback.sum()) == 1  # member 434
    zr, _ = batch_reference(H, q[sl], G, h[sl])
    assert float((z - zr).abs().max()) <= 1e-9
