"""The compiled dual method's per-step machinery (`_dual_kernel`): the branch-free choice of the
violated row, the scan from the multipliers, the transposed triangle with its reciprocal
diagonal; and the whole path on sizes beyond the bench families (m < n, m > n, p = 0, p large,
n = 10…100) against Clarabel + an exact KKT solve, with exact implicit gradients, the same bits
at 1, 2 and 3 threads."""

import numpy as np
import pytest
import torch
from reference import batch_reference
from test_dual_reduced import _kkt_grads, _qp, _rel

import e2eqp_cli.qp._dual as _dual
import e2eqp_cli.qp._dual_kernel as K
import e2eqp_cli.qp._dual_scan as S
from e2eqp_cli.qp import SOLVED, SolverOptions, solve_qp
from e2eqp_cli.qp._checks import validate

f64 = torch.float64
KERNEL = SolverOptions(kernel=True)
EPS = float(np.finfo(np.float64).eps)


def _pick_reference(s, cn, thr, live, ynorm):
    """The first row of largest s_i/|c_i| among rows out of the set and beyond their rounding."""
    ok = (live > 0) & (s > thr + 100 * EPS * ynorm * cn)
    if not ok.any():
        return -1
    v = np.where(ok, s / cn, -np.inf)
    return int(np.argmax(v))


def test_pick_is_the_largest_scaled_violation_of_a_row_out_of_the_set():
    rng = np.random.default_rng(0)
    for trial in range(200):
        m = int(rng.integers(1, 30))
        s = rng.standard_normal(m) * 10.0 ** rng.integers(-14, 2)
        cn = 0.1 + rng.random(m) * 3
        thr = 100 * EPS * (1 + rng.random(m))
        live = (rng.random(m) > 0.3).astype(np.float64)
        if trial % 7 == 0:  # ties: the first one wins
            s[:] = 1.0
            cn[:] = 1.0
        if trial % 11 == 0:
            s[int(rng.integers(m))] = np.nan  # never chosen
        ynorm = float(rng.random())
        want = _pick_reference(s, cn, thr, live, ynorm)
        got = S._pick(m, cn, 1 / cn, thr, live, s.copy(), EPS, ynorm)
        assert got == want, (trial, got, want)


def _member_state(n, m, p, steps, seed):
    """One member stopped after `steps` add/drop steps: (factor, y, λ, active list, k, thr, live, w₀, h')."""
    H, q, G, h, E, b = _qp(1, n, m, p, seed=seed)
    f = _dual.factor_for(validate(H, q, G, h, E, b, None))
    _, _, _, T, _, GP, _, Ct, Cc, Mc, _ = f.tuple
    r, pk = f.r, f.pk
    hh = h[0].numpy() - (GP @ b[0].numpy() if f.pe else 0.0)
    thr = 100 * EPS * (1 + np.abs(h[0].numpy()) + (np.abs(GP * b[0].numpy()).sum(1) if f.pe else 0.0))
    w0 = -(T.T @ q[0].numpy())
    Q, Rt, ri = np.empty((r, r)), np.empty((r, r)), np.empty(r)
    act, y, lam, live = np.empty(r, dtype=np.int64), np.empty(r), np.empty(r), np.empty(m + pk)
    ws = [np.empty(max(r, m, n)) for _ in range(5)]
    st, k, _ = K._member(Ct, Cc, Mc, f.cn, 1 / f.cn, m, pk, w0, hh, thr, np.zeros(m + pk, dtype=np.bool_),
                         False, steps, EPS, 1e3 * EPS, 1e-9, f.tuple[10], Q, Rt, ri, act, y, lam, live, *ws,
                         np.empty(m))
    return f, st, y, lam, act, k, thr, live, w0, hh, Q, Rt, ri


def test_scan_from_the_multipliers_equals_the_scan_at_y():
    f, st, y, lam, act, k, thr, live, w0, hh, *_ = _member_state(30, 70, 5, steps=12, seed=2)
    assert st == K.ITER and k >= 6  # stopped mid-way: rows in the set and rows still violated
    _, _, _, _, _, _, _, Ct, Cc, Mc, _ = f.tuple
    m = Cc.shape[1]
    s0 = -hh.copy()
    S._acc_rows(Cc, 0, Cc.shape[0], w0, s0)
    a, b = np.empty(m), np.empty(m)
    pa = S._dual_violated(Mc, s0, f.cn, 1 / f.cn, thr, act, lam, k, y, live, a, EPS)
    pb = S._most_violated(Cc, f.cn, 1 / f.cn, hh, thr, y, live, b, EPS)
    direct = np.where(live[:m] > 0, Ct[:m] @ y - hh, 0.0) / f.cn
    assert (direct > 1e-3).sum() >= 3
    assert pa == pb == int(np.argmax(direct))
    scale = 1 + np.abs(direct).max()
    assert np.abs(a - np.maximum(direct, 0)).max() <= 1e-10 * scale
    assert np.abs(b - np.maximum(direct, 0)).max() <= 1e-10 * scale


def test_the_factors_reproduce_the_active_normals_after_adds_and_drops():
    f, st, y, lam, act, k, thr, live, w0, hh, Q, Rt, ri = _member_state(25, 60, 0, steps=40, seed=5)
    Ct = f.tuple[7]
    assert k >= 5
    R = np.triu(Rt[:k, :k].T)
    assert np.abs(Q[:k] @ Q[:k].T - np.eye(k)).max() <= 1e-12  # orthonormal rows
    assert np.abs(Q[:k].T @ R - Ct[act[:k]].T).max() <= 1e-12 * np.abs(Ct).max()  # N_A = Q₁ᵀR
    assert np.abs(ri[:k] * np.diag(R) - 1).max() <= 1e-14
    # one more drop, in the middle: the factors still reproduce the remaining normals
    j = k // 2
    keep = np.delete(act[:k], j)
    d = np.empty(Q.shape[0])
    K._drop_col(Q, Rt, ri, k, j, act, lam, d)
    R = np.triu(Rt[:k - 1, :k - 1].T)
    assert np.array_equal(act[:k - 1], keep)
    assert np.abs(Q[:k - 1].T @ R - Ct[keep].T).max() <= 1e-12 * np.abs(Ct).max()
    assert np.abs(ri[:k - 1] * np.diag(R) - 1).max() <= 1e-14
    x = np.random.default_rng(1).standard_normal(k - 1)
    want = np.linalg.solve(R, x)
    K._rsolve_t(Rt, ri, k - 1, x)
    assert np.abs(x - want).max() <= 1e-10 * (1 + np.abs(want).max())


@pytest.mark.parametrize("n, m, p, active", [(10, 20, 2, 0.15), (100, 60, 0, 0.3), (40, 100, 0, 0.3),
                                             (50, 100, 30, 0.3), (16, 64, 0, 0.15)])
def test_sizes_beyond_the_bench_are_exact_with_exact_gradients(n, m, p, active):
    H, q, G, h, E, b = _qp(6, n, m, p, seed=7 * n + m + p, active=active)
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(2), dtype=f64)
    args = [None if x is None else x.clone().requires_grad_() for x in (q, h, b)]
    z, info = solve_qp(H, args[0], G, args[1], E, args[2], return_info=True, options=KERNEL)
    assert info.path == "dual-kernel" and not bool(info.fallback.any()) and bool((info.status == SOLVED).all())
    zr, act = batch_reference(H, q, G, h, E, b)
    # a fixture with unique gradients: at most n − p active rows, none of them weakly active
    assert all(a.sum() <= n - p for a in act) and float(info.lam[info.active].min()) > 1e-6
    assert info.active.any(1).all() and (~info.active).any(1).all()  # both branches
    assert _rel(z.detach(), zr) <= 1e-10
    (z * w).sum().backward()
    for got, ref in zip(args, _kkt_grads(H, q, G, h, E, b, w, act)):
        if got is not None:
            assert _rel(got.grad, ref) <= 1e-8


def test_same_bits_at_one_two_and_three_threads():
    H, q, G, h, E, b = _qp(30, 40, 80, 0, seed=11)
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(4), dtype=f64)
    out = []
    for t in (1, 2, 3):
        qx = q.clone().requires_grad_()
        z = solve_qp(H, qx, G, h, E, b, options=KERNEL.replace(threads=t))
        (z * w).sum().backward()
        out.append((z.detach(), qx.grad))
    for z, g in out[1:]:
        assert torch.equal(z, out[0][0]) and torch.equal(g, out[0][1])
