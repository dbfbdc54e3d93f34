"""Classical baselines computed independently of the learning code (numpy, float64).

Convention everywhere: ``u = -K x``; performance ``e = [Qe^{1/2} x; Re^{1/2} u]``; norms are
not squared; frequencies in rad/sample on [0, pi].
"""

from e2eqp_cli.baselines.bryson import bryson_weights
from e2eqp_cli.baselines.hinf import hinf_riccati, hinf_state_feedback
from e2eqp_cli.baselines.lmi import (
    double_integrator,
    family_grid,
    family_vertices,
    lmi_hinf_family,
    worst_case_hinf,
)
from e2eqp_cli.baselines.lqr import dlqr, finite_horizon_gain, h2_optimal_gain
from e2eqp_cli.baselines.norms import closed_loop, freq_gain, h2_norm, hinf_norm, is_stable

__all__ = [
    "bryson_weights",
    "closed_loop",
    "dlqr",
    "double_integrator",
    "family_grid",
    "family_vertices",
    "finite_horizon_gain",
    "freq_gain",
    "h2_norm",
    "h2_optimal_gain",
    "hinf_norm",
    "hinf_riccati",
    "hinf_state_feedback",
    "is_stable",
    "lmi_hinf_family",
    "worst_case_hinf",
]
