"""Fixtures for the baseline tests: the paper's double integrator and random test systems."""

import numpy as np
import pytest

from e2eqp_cli.baselines import double_integrator


@pytest.fixture
def di():
    """Nominal double integrator (dt = 0.1) with Qe = I, Re = 1: (A, B, Bw, Qe, Re)."""
    A, B, Bw = double_integrator()
    return A, B, Bw, np.eye(2), np.eye(1)


def random_stable(rng, n, n_in, n_out, radius=0.95, feedthrough=True):
    """A random Schur-stable (A, B, C, D), spectral radius exactly ``radius``."""
    A = rng.standard_normal((n, n))
    A *= radius / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, n_in))
    C = rng.standard_normal((n_out, n))
    D = 0.3 * rng.standard_normal((n_out, n_in)) if feedthrough else np.zeros((n_out, n_in))
    return A, B, C, D


def lightly_damped(rng, n_modes, n_in, n_out):
    """Random MIMO system with ``n_modes`` lightly damped oscillatory modes (sharp peaks)."""
    n = 2 * n_modes
    A = np.zeros((n, n))
    for i in range(n_modes):
        r, th = rng.uniform(0.9, 0.99), rng.uniform(0.1, 3.0)
        A[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = r * np.array(
            [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
        )
    T = rng.standard_normal((n, n)) + 3 * np.eye(n)
    A = T @ A @ np.linalg.inv(T)
    return (
        A,
        rng.standard_normal((n, n_in)),
        rng.standard_normal((n_out, n)),
        0.1 * rng.standard_normal((n_out, n_in)),
    )
