"""H∞ state feedback by game-Riccati bisection against true norms and the LMI design."""

import numpy as np
import pytest

from e2eqp_cli.baselines import (
    closed_loop,
    hinf_norm,
    hinf_riccati,
    hinf_state_feedback,
    is_stable,
    lmi_hinf_family,
)


@pytest.fixture(scope="module")
def di_hinf():
    from e2eqp_cli.baselines import double_integrator

    A, B, Bw = double_integrator()
    Qe, Re = np.eye(2), np.eye(1)
    K, gamma = hinf_state_feedback(A, B, Bw, Qe, Re)
    return (A, B, Bw, Qe, Re), K, gamma


@pytest.fixture(scope="module")
def mimo_problem():
    rng = np.random.default_rng(11)
    A = rng.standard_normal((3, 3)) * 0.7
    B = rng.standard_normal((3, 2))
    Bw = rng.standard_normal((3, 2))
    return A, B, Bw, np.diag([1.0, 2.0, 0.5]), np.diag([1.0, 0.3])


def test_gain_achieves_gamma_min(di_hinf):
    plant, K, gamma = di_hinf
    assert is_stable(plant[0] - plant[1] @ K)
    assert hinf_norm(*closed_loop(*plant[:3], K, *plant[3:])) == pytest.approx(gamma, rel=1e-4)


def test_gamma_below_min_is_infeasible(di_hinf):
    plant, _, gamma = di_hinf
    assert hinf_riccati(*plant, gamma * (1 - 1e-4)) is None
    assert hinf_riccati(*plant, gamma * 0.5) is None
    sol = hinf_riccati(*plant, gamma * (1 + 1e-3))
    assert sol is not None
    K, P = sol
    # the gain at any feasible gamma achieves a norm below it
    assert hinf_norm(*closed_loop(*plant[:3], K, *plant[3:])) < gamma * (1 + 1e-3)
    assert np.linalg.eigvalsh(P).min() >= 0


def test_no_perturbed_gain_beats_gamma_min(di_hinf):
    plant, K, gamma = di_hinf
    rng = np.random.default_rng(2)
    for _ in range(100):
        Kp = K * (1 + 0.1 * rng.standard_normal(K.shape))
        assert hinf_norm(*closed_loop(*plant[:3], Kp, *plant[3:])) >= gamma * (1 - 1e-7)


def test_lmi_on_nominal_plant_matches_riccati(di_hinf):
    plant, K, gamma = di_hinf
    K_lmi, gamma_lmi = lmi_hinf_family([plant[:2]], *plant[2:])
    assert gamma_lmi == pytest.approx(gamma, rel=1e-4)
    assert hinf_norm(*closed_loop(*plant[:3], K_lmi, *plant[3:])) <= gamma_lmi * (1 + 1e-6)


def test_mimo_riccati_and_lmi_agree(mimo_problem):
    A, B, Bw, Qe, Re = mimo_problem
    K, gamma = hinf_state_feedback(A, B, Bw, Qe, Re)
    assert K.shape == (2, 3)
    assert hinf_norm(*closed_loop(A, B, Bw, K, Qe, Re)) == pytest.approx(gamma, rel=1e-4)
    assert hinf_riccati(A, B, Bw, Qe, Re, gamma * (1 - 1e-4)) is None
    _, gamma_lmi = lmi_hinf_family([(A, B)], Bw, Qe, Re)
    assert gamma_lmi == pytest.approx(gamma, rel=1e-4)


def test_hinf_errors(di_hinf):
    plant, _, _ = di_hinf
    with pytest.raises(ValueError, match=r"Expected gamma to be positive and finite, got -1"):
        hinf_riccati(*plant, -1.0)
    with pytest.raises(ValueError, match=r"Expected tol in \(0, 1\)"):
        hinf_state_feedback(*plant, tol=2.0)
