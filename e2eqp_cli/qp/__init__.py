"""Batched differentiable QP solver: ``z = solve_qp(H, q, G, h, E, b)`` (see :func:`solve_qp`)."""

from e2eqp_cli.qp import _numba_cache  # noqa: F401  (first: refreshes the kernel cache, see there)
from e2eqp_cli.qp.layer import solve_qp
from e2eqp_cli.qp.options import SolverOptions
from e2eqp_cli.qp.solver import DUAL_INFEASIBLE, MAX_ITER, PRIMAL_INFEASIBLE, SOLVED, QPInfo

__all__ = ["solve_qp", "SolverOptions", "QPInfo", "SOLVED", "MAX_ITER", "PRIMAL_INFEASIBLE", "DUAL_INFEASIBLE"]
