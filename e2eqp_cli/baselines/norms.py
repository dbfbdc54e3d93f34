"""Closed-loop system norms (discrete time), computed independently of the learning code.

The plant ``x_{k+1} = A x_k + B u_k + Bw w_k`` with performance output
``e_k = [Qe^{1/2} x_k; Re^{1/2} u_k]`` and state feedback ``u_k = -K x_k`` has the closed loop
from ``w`` to ``e``

    Acl = A - B K,   Bcl = Bw,   Ccl = [Qe^{1/2}; -Re^{1/2} K],   Dcl = 0.

Norms are *not squared* (the paper's per-frequency objective ``G_j`` is the squared gain).
Frequencies are in rad/sample on ``[0, pi]``. Every norm of an unstable closed loop (spectral
radius >= 1) is ``inf``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg
import scipy.optimize

from e2eqp_cli.baselines._checks import (
    as_matrix,
    as_square,
    as_weight,
    check_gain,
    check_plant,
    psd_sqrt,
    spectral_radius,
)
from e2eqp_cli.errors import SolverError

#: A closed loop is treated as unstable when its spectral radius is at least ``1 - STABILITY_MARGIN``.
STABILITY_MARGIN = 1e-12


class ClosedLoop(NamedTuple):
    """State-space data (Acl, Bcl, Ccl, Dcl) of a closed loop w -> e."""

    Acl: np.ndarray  # (n, n)
    Bcl: np.ndarray  # (n, n_w)
    Ccl: np.ndarray  # (n + m, n)
    Dcl: np.ndarray  # (n + m, n_w)


def closed_loop(A, B, Bw, K, Qe, Re) -> ClosedLoop:
    """State-space data of the closed loop ``w -> e`` under ``u = -K x``.

    Args:
        A: (n, n) state matrix.  B: (n, m) input matrix.  Bw: (n, n_w) disturbance matrix.
        K: (m, n) gain, ``u = -K x``.  Qe: (n, n) PSD state weight.  Re: (m, m) PD input weight.

    Returns:
        ``(Acl, Bcl, Ccl, Dcl)`` with shapes (n, n), (n, n_w), (n + m, n), (n + m, n_w):
        ``Acl = A - B K``, ``Bcl = Bw``, ``Ccl = [Qe^{1/2}; -Re^{1/2} K]``, ``Dcl = 0``.
    """
    A, B, Bw = check_plant(A, B, Bw)
    n, m = B.shape
    K = check_gain(K, m, n)
    Qe = as_weight("Qe", Qe, n, definite=False)
    Re = as_weight("Re", Re, m, definite=True)
    Acl = A - B @ K
    Ccl = np.vstack([psd_sqrt(Qe), -psd_sqrt(Re) @ K])
    Dcl = np.zeros((n + m, Bw.shape[1]))
    return ClosedLoop(Acl, Bw.copy(), Ccl, Dcl)


def _check_ss(A, B, C, D):
    A = as_square("Acl", A)
    n = A.shape[0]
    B = as_matrix("Bcl", B, rows=n)
    C = as_matrix("Ccl", C, cols=n)
    D = as_matrix("Dcl", D, rows=C.shape[0], cols=B.shape[1])
    return A, B, C, D


def is_stable(A) -> bool:
    """Schur stability: spectral radius of ``A`` below ``1 - STABILITY_MARGIN``."""
    return spectral_radius(np.asarray(A, dtype=np.float64)) < 1.0 - STABILITY_MARGIN


def h2_norm(Acl, Bcl, Ccl, Dcl) -> float:
    """H2 norm ``sqrt(sum_k ||h_k||_F^2)`` of the discrete system, exactly.

    With the observability Gramian ``Wo = Aᵀ Wo A + Cᵀ C`` (discrete Lyapunov equation),
    ``||G||_2^2 = tr(Bᵀ Wo B) + tr(Dᵀ D)``; equivalently ``(1/pi) ∫_0^pi ||G(e^{jω})||_F^2 dω``.
    Returns ``inf`` if ``Acl`` is not Schur stable.
    """
    A, B, C, D = _check_ss(Acl, Bcl, Ccl, Dcl)
    if not is_stable(A):
        return float("inf")
    Wo = scipy.linalg.solve_discrete_lyapunov(A.T, C.T @ C)
    val = np.trace(B.T @ Wo @ B) + np.trace(D.T @ D)
    return float(np.sqrt(max(val, 0.0)))


def _freq_response(A, B, C, D, omegas):
    """``G(e^{jω}) = C (e^{jω} I - A)^{-1} B + D`` for each ω, shape (len(ω), p, n_w)."""
    n = A.shape[0]
    z = np.exp(1j * np.asarray(omegas, dtype=np.float64))
    M = z[:, None, None] * np.eye(n) - A[None]
    X = np.linalg.solve(M, np.broadcast_to(B.astype(complex), (len(z),) + B.shape))
    return C[None] @ X + D[None]


def _sigma_max(G):
    if G.shape[-1] == 1 or G.shape[-2] == 1:  # vector case: the 2-norm, no SVD needed
        return np.sqrt(np.sum(np.abs(G) ** 2, axis=(-2, -1)))
    return np.linalg.svd(G, compute_uv=False)[..., 0]


def freq_gain(Acl, Bcl, Ccl, Dcl, omegas) -> np.ndarray:
    """Largest singular value of ``G(e^{jω})`` at each ω (rad/sample), shape (len(ω),).

    The square of this is the steady-state energy ratio ``G_j`` of the paper's sinusoid bank.
    For an unstable closed loop every entry is ``inf`` (sinusoidal steady state does not exist).
    """
    A, B, C, D = _check_ss(Acl, Bcl, Ccl, Dcl)
    omegas = np.atleast_1d(np.asarray(omegas, dtype=np.float64))
    if omegas.ndim != 1:
        raise ValueError(f"Expected omegas to be 1-D, got shape {omegas.shape}.")
    if not is_stable(A):
        return np.full(omegas.shape, np.inf)
    return _sigma_max(_freq_response(A, B, C, D, omegas))


def _unit_circle_frequencies(A, B, C, D, gamma, circle_tol):
    """Frequencies ω in [0, pi] at which ``gamma`` is a singular value of ``G(e^{jω})``.

    They are the arguments of the unit-circle eigenvalues ``z`` of the symplectic pencil
    ``M v = z L v`` (derived from ``G(e^{jω})^* G(e^{jω}) w = gamma^2 w``), with
    ``R = gamma^2 I - Dᵀ D``, ``Ā = A + B R^{-1} Dᵀ C``, ``F = Aᵀ + Cᵀ D R^{-1} Bᵀ``,
    ``Q = Cᵀ (I + D R^{-1} Dᵀ) C``::

        M = [[Ā, B R^{-1} Bᵀ], [0, I]],   L = [[I, 0], [Q, F]].

    (Eliminating ``w = R^{-1}(Bᵀ λ + Dᵀ C x)`` from ``z x = A x + B w`` and
    ``z^{-1} λ = Aᵀ λ + Cᵀ e``.)  Requires ``gamma > sigma_max(D)``.
    """
    n = A.shape[0]
    R = gamma**2 * np.eye(D.shape[1]) - D.T @ D
    Ri = np.linalg.inv(R)
    Abar = A + B @ Ri @ D.T @ C
    F = A.T + C.T @ D @ Ri @ B.T
    Q = C.T @ (np.eye(C.shape[0]) + D @ Ri @ D.T) @ C
    M = np.block([[Abar, B @ Ri @ B.T], [np.zeros((n, n)), np.eye(n)]])
    L = np.block([[np.eye(n), np.zeros((n, n))], [Q, F]])
    z = scipy.linalg.eig(M, L, right=False)
    z = z[np.isfinite(z)]
    on_circle = z[np.abs(np.abs(z) - 1.0) < circle_tol]
    return np.sort(np.abs(np.angle(on_circle)))


def _refine_peak(gain, lo, hi, x0):
    """Local maximum of ``gain`` on [lo, hi] near x0 (bounded Brent), as (value, ω)."""
    if hi - lo < 1e-14:
        return gain(x0), x0
    res = scipy.optimize.minimize_scalar(
        lambda w: -gain(w), bounds=(lo, hi), method="bounded", options={"xatol": 1e-13}
    )
    best = (-res.fun, res.x)
    g0 = gain(x0)
    return best if best[0] >= g0 else (g0, x0)


def hinf_norm(
    Acl,
    Bcl,
    Ccl,
    Dcl,
    *,
    rtol: float = 1e-9,
    n_grid: int = 512,
    circle_tol: float = 1e-7,
    max_iter: int = 30,
    return_omega: bool = False,
):
    """H-infinity norm ``max_ω sigma_max(G(e^{jω}))`` of a discrete system.

    Method (exact to ~``rtol`` relative):
      1. a dense grid on [0, pi] (uniform plus the angles of the poles, where lightly damped
         peaks sit) gives a lower bound;
      2. the best grid peaks are refined locally (bounded Brent on ω);
      3. verification by the symplectic-pencil test: if ``gamma = lb (1 + rtol)`` is a singular
         value at some frequencies (unit-circle pencil eigenvalues), the norm exceeds ``lb``;
         the gain is evaluated and refined at the midpoints of those frequencies and the test
         repeated (Bruinsma–Steinbuch iteration) until no crossing remains.

    Args:
        return_omega: also return the peak frequency (rad/sample).

    Returns:
        The norm (``inf`` for an unstable ``Acl``), or ``(norm, omega_peak)``.

    Raises:
        SolverError: the iteration did not certify the norm in ``max_iter`` steps.
    """
    A, B, C, D = _check_ss(Acl, Bcl, Ccl, Dcl)
    if not is_stable(A):
        return (float("inf"), float("nan")) if return_omega else float("inf")
    if C.shape[0] == 0 or B.shape[1] == 0:
        return (0.0, 0.0) if return_omega else 0.0

    def gain(w):
        return float(_sigma_max(_freq_response(A, B, C, D, np.array([w])))[0])

    poles = np.abs(np.angle(np.linalg.eigvals(A))) if A.size else np.zeros(0)
    grid = np.unique(np.concatenate([np.linspace(0.0, np.pi, n_grid), poles]))
    g = _sigma_max(_freq_response(A, B, C, D, grid))
    # local maxima of the grid (endpoints included), best first
    pad = np.concatenate([[-np.inf], g, [-np.inf]])
    peaks = np.flatnonzero((pad[1:-1] >= pad[:-2]) & (pad[1:-1] >= pad[2:]))
    peaks = peaks[np.argsort(-g[peaks])][:4]
    best, w_best = -np.inf, 0.0
    for i in peaks:
        lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
        val, w = _refine_peak(gain, lo, hi, grid[i])
        if val > best:
            best, w_best = val, w
    sigma_D = np.linalg.norm(D, 2) if D.size else 0.0
    best = max(best, sigma_D)

    for _ in range(max_iter):
        gamma = best * (1.0 + rtol) if best > 0 else 1e-300
        ws = _unit_circle_frequencies(A, B, C, D, gamma, circle_tol)
        if ws.size == 0:
            return (float(best), float(w_best)) if return_omega else float(best)
        # between consecutive crossings (and the ends of [0, pi]) the gain is above or below
        # gamma throughout; refine the maximum of every such interval
        edges = np.unique(np.concatenate([[0.0], ws, [np.pi]]))
        improved = False
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            val, wr = _refine_peak(gain, lo, hi, 0.5 * (lo + hi))
            if val > best * (1.0 + 0.5 * rtol):
                best, w_best, improved = val, wr, True
        if not improved:
            # crossings that no frequency confirms: a tangency at the refined peak itself,
            # within eigenvalue accuracy (lightly damped peaks split off the circle slowly)
            return (float(best), float(w_best)) if return_omega else float(best)
    raise SolverError(f"hinf_norm: pencil iteration did not converge in {max_iter} steps.")
