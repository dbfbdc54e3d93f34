"""dlqr, the N-step MPC gain and the H2-optimal gain against independent computations."""

import numpy as np
import pytest
import scipy.linalg

from e2eqp_cli.baselines import (
    closed_loop,
    dlqr,
    finite_horizon_gain,
    h2_norm,
    h2_optimal_gain,
    is_stable,
)
from e2eqp_cli.errors import ShapeError


@pytest.fixture
def mimo():
    rng = np.random.default_rng(3)
    A = rng.standard_normal((4, 4)) * 0.6
    B = rng.standard_normal((4, 2))
    M = rng.standard_normal((4, 4))
    Q = M @ M.T + 0.1 * np.eye(4)
    R = np.diag([0.5, 2.0])
    return A, B, Q, R


def condensed_mpc_gain(A, B, Q, R, P, N):
    """First-step gain of the N-step MPC by brute force: states eliminated, least squares.

    x_t = A^t x + sum_{s<t} A^{t-1-s} B u_s, so the cost is Uᵀ H U + 2 xᵀ Fᵀ U + const with
    U = [u_0; ...; u_{N-1}]; the minimizer is U = -H^{-1} F x and u_0 = -K x.
    """
    n, m = B.shape
    Sx = np.vstack([np.linalg.matrix_power(A, t) for t in range(N + 1)])
    Su = np.zeros(((N + 1) * n, N * m))
    for t in range(1, N + 1):
        for s in range(t):
            Su[t * n : (t + 1) * n, s * m : (s + 1) * m] = np.linalg.matrix_power(A, t - 1 - s) @ B
    Qbar = scipy.linalg.block_diag(*([Q] * N + [P]))
    Rbar = scipy.linalg.block_diag(*([R] * N))
    H = Su.T @ Qbar @ Su + Rbar
    F = Su.T @ Qbar @ Sx
    return np.linalg.solve(H, F)[:m]


def test_dlqr_matches_scipy_dare(mimo):
    A, B, Q, R = mimo
    K, P = dlqr(A, B, Q, R)
    P_ref = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K_ref = np.linalg.solve(R + B.T @ P_ref @ B, B.T @ P_ref @ A)
    np.testing.assert_allclose(K, K_ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(P, P_ref, rtol=1e-10, atol=1e-10)
    assert is_stable(A - B @ K)


def test_finite_horizon_hand_unrolled(mimo):
    A, B, Q, R = mimo
    Pf = np.diag([1.0, 2.0, 3.0, 4.0])
    K1 = np.linalg.solve(R + B.T @ Pf @ B, B.T @ Pf @ A)
    np.testing.assert_allclose(finite_horizon_gain(A, B, Q, R, Pf, 1), K1, rtol=1e-12)
    P1 = Q + A.T @ Pf @ A - A.T @ Pf @ B @ K1
    K2 = np.linalg.solve(R + B.T @ P1 @ B, B.T @ P1 @ A)
    np.testing.assert_allclose(finite_horizon_gain(A, B, Q, R, Pf, 2), K2, rtol=1e-10)


@pytest.mark.parametrize("N", [1, 2, 5, 12])
def test_finite_horizon_equals_condensed_mpc(mimo, di, N):
    for A, B, Q, R in (mimo, di[:2] + di[3:]):
        Pf = 0.5 * np.eye(A.shape[0])
        np.testing.assert_allclose(
            finite_horizon_gain(A, B, Q, R, Pf, N),
            condensed_mpc_gain(A, B, Q, R, Pf, N),
            rtol=1e-7,
            atol=1e-9,
        )


def test_finite_horizon_converges_to_dlqr(mimo, di):
    for A, B, Q, R in (mimo, di[:2] + di[3:]):
        K, _ = dlqr(A, B, Q, R)
        np.testing.assert_allclose(
            finite_horizon_gain(A, B, Q, R, np.zeros_like(Q), 2000), K, rtol=1e-9, atol=1e-10
        )


@pytest.mark.parametrize("N", [1, 3, 10])
def test_dare_terminal_cost_gives_dlqr_for_any_horizon(mimo, N):
    A, B, Q, R = mimo
    K, P = dlqr(A, B, Q, R)
    np.testing.assert_allclose(finite_horizon_gain(A, B, Q, R, P, N), K, rtol=1e-9, atol=1e-10)


def test_h2_optimal_gain_beats_perturbed_gains(di):
    A, B, Bw, Qe, Re = di
    K = h2_optimal_gain(A, B, Bw, Qe, Re)
    h2 = h2_norm(*closed_loop(A, B, Bw, K, Qe, Re))
    _, P = dlqr(A, B, Qe, Re)
    assert h2 == pytest.approx(np.sqrt(np.trace(Bw.T @ P @ Bw)), rel=1e-10)
    rng = np.random.default_rng(0)
    n_stable = 0
    for _ in range(200):
        Kp = K * (1 + 0.3 * rng.standard_normal(K.shape))
        cl = closed_loop(A, B, Bw, Kp, Qe, Re)
        if is_stable(cl[0]):
            n_stable += 1
            assert h2_norm(*cl) >= h2 * (1 - 1e-12)
    assert n_stable > 100


def test_h2_optimal_gain_mimo_with_general_bw(mimo):
    A, B, Q, R = mimo
    Bw = np.random.default_rng(5).standard_normal((4, 3))
    K = h2_optimal_gain(A, B, Bw, Q, R)
    h2 = h2_norm(*closed_loop(A, B, Bw, K, Q, R))
    rng = np.random.default_rng(1)
    for _ in range(50):
        Kp = K + 0.05 * rng.standard_normal(K.shape)
        cl = closed_loop(A, B, Bw, Kp, Q, R)
        if is_stable(cl[0]):
            assert h2_norm(*cl) >= h2 * (1 - 1e-12)


def test_lqr_errors(mimo):
    A, B, Q, R = mimo
    with pytest.raises(ValueError, match=r"Expected horizon N to be an integer >= 1, got 0"):
        finite_horizon_gain(A, B, Q, R, Q, 0)
    with pytest.raises(ShapeError, match=r"Expected B to have 4 rows, got shape \(3, 2\)"):
        dlqr(A, B[:3], Q, R)
    with pytest.raises(ShapeError, match=r"Expected R to have shape \(2, 2\), got \(1, 1\)"):
        dlqr(A, B, Q, np.eye(1))
    with pytest.raises(ValueError, match=r"Expected Q to be symmetric"):
        dlqr(A, B, Q + np.triu(np.ones((4, 4)), 1), R)
    with pytest.raises(ShapeError, match=r"Expected Bw to have 4 rows"):
        h2_optimal_gain(A, B, np.ones((2, 1)), Q, R)
