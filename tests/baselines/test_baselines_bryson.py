"""Bryson's rule in closed form."""

import numpy as np
import pytest

from e2eqp_cli.baselines import bryson_weights
from e2eqp_cli.errors import ShapeError


def test_closed_form():
    Q, R = bryson_weights([0.1, 0.05, 2.0], [4.0, 0.5])
    np.testing.assert_allclose(Q, np.diag([100.0, 400.0, 0.25]))
    np.testing.assert_allclose(R, np.diag([1 / 16, 4.0]))
    # each term is 1 at the largest acceptable deviation
    x = np.array([0.0, 0.05, 0.0])
    assert x @ Q @ x == pytest.approx(1.0)


def test_scalars_and_unpenalized_states():
    Q, R = bryson_weights([0.1, np.inf], 2.0)
    np.testing.assert_allclose(Q, np.diag([100.0, 0.0]))
    assert R.shape == (1, 1) and R[0, 0] == pytest.approx(0.25)


def test_errors():
    with pytest.raises(ValueError, match=r"max_state_dev to be positive \(inf allowed\)"):
        bryson_weights([0.1, 0.0], [1.0])
    with pytest.raises(ValueError, match=r"max_input_dev to be positive and finite"):
        bryson_weights([0.1], [np.inf])
    with pytest.raises(ShapeError, match=r"max_input_dev to be a scalar or a non-empty 1-D"):
        bryson_weights([0.1], np.ones((2, 2)))
