"""H-infinity static state feedback on a nominal plant via the discrete game Riccati equation.

Problem: for ``x_{k+1} = A x_k + B u_k + Bw w_k``, ``e_k = [Qe^{1/2} x_k; Re^{1/2} u_k]`` and
``u_k = -K x_k`` (``u_k`` does not see ``w_k``), find the smallest ``gamma`` such that some
stabilizing ``K`` gives ``||T_{ew}(K)||_inf < gamma``.

Formulas (dynamic game ``sum_k ||e_k||^2 - gamma^2 ||w_k||^2``, minimizer ``u`` plays first;
Başar & Bernhard 1995, Stoorvogel 1992). With ``Bt = [B, Bw]`` and ``Rt = diag(Re, -gamma^2 I)``
the game DARE is

    P = Qe + Aᵀ P A - Aᵀ P Bt (Rt + Btᵀ P Bt)^{-1} Btᵀ P A.

``gamma`` is *feasible* (a static gain with ``||T||_inf < gamma`` exists) iff it has a solution
with

    (a) P = Pᵀ ⪰ 0,
    (b) gamma^2 I - Bwᵀ P Bw ≻ 0          (the maximizing player's problem is concave),
    (c) P stabilizing: A - Bt (Rt + Btᵀ P Bt)^{-1} Btᵀ P A is Schur,

and then, eliminating the worst ``w`` first (``P̄ = P + P Bw (gamma^2 I - Bwᵀ P Bw)^{-1} Bwᵀ P``),

    K = (Re + Bᵀ P̄ B)^{-1} Bᵀ P̄ A,

which is stabilizing and achieves ``||T_{ew}(K)||_inf < gamma``. Feasibility is monotone in
``gamma``, so ``gamma_min`` is found by bisection.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from e2eqp_cli.baselines._checks import as_weight, check_plant, spectral_radius
from e2eqp_cli.baselines.lqr import dlqr
from e2eqp_cli.baselines.norms import closed_loop, hinf_norm
from e2eqp_cli.errors import SolverError


def hinf_riccati(A, B, Bw, Qe, Re, gamma: float):
    """Solve the game DARE at ``gamma`` and check the existence conditions (a)–(c).

    Args:
        A: (n, n).  B: (n, m).  Bw: (n, n_w).  Qe: (n, n) PSD.  Re: (m, m) PD.  gamma > 0.

    Returns:
        ``(K, P)`` (shapes (m, n), (n, n)) when ``gamma`` is feasible, else ``None``.
    """
    A, B, Bw = check_plant(A, B, Bw)
    n, m = B.shape
    nw = Bw.shape[1]
    Qe = as_weight("Qe", Qe, n, definite=False)
    Re = as_weight("Re", Re, m, definite=True)
    if not (gamma > 0 and math.isfinite(gamma)):
        raise ValueError(f"Expected gamma to be positive and finite, got {gamma!r}.")
    return _game_riccati(A, B, Bw, Qe, Re, float(gamma), n, m, nw)


def _game_riccati(A, B, Bw, Qe, Re, gamma, n, m, nw):
    Bt = np.hstack([B, Bw])
    Rt = scipy.linalg.block_diag(Re, -(gamma**2) * np.eye(nw))
    try:
        P = scipy.linalg.solve_discrete_are(A, Bt, Qe, Rt)
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not np.all(np.isfinite(P)):
        return None
    scale = max(1.0, np.abs(P).max())
    if np.abs(P - P.T).max() > 1e-8 * scale:
        return None
    P = 0.5 * (P + P.T)
    # (a) P ⪰ 0
    if np.linalg.eigvalsh(P).min() < -1e-9 * scale:
        return None
    # (b) gamma^2 I - Bwᵀ P Bw ≻ 0
    W = gamma**2 * np.eye(nw) - Bw.T @ P @ Bw
    if np.linalg.eigvalsh(0.5 * (W + W.T)).min() <= 1e-12 * gamma**2:
        return None
    # (c) stabilizing for the saddle-point closed loop
    S = Rt + Bt.T @ P @ Bt
    try:
        F = np.linalg.solve(S, Bt.T @ P @ A)
    except np.linalg.LinAlgError:
        return None
    if spectral_radius(A - Bt @ F) >= 1.0:
        return None
    res = Qe + A.T @ P @ A - A.T @ P @ Bt @ F - P
    if np.abs(res).max() > 1e-7 * scale:
        return None
    Pbar = P + P @ Bw @ np.linalg.solve(W, Bw.T @ P)
    K = np.linalg.solve(Re + B.T @ Pbar @ B, B.T @ Pbar @ A)
    if spectral_radius(A - B @ K) >= 1.0:
        return None
    return K, P


def hinf_state_feedback(A, B, Bw, Qe, Re, tol: float = 1e-9, max_iter: int = 200):
    """Minimal ``gamma`` of static state feedback ``u = -K x`` and its gain (bisection).

    Bisection on feasibility of the game DARE (see module docstring) between ``0`` and a
    feasible upper bound (the true H∞ norm of the LQR gain, slightly inflated), in
    ``log gamma`` until ``(hi - lo) / hi <= tol``.

    Returns:
        ``(K, gamma_min)``: ``gamma_min`` is the smallest feasible ``gamma`` found (an upper
        bound within ``tol`` relative of the infimum) and ``K`` its gain, so
        ``||T_{ew}(K)||_inf <= gamma_min``.

    Raises:
        SolverError: no feasible upper bound was found.
    """
    A, B, Bw = check_plant(A, B, Bw)
    n, m = B.shape
    nw = Bw.shape[1]
    Qe = as_weight("Qe", Qe, n, definite=False)
    Re = as_weight("Re", Re, m, definite=True)
    if not (0 < tol < 1):
        raise ValueError(f"Expected tol in (0, 1), got {tol!r}.")
    K_lqr, _ = dlqr(A, B, Qe, Re)
    hi = hinf_norm(*closed_loop(A, B, Bw, K_lqr, Qe, Re)) * (1.0 + 1e-6)
    best = _game_riccati(A, B, Bw, Qe, Re, hi, n, m, nw)
    for _ in range(20):
        if best is not None:
            break
        hi *= 2.0
        best = _game_riccati(A, B, Bw, Qe, Re, hi, n, m, nw)
    if best is None:
        raise SolverError("hinf_state_feedback: the game Riccati equation has no feasible gamma.")
    lo = 0.0
    for _ in range(max_iter):
        if hi - lo <= tol * hi:
            break
        mid = math.sqrt(lo * hi) if lo > 0 else 0.5 * hi
        sol = _game_riccati(A, B, Bw, Qe, Re, mid, n, m, nw)
        if sol is None:
            lo = mid
        else:
            hi, best = mid, sol
    return best[0], float(hi)
