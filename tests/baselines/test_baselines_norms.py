"""Closed-loop norms against independent computations (impulse sums, dense sweeps, closed forms)."""

import numpy as np
import pytest
from conftest import lightly_damped, random_stable

from e2eqp_cli.baselines import closed_loop, freq_gain, h2_norm, hinf_norm
from e2eqp_cli.baselines.norms import _unit_circle_frequencies
from e2eqp_cli.errors import ShapeError


def first_order(a):
    return np.array([[a]]), np.array([[1.0]]), np.array([[1.0]]), np.zeros((1, 1))


def test_closed_loop_formula(di):
    A, B, Bw, Qe, Re = di
    K = np.array([[0.5, 1.2]])
    Qe = np.diag([4.0, 9.0])
    Re = 2.0 * np.eye(1)
    Acl, Bcl, Ccl, Dcl = closed_loop(A, B, Bw, K, Qe, Re)
    np.testing.assert_allclose(Acl, A - B @ K)
    np.testing.assert_allclose(Bcl, Bw)
    np.testing.assert_allclose(Ccl, np.vstack([np.diag([2.0, 3.0]), -np.sqrt(2.0) * K]))
    assert Dcl.shape == (3, 1) and not Dcl.any()
    # the output is e = [Qe^{1/2} x; Re^{1/2} u] with u = -K x: ||e||^2 = xᵀQx + uᵀRu
    x = np.array([0.3, -0.7])
    u = -K @ x
    assert np.isclose(np.sum((Ccl @ x) ** 2), x @ Qe @ x + u @ Re @ u)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_h2_norm_matches_impulse_response_sum(seed):
    rng = np.random.default_rng(seed)
    A, B, C, D = random_stable(rng, 4, 2, 3, radius=0.9)
    total, Ak_B = np.sum(D**2), B.copy()
    for _ in range(2000):  # 0.9^2000 is far below float64 resolution
        total += np.sum((C @ Ak_B) ** 2)
        Ak_B = A @ Ak_B
    assert h2_norm(A, B, C, D) == pytest.approx(np.sqrt(total), rel=1e-10)


@pytest.mark.parametrize("a", [0.5, -0.8, 0.99, 0.0])
def test_first_order_closed_forms(a):
    # G(z) = 1/(z - a): ||G||_inf = 1/(1 - |a|) (at ω = 0 or pi), ||G||_2 = 1/sqrt(1 - a^2)
    sys = first_order(a)
    gamma, w = hinf_norm(*sys, return_omega=True)
    assert gamma == pytest.approx(1.0 / (1.0 - abs(a)), rel=1e-12)
    if a != 0:
        assert w == pytest.approx(0.0 if a > 0 else np.pi, abs=1e-6)
    assert h2_norm(*sys) == pytest.approx(1.0 / np.sqrt(1.0 - a * a), rel=1e-12)
    omegas = np.linspace(0, np.pi, 7)
    np.testing.assert_allclose(freq_gain(*sys, omegas), 1.0 / np.abs(np.exp(1j * omegas) - a))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_hinf_norm_matches_dense_sweep(seed):
    rng = np.random.default_rng(seed)
    A, B, C, D = lightly_damped(rng, 3, 2, 3)
    omegas = np.linspace(0.0, np.pi, 400_001)
    sweep = freq_gain(A, B, C, D, omegas).max()
    gamma = hinf_norm(A, B, C, D)
    # a sweep can only underestimate; the sweep spacing bounds by how much
    assert sweep <= gamma * (1 + 1e-12)
    assert gamma == pytest.approx(sweep, rel=1e-5)
    # the pencil iteration alone (a 3-point grid) finds the same peak
    assert hinf_norm(A, B, C, D, n_grid=3) == pytest.approx(gamma, rel=1e-9)


def test_hinf_norm_is_a_certified_upper_bound():
    rng = np.random.default_rng(7)
    A, B, C, D = random_stable(rng, 5, 2, 2, radius=0.97)
    gamma = hinf_norm(A, B, C, D)
    # just above the norm no frequency has singular value gamma; just below, some do
    assert _unit_circle_frequencies(A, B, C, D, gamma * (1 + 1e-6), 1e-7).size == 0
    assert _unit_circle_frequencies(A, B, C, D, gamma * (1 - 1e-6), 1e-7).size > 0


def test_pencil_frequencies_match_closed_form():
    # |1/(e^{jω} - a)| = gamma  <=>  cos ω = (1 + a^2 - 1/gamma^2) / (2a)
    a, gamma = 0.6, 1.5
    w = _unit_circle_frequencies(*first_order(a), gamma, 1e-7)
    expected = np.arccos((1 + a * a - 1 / gamma**2) / (2 * a))
    np.testing.assert_allclose(w, [expected, expected], rtol=1e-10)


def test_unstable_closed_loop_gives_inf(di):
    A, B, Bw, Qe, Re = di
    K = np.array([[-1.0, 0.0]])  # positive feedback on position
    cl = closed_loop(A, B, Bw, K, Qe, Re)
    assert h2_norm(*cl) == np.inf
    assert hinf_norm(*cl) == np.inf
    assert np.all(freq_gain(*cl, [0.1, 1.0]) == np.inf)
    # the open-loop double integrator is marginally stable: also inf
    assert hinf_norm(*closed_loop(A, B, Bw, np.zeros((1, 2)), Qe, Re)) == np.inf


def test_shape_errors(di):
    A, B, Bw, Qe, Re = di
    with pytest.raises(ShapeError, match=r"Expected K to have 2 columns, got shape \(1, 3\)"):
        closed_loop(A, B, Bw, np.ones((1, 3)), Qe, Re)
    with pytest.raises(ShapeError, match=r"Expected Bw to have 2 rows"):
        closed_loop(A, B, np.ones((3, 1)), np.ones((1, 2)), Qe, Re)
    with pytest.raises(ShapeError, match=r"Expected A to be square"):
        closed_loop(np.ones((2, 3)), B, Bw, np.ones((1, 2)), Qe, Re)
    with pytest.raises(ShapeError, match=r"Expected Qe to have shape \(2, 2\)"):
        closed_loop(A, B, Bw, np.ones((1, 2)), np.eye(3), Re)
    with pytest.raises(ValueError, match=r"Expected Re to be positive definite"):
        closed_loop(A, B, Bw, np.ones((1, 2)), Qe, np.zeros((1, 1)))
    with pytest.raises(ShapeError, match=r"Expected Dcl to have 1 columns"):
        hinf_norm(A, Bw, np.eye(2), np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"Expected omegas to be 1-D"):
        freq_gain(*first_order(0.5), np.zeros((2, 2)))
