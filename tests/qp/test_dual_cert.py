"""The compiled dual method's infeasibility certificate (`qp/_dual_cert.py`): a member it certifies is
PRIMAL_INFEASIBLE without a torch-path run, and only where no point satisfies its rows (checked by
an independent LP, HiGHS, and by Clarabel's verdict)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from reference import batch_reference, clarabel_solve
from scipy.optimize import linprog
from test_dual import _qp

from e2eqp_cli.qp import PRIMAL_INFEASIBLE, SOLVED, SolverOptions, layer, solve_qp

f64 = torch.float64
KERNEL = SolverOptions(threads=1)
EPS = float(np.finfo(np.float64).eps)


def _min_violation(G, h, E, b, box):
    """The smallest t with G z − t ≤ h, E z = b for some |z|∞ ≤ box (HiGHS): > 0 iff no such z."""
    m, n = G.shape
    c = np.zeros(n + 1)
    c[-1] = 1.0
    A = np.hstack([G, -np.ones((m, 1))])
    Aeq = None if E is None else np.hstack([E, np.zeros((E.shape[0], 1))])
    r = linprog(c, A_ub=A, b_ub=h, A_eq=Aeq, b_eq=b, bounds=[(-box, box)] * n + [(None, None)], method="highs")
    assert r.status == 0, r.message
    return r.fun


def test_the_certificate_on_a_closed_form():
    # rows c₀ = (1, 0), c₁ = (0, 1) active, c₂ = −c₀ − 2c₁ + e violated (r = (−1, −2)): wherever rows
    # 0 and 1 hold, c₂ᵀw ≥ −h₀ − 2h₁ + eᵀw, so with h₂ = −2.7 the certificate is 1.7 − ... = 1.0
    from e2eqp_cli.qp._dual_cert import _farkas

    def farkas(e2=0.0, h2=-2.7, rr=(-1.0, -2.0), m=3, tol=1e-9, y=(0.3, 0.7)):
        Ct = np.array([[1.0, 0.0], [0.0, 1.0], [rr[0], rr[1] + e2]])
        cn = np.linalg.norm(Ct, axis=1)
        hh = np.array([0.3, 0.7, h2])
        thr = 100 * EPS * (1 + np.abs(hh))
        return _farkas(Ct, cn, np.array(rr), np.array([0, 1]), 2, m, 2, hh, thr, np.array(y), np.zeros(2),
                       np.empty(2), EPS, 1e3 * EPS, tol, np.array([1.0, 1.0]))  # H = I: T = I

    assert farkas()  # cert = −0.3 − 1.4 + 2.7 = 1
    # c₂ = −c₀ + 2c₁, cert = −0.3 + 1.4 + 1 = 2.1: row 1 an inequality that could leave (r₁ > 0) is
    # no certificate; an equality (index ≥ m) takes any sign
    assert not farkas(rr=(-1.0, 2.0), h2=-1.0) and farkas(rr=(-1.0, 2.0), h2=-1.0, m=1)
    # a row only nearly dependent: z₂ large enough meets it; the certificate holds only beyond
    # cert / |e| = 1 / 1e-3 from the origin, well inside 1e6 (1 + |y| + |w₀|): refused
    assert not farkas(e2=1e-3)
    assert farkas(e2=1e-10)  # beyond 1e10: accepted
    # within 10 tol (1 + Σ|r|)(1 + scale) the member is left to the torch path (a point violating
    # every row by less than tol, relative, passes its residual check); the scale is row 2's
    # 1 + |h₂| + |c₂ᵀy| = 1 + 1.7 + 1.7 (|h| and |Gz| as the residuals measure them)
    margin = 10 * 1e-6 * (1 + 3) * (1 + 4.4)
    assert not farkas(h2=-1.7 - 0.9 * margin, tol=1e-6) and farkas(h2=-1.7 - 1.1 * margin, tol=1e-6)
    # and a certificate must clear the rounding of e and of the rows (1e3 eps of their scale
    # Σ|y_i||c_i| = √5 + 3) over that radius, here 1e6 (1 + |y|) · 1008 eps · 5.24 ≈ 2.1e-6
    assert not farkas(h2=-1.7 - 1.5e-6) and farkas(h2=-1.7 - 3e-6)


@pytest.mark.parametrize("threads", [1, 2])
def test_infeasible_members_are_certified_in_the_kernel_and_the_others_solve(monkeypatch, threads):
    opts = KERNEL.replace(threads=threads)
    H, q, G, h, E, b = _qp(24, seed=9)
    G = torch.cat([G, -G[:3]])
    h = torch.cat([h, torch.full((24, 3), 1e3, dtype=f64)], 1)  # inactive unless set below
    bad = {2: 1.0, 5: 1e-2, 11: 1e-4, 17: 3.0}  # g_kᵀz ≤ h_k and −g_kᵀz ≤ −h_k − gap: no point
    for k, (i, gap) in enumerate(bad.items()):
        h[i, -3 + k % 3] = -h[i, k % 3] - gap
    calls = []
    real = layer.GeneralPath.forward  # the torch path of the members handed over
    monkeypatch.setattr(layer.GeneralPath, "forward", lambda *a: calls.append(1) or real(*a))
    qx, hx = q.clone().requires_grad_(), h.clone().requires_grad_()
    z, info = solve_qp(H, qx, G, hx, E, b, return_info=True, options=opts)
    assert info.path == "dual-kernel" and not calls and not bool(info.fallback.any())
    infeasible = torch.zeros(24, dtype=torch.bool)
    infeasible[list(bad)] = True
    assert (info.status[infeasible] == PRIMAL_INFEASIBLE).all() and (info.status[~infeasible] == SOLVED).all()
    for i in bad:  # the independent verdicts
        a = [x.numpy() for x in (H, q[i], G, h[i], E, b[i])]
        assert "Infeasible" in clarabel_solve(*a)[3]
        assert _min_violation(a[2], a[3], a[4], a[5], 1e6) > 0.0
    ok = ~infeasible
    zr, _ = batch_reference(H, q[ok], G, h[ok], E, b[ok])
    assert float((z[ok] - zr).abs().max()) <= 1e-9
    w = torch.randn(z.shape, generator=torch.Generator().manual_seed(2), dtype=f64)
    (z * w).sum().backward()
    assert float(qx.grad[infeasible].abs().max()) == 0.0 and float(hx.grad[infeasible].abs().max()) == 0.0
    # the others' gradients are those of the feasible members solved alone
    q2, h2 = q[ok].clone().requires_grad_(), h[ok].clone().requires_grad_()
    (solve_qp(H, q2, G, h2, E, b[ok], options=opts) * w[ok]).sum().backward()
    assert torch.allclose(qx.grad[ok], q2.grad, rtol=0, atol=1e-12)
    assert torch.allclose(hx.grad[ok], h2.grad, rtol=0, atol=1e-12)


def _nearly_dependent_batch(rng, M=16):
    """Shared H, G, E with four extra rows that are −(a combination of G's rows) + δ·noise
    (δ = 1e-14 … 1e-2, row scales 1e-2 … 1e2); per member a point z_f the rows keep feasible, and
    for ~60 % of the members one extra row pushed below what the combination allows by 1e-10 … 10:
    infeasible where δ is small against that gap, feasible far away where it is not."""
    n = int(rng.integers(2, 14))
    m0, p = int(rng.integers(1, 3 * n)), int(rng.integers(0, max(1, n // 2)))
    X = rng.standard_normal((n, n))
    H = X @ X.T / n + 10.0 ** rng.uniform(-3, 0) * np.eye(n)
    G0 = rng.standard_normal((m0, n)) * 10.0 ** rng.uniform(-2, 2, (m0, 1))
    E = rng.standard_normal((p, n))
    comb = np.zeros((4, m0))
    for j in range(4):
        idx = rng.choice(m0, int(rng.integers(1, min(n, m0) + 1)), replace=False)
        comb[j, idx] = 10.0 ** rng.uniform(-2, 2, idx.size)
    Gx = -(comb @ G0) + 10.0 ** rng.uniform(-14, -2, (4, 1)) * rng.standard_normal((4, n))
    zf = rng.standard_normal((M, n)) * 10.0 ** rng.uniform(-1, 3)
    h0 = zf @ G0.T + rng.uniform(0, 1, (M, m0)) * (rng.uniform(0, 1, (M, m0)) > 0.3)
    hx = zf @ Gx.T + rng.uniform(0, 1e-3, (M, 4)) * (rng.uniform(0, 1, (M, 4)) > 0.5)
    for i in np.nonzero(rng.uniform(0, 1, M) < 0.6)[0]:
        j = int(rng.integers(0, 4))
        hx[i, j] = -(comb[j] @ h0[i]) - 10.0 ** rng.uniform(-10, 1)
    return H, 3 * rng.standard_normal((M, n)), np.vstack([G0, Gx]), np.hstack([h0, hx]), E, zf @ E.T


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_certified_member_has_no_point_within_a_large_box(seed):
    # adversarial: rows that only nearly depend on each other meet far away (a review found a first
    # version of the in-kernel verdict calling 72 of 640 such feasible members infeasible). Every
    # member the kernel certifies must have no point of its rows within |z|∞ ≤ 1e4 (the certificate
    # refuses any with a point within 1e6 (1 + |y| + |w₀|) in the kernel's coordinates)
    rng = np.random.default_rng(seed)
    certified = infeasible = 0
    for _ in range(25):
        H, q, G, h, E, b = _nearly_dependent_batch(rng)
        p = E.shape[0]
        t = [None if x is None else torch.from_numpy(x) for x in (H, q, G, h, E if p else None, b if p else None)]
        _, info = solve_qp(*t, return_info=True, options=KERNEL)
        for i in range(q.shape[0]):
            tv = _min_violation(G, h[i], E if p else None, b[i] if p else None, 1e4)
            infeasible += tv > 0
            if int(info.status[i]) == PRIMAL_INFEASIBLE and not bool(info.fallback[i]):
                certified += 1
                assert tv > 0.0, (seed, i, tv)
    assert certified >= 0.5 * infeasible  # most infeasible members are decided in the kernel


@pytest.mark.parametrize("c, eps", [(1e10, 4e-2), (1e6, 4e-4)])
def test_an_ill_conditioned_h_does_not_shrink_the_certificate_radius_in_z(c, eps):
    # H = diag(c, 1, 1); z₂ ≤ −0.5 and −z₂ + εz₁ ≤ −0.5 meet for z₁ ≤ −1/ε (|z| = 25 at c = 1e10):
    # feasible. In the kernel's w = Lᵀz the stiff direction is stretched by √c, so a radius taken in
    # w alone certified it (found by a review); the radius now carries T's σ_min and κ (`_dual_cert`)
    H = torch.diag(torch.tensor([c, 1.0, 1.0], dtype=f64))
    G = torch.tensor([[0, 1, 0], [eps, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=f64)
    h = torch.tensor([[-0.5, -0.5, 1.0, 1.0]], dtype=f64)
    assert _min_violation(G.numpy(), h[0].numpy(), None, None, 1.5 / eps) < 0  # a point with |z|∞ ≤ 1.5/ε
    _, info = solve_qp(H, torch.zeros(1, 3, dtype=f64), G, h, return_info=True, options=KERNEL)
    assert not (int(info.status[0]) == PRIMAL_INFEASIBLE and not bool(info.fallback[0]))
