"""Common-Lyapunov LMI design over the double-integrator family: the certificate is a bound."""

import numpy as np
import pytest

from e2eqp_cli.baselines import (
    closed_loop,
    double_integrator,
    family_grid,
    family_vertices,
    hinf_norm,
    hinf_state_feedback,
    lmi_hinf_family,
    worst_case_hinf,
)
from e2eqp_cli.errors import ShapeError

QE, RE = np.eye(2), np.eye(1)


@pytest.fixture(scope="module")
def family_design():
    _, _, Bw = double_integrator()
    K, gamma = lmi_hinf_family(family_vertices(), Bw, QE, RE)
    return Bw, K, gamma


def test_family_helpers():
    A, B, Bw = double_integrator(b=1.3, c=0.5)
    np.testing.assert_allclose(A, [[1.0, 0.1], [0.0, 0.95]])
    np.testing.assert_allclose(B, 1.3 * Bw)
    np.testing.assert_allclose(Bw, [[0.005], [0.1]])
    verts = family_vertices((0.7, 1.3), (0.0, 0.5))
    assert len(verts) == 4
    np.testing.assert_allclose(verts[1][0], double_integrator(0.7, 0.5)[0])
    np.testing.assert_allclose(verts[2][1], double_integrator(1.3, 0.0)[1])
    plants, params = family_grid(n_b=3, n_c=5, return_params=True)
    assert len(plants) == 15 and params.shape == (15, 2)
    np.testing.assert_allclose(params[7], [1.0, 0.25])  # b outer, c inner
    np.testing.assert_allclose(plants[7][0], double_integrator(1.0, 0.25)[0])
    np.testing.assert_allclose(plants[7][1], double_integrator(1.0, 0.25)[1])


def test_certificate_bounds_true_worst_case_on_fine_grid(family_design):
    Bw, K, gamma = family_design
    grid = family_grid(n_b=15, n_c=15)
    worst, i = worst_case_hinf(K, grid, Bw, QE, RE)
    assert np.isfinite(worst)
    assert worst <= gamma * (1 + 1e-6)
    assert hinf_norm(*closed_loop(*grid[i], Bw, K, QE, RE)) == worst
    # and it is not vacuous: the worst plant comes close to it
    assert worst >= 0.9 * gamma


def test_certificate_exceeds_every_vertex_optimum(family_design):
    Bw, _, gamma = family_design
    for A, B in family_vertices():
        _, gamma_vertex = hinf_state_feedback(A, B, Bw, QE, RE)
        assert gamma >= gamma_vertex * (1 - 1e-6)


def test_worst_case_is_the_maximum(family_design):
    Bw, K, _ = family_design
    plants = family_grid(n_b=3, n_c=3)
    norms = [hinf_norm(*closed_loop(A, B, Bw, K, QE, RE)) for A, B in plants]
    worst, i, w = worst_case_hinf(K, plants, Bw, QE, RE, return_omega=True)
    assert worst == max(norms) and i == int(np.argmax(norms)) and 0 <= w <= np.pi
    # an unstable member makes the worst case infinite
    assert worst_case_hinf(np.array([[-1.0, 0.0]]), plants, Bw, QE, RE)[0] == np.inf


def test_lmi_errors():
    _, _, Bw = double_integrator()
    with pytest.raises(ValueError, match=r"Expected at least one plant"):
        lmi_hinf_family([], Bw, QE, RE)
    with pytest.raises(ShapeError, match=r"Expected plant 1 to have A \(2, 2\) and B \(2, 1\)"):
        lmi_hinf_family([double_integrator()[:2], (np.eye(2), np.ones((2, 2)))], Bw, QE, RE)
    with pytest.raises(ShapeError, match=r"Expected plant 0 to be a pair \(A, B\), got 3 items"):
        lmi_hinf_family([double_integrator()], Bw, QE, RE)
    with pytest.raises(ShapeError, match=r"Expected b_range to be \(low, high\)"):
        family_vertices((1.3, 0.7))
    with pytest.raises(ShapeError, match=r"Expected K to have 1 rows"):
        worst_case_hinf(np.ones((2, 2)), family_vertices(), Bw, QE, RE)
