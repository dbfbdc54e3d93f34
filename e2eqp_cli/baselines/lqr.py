"""LQR / H2 baselines: infinite-horizon dlqr, the N-step Riccati gain of an unconstrained MPC.

Convention throughout: ``u = -K x``.
"""

from __future__ import annotations

import control
import numpy as np

from e2eqp_cli.baselines._checks import as_weight, check_plant
from e2eqp_cli.errors import SolverError


def dlqr(A, B, Q, R):
    """Infinite-horizon discrete LQR: minimize ``sum_k x_kᵀ Q x_k + u_kᵀ R u_k``.

    Uses python-control's ``dlqr``; ``P`` solves the DARE
    ``P = Q + Aᵀ P A - Aᵀ P B (R + Bᵀ P B)^{-1} Bᵀ P A`` and ``K = (R + Bᵀ P B)^{-1} Bᵀ P A``.

    Args:
        A: (n, n).  B: (n, m).  Q: (n, n) PSD.  R: (m, m) PD.

    Returns:
        ``(K, P)``: gain (m, n) and the stabilizing DARE solution (n, n).
    """
    A, B = check_plant(A, B)
    n, m = B.shape
    Q = as_weight("Q", Q, n, definite=False)
    R = as_weight("R", R, m, definite=True)
    try:
        K, P, _ = control.dlqr(A, B, Q, R)
    except Exception as exc:  # python-control raises ValueError/LinAlgError on no solution
        raise SolverError(f"dlqr: no stabilizing DARE solution ({exc}).") from exc
    return np.asarray(K, dtype=np.float64), np.asarray(P, dtype=np.float64)


def finite_horizon_gain(A, B, Q, R, P, N: int) -> np.ndarray:
    """First-step gain of the N-step LQR problem with terminal weight ``P``.

    This is the feedback ``u_0 = -K x`` of the unconstrained MPC QP

        min  sum_{t=0}^{N-1} (x_tᵀ Q x_t + u_tᵀ R u_t) + x_Nᵀ P x_N
        s.t. x_0 = x,  x_{t+1} = A x_t + B u_t,

    obtained by the backward Riccati recursion ``P_N = P``,
    ``K_t = (R + Bᵀ P_{t+1} B)^{-1} Bᵀ P_{t+1} A``, ``P_t = Q + Aᵀ P_{t+1} (A - B K_t)``.

    Args:
        A: (n, n).  B: (n, m).  Q, P: (n, n) PSD.  R: (m, m) PD.  N: horizon, ``N >= 1``.

    Returns:
        ``K_0``, shape (m, n).
    """
    A, B = check_plant(A, B)
    n, m = B.shape
    Q = as_weight("Q", Q, n, definite=False)
    R = as_weight("R", R, m, definite=True)
    Pt = as_weight("P", P, n, definite=False)
    if int(N) != N or N < 1:
        raise ValueError(f"Expected horizon N to be an integer >= 1, got {N!r}.")
    K = None
    for _ in range(int(N)):
        S = R + B.T @ Pt @ B
        K = np.linalg.solve(S, B.T @ Pt @ A)
        Pt = Q + A.T @ Pt @ (A - B @ K)
        Pt = 0.5 * (Pt + Pt.T)
    return K


def h2_optimal_gain(A, B, Bw, Qe, Re) -> np.ndarray:
    """H2-optimal static state feedback for ``w -> e = [Qe^{1/2} x; Re^{1/2} u]``.

    With full state feedback and no feedthrough from ``w``, ``||T_{ew}(K)||_2^2 =
    tr(Bwᵀ P_K Bw)`` where ``P_K = Q_e + Kᵀ R_e K + (A-BK)ᵀ P_K (A-BK)``; the LQR gain minimizes
    ``P_K`` in the matrix order, hence for every ``Bw``: ``K_H2 = dlqr(A, B, Qe, Re)``.
    ``Bw`` is only checked for shape.

    Returns:
        ``K``, shape (m, n).
    """
    A, B, Bw = check_plant(A, B, Bw)
    K, _ = dlqr(A, B, Qe, Re)
    return K
