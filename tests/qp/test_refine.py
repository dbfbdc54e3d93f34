"""An ill-conditioned H (cond ≈ 6e8, the DeePC structure: a large low-rank part plus a small
ridge): solve_qp is as accurate as float64 allows, i.e. within 2× of an LU solve of the full
KKT system with one refinement step (the exported numpy reader's method), both measured against
a 30-digit mpmath solve; well-conditioned problems are not refined (bit for bit)."""

import mpmath as mp
import numpy as np
import pytest
import torch

from e2eqp_cli.qp import SOLVED, SolverOptions, solve_qp

f64 = torch.float64


def _deepc_like(M=6, n=30, r=8, p=3, lg=1e-4, ly=1e3):
    g = torch.Generator().manual_seed(0)
    Yf = torch.randn(r, n, generator=g, dtype=f64)
    Yp = torch.randn(r, n, generator=g, dtype=f64)
    H = 2 * (Yf.T @ Yf + ly * Yp.T @ Yp + lg * torch.eye(n, dtype=f64))
    H = 0.5 * (H + H.T)
    E = torch.randn(p, n, generator=g, dtype=f64)
    q = -2 * ly * torch.randn(M, r, generator=g, dtype=f64) @ Yp
    b = torch.randn(M, p, generator=g, dtype=f64)
    return H, q, E, b


def _kkt(H, E):
    p = E.shape[0]
    return np.block([[H, E.T], [E, np.zeros((p, p))]])


@pytest.mark.parametrize("eliminate", [True, False])
def test_ill_conditioned_equality_qp_is_as_accurate_as_lu_with_refinement(eliminate):
    H, q, E, b = _deepc_like()
    assert np.linalg.cond(H.numpy()) > 1e8
    K = _kkt(H.numpy(), E.numpy())
    mp.mp.dps = 30
    Km = mp.matrix(K.tolist())
    n = H.shape[0]
    z, info = solve_qp(H, q, E=E, b=b, return_info=True, options=SolverOptions(eliminate=eliminate))
    assert (info.status == SOLVED).all()
    err, err_lu = 0.0, 0.0
    for i in range(q.shape[0]):
        rhs = np.concatenate([-q[i].numpy(), b[i].numpy()])
        s = mp.lu_solve(Km, mp.matrix(rhs.tolist()))
        ze = np.array([float(s[j]) for j in range(n)])
        lu = np.linalg.solve(K, rhs)
        lu += np.linalg.solve(K, rhs - K @ lu)
        scale = np.abs(ze).max()
        err = max(err, np.abs(z[i].numpy() - ze).max() / scale)
        err_lu = max(err_lu, np.abs(lu[:n] - ze).max() / scale)
    assert err <= 2.0 * err_lu + 1e-14, (err, err_lu)


def test_only_an_ill_conditioned_float64_batch_is_refined():
    from e2eqp_cli.qp import _refine
    from e2eqp_cli.qp._checks import validate

    H, q, E, b = _deepc_like(lg=10.0, ly=1.0)
    assert np.linalg.cond(H.numpy()) < _refine.REFINE_COND
    assert not _refine.needs_refinement(validate(H, q, None, None, E, b, None))
    Hi, qi, Ei, bi = _deepc_like()
    assert _refine.needs_refinement(validate(Hi, qi, None, None, Ei, bi, None))
    f32 = [x.float() for x in (Hi, qi, Ei, bi)]
    assert not _refine.needs_refinement(validate(f32[0], f32[1], None, None, f32[2], f32[3], None))
    # without equalities (a condensed MPC, e.g. the lander's): not refined, however ill-conditioned
    Gi = torch.cat([torch.eye(Hi.shape[0]), -torch.eye(Hi.shape[0])]).double()
    hi = torch.ones(qi.shape[0], 2 * Hi.shape[0], dtype=torch.float64)
    assert not _refine.needs_refinement(validate(Hi, qi, Gi, hi, None, None, None))
    # the well-conditioned one is exact to rounding without refinement
    z = solve_qp(H, q, E=E, b=b, options=SolverOptions(eliminate=False))
    ze = np.linalg.solve(_kkt(H.numpy(), E.numpy()), np.concatenate([-q.numpy(), b.numpy()], 1).T).T[:, :H.shape[0]]
    assert float(np.abs(z.numpy() - ze).max()) <= 1e-12 * (1 + np.abs(ze).max())


def test_a_batch_of_kkt_systems_solves_only_the_members_that_factor(monkeypatch):
    # `_refine._lu_solve`: a singular K member is left unsolved (NaN, not fine), the others match
    # numpy's solve; an LU factorization that raises (torch's lu_solve did, on a singular member at
    # 2 threads) leaves every member unrefined instead of raising to the caller
    from e2eqp_cli.qp import _refine

    g = torch.Generator().manual_seed(4)
    K = torch.randn(3, 5, 5, generator=g, dtype=f64)
    K[1, :, 0] = 0.0  # singular
    rhs = torch.randn(3, 5, 2, generator=g, dtype=f64)
    ds, fine = _refine._lu_solve(K, rhs)
    assert fine.tolist() == [True, False, True] and bool(torch.isnan(ds[1]).all())
    for i in (0, 2):
        assert np.allclose(ds[i].numpy(), np.linalg.solve(K[i].numpy(), rhs[i].numpy()), rtol=1e-12, atol=1e-12)

    def raises(*a, **k):
        raise RuntimeError("Pivots given to lu_solve must all be greater or equal to 1")

    monkeypatch.setattr(torch.linalg, "lu_factor_ex", raises)
    ds, fine = _refine._lu_solve(K, rhs)
    assert not bool(fine.any()) and bool(torch.isnan(ds).all())
