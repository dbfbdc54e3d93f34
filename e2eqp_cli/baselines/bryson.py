"""Bryson's rule: diagonal LQR/MPC weights from the largest acceptable deviations.

Bryson & Ho (1975): choose ``Q_ii = 1 / (x_i,max)^2`` and ``R_jj = 1 / (u_j,max)^2`` so that
each term of ``xᵀ Q x + uᵀ R u`` equals 1 when its variable sits at its largest acceptable
value. A deviation of ``inf`` means "not penalized" (weight 0, allowed for states only, since
``R`` must stay positive definite).
"""

from __future__ import annotations

import numpy as np

from e2eqp_cli.errors import ShapeError


def _deviations(name, d, allow_inf):
    d = np.atleast_1d(np.asarray(d, dtype=np.float64))
    if d.ndim != 1 or d.size == 0:
        raise ShapeError(
            f"Expected {name} to be a scalar or a non-empty 1-D sequence, got shape {d.shape}."
        )
    if np.any(np.isnan(d)) or np.any(d <= 0) or (not allow_inf and np.any(np.isinf(d))):
        allowed = "positive (inf allowed)" if allow_inf else "positive and finite"
        raise ValueError(f"Expected every entry of {name} to be {allowed}, got {d.tolist()}.")
    return d


def bryson_weights(max_state_dev, max_input_dev):
    """Diagonal weights ``Q = diag(1 / max_state_dev^2)``, ``R = diag(1 / max_input_dev^2)``.

    Args:
        max_state_dev: (n,) or scalar, largest acceptable deviation of each state (``inf``:
            weight 0).
        max_input_dev: (m,) or scalar, largest acceptable deviation of each input (finite).

    Returns:
        ``(Q, R)``, shapes (n, n) and (m, m).
    """
    xs = _deviations("max_state_dev", max_state_dev, allow_inf=True)
    us = _deviations("max_input_dev", max_input_dev, allow_inf=False)
    return np.diag(1.0 / xs**2), np.diag(1.0 / us**2)
