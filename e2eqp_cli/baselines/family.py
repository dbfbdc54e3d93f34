"""Exact norms and costs of a static state feedback u = −Kx over the double-integrator family
(b, c) ∈ box: frequency gains on a grid of plants × frequencies, the true worst-case H∞ norm
(vectorized sweep, then `hinf_norm` at the worst plants), nominal H2/H∞ norms, infinite-horizon
quadratic costs, and the classical designs (K_H2, K_H∞, the LMI family gain) the robust
experiment compares with. numpy/scipy only: independent of the torch pipeline."""

from __future__ import annotations

import math

import numpy as np

FAMILY_GRID = 41  # points per parameter of the "true" worst-case grid (finer than training's)
#: uniform frequency grid of the vectorized sweep (the worst plants are then refined exactly)
N_OMEGA = 1024


def family_params(b_range, c_range, n: int = FAMILY_GRID) -> np.ndarray:
    """(n·n, 2) array of (b, c) on a tensor grid (vertices included)."""
    bs = np.linspace(b_range[0], b_range[1], n if b_range[1] > b_range[0] else 1)
    cs = np.linspace(c_range[0], c_range[1], n if c_range[1] > c_range[0] else 1)
    return np.array([(b, c) for b in bs for c in cs])


def _family_matrices(params: np.ndarray, dt: float):
    from e2eqp_cli.baselines import double_integrator

    mats = [double_integrator(b, c, dt) for b, c in params]
    return np.stack([m[0] for m in mats]), np.stack([m[1] for m in mats]), mats[0][2]


def family_freq_gains(K, params, dt, Qe, Re, omegas) -> np.ndarray:
    """σ_max of the closed loop w → e at each (plant, ω), (n_plants, n_ω); inf rows if unstable.
    Vectorized: e = [Qe^½; −Re^½ K](zI − A + BK)^{-1} Bw, one disturbance channel."""
    from e2eqp_cli.baselines._checks import psd_sqrt

    A, B, Bw = _family_matrices(params, dt)
    K = np.atleast_2d(np.asarray(K, dtype=np.float64))
    Acl = A - B @ K  # (P, n, n)
    C = np.vstack([psd_sqrt(Qe), -psd_sqrt(Re) @ K])
    n = Acl.shape[1]
    z = np.exp(1j * np.asarray(omegas))
    M = z[None, :, None, None] * np.eye(n) - Acl[:, None]  # (P, W, n, n)
    X = np.linalg.solve(M, np.broadcast_to(Bw.astype(complex), M.shape[:2] + Bw.shape))
    G = C @ X  # (P, W, ne, nw)
    g = (
        np.sqrt((np.abs(G) ** 2).sum(axis=(-2, -1)))
        if Bw.shape[1] == 1
        else np.linalg.svd(G, compute_uv=False)[..., 0]
    )
    rho = np.abs(np.linalg.eigvals(Acl)).max(axis=1)
    g[rho >= 1.0 - 1e-12] = np.inf
    return g


def family_worst_hinf(
    K, b_range, c_range, dt, Qe, Re, n: int = FAMILY_GRID, refine: int = 4
) -> dict:
    """True worst-case H∞ norm of u = −Kx over an n×n grid of the family: a vectorized sweep on
    a uniform ω grid (ends included) locates the worst plants; the `refine` worst are evaluated
    exactly with `baselines.hinf_norm` (certified to ~1e-9 relative)."""
    from e2eqp_cli.baselines import closed_loop, double_integrator, hinf_norm

    params = family_params(b_range, c_range, n)
    om = np.linspace(0.0, math.pi, N_OMEGA)
    g = family_freq_gains(K, params, dt, Qe, Re, om)
    peak = g.max(axis=1)
    if not np.all(np.isfinite(peak)):
        i = int(np.argmax(~np.isfinite(peak)))
        return {
            "value": math.inf,
            "b": float(params[i, 0]),
            "c": float(params[i, 1]),
            "omega": math.nan,
            "grid": int(len(params)),
        }
    best = (-1.0, 0, math.nan)
    for i in np.argsort(-peak)[:refine]:
        A, B, Bw = double_integrator(params[i, 0], params[i, 1], dt)
        val, w = hinf_norm(*closed_loop(A, B, Bw, K, Qe, Re), return_omega=True)
        if val > best[0]:
            best = (val, int(i), w)
    val, i, w = best
    return {
        "value": float(val),
        "b": float(params[i, 0]),
        "c": float(params[i, 1]),
        "omega": float(w),
        "grid": int(len(params)),
    }


def nominal_norms(K, s: dict, Qe, Re) -> dict:
    from e2eqp_cli.baselines import closed_loop, double_integrator, h2_norm, hinf_norm

    A, B, Bw = double_integrator(s["b"], s["c"], s["dt"])
    cl = closed_loop(A, B, Bw, K, Qe, Re)
    hinf, w = hinf_norm(*cl, return_omega=True)
    return {
        "h2_norm": h2_norm(*cl),
        "hinf_norm": hinf,
        "hinf_omega": w,
        "spectral_radius": float(np.abs(np.linalg.eigvals(cl[0])).max()),
    }


def quadratic_costs(K, params, dt, Q, R, S0) -> np.ndarray:
    """Infinite-horizon expected cost E[Σ_k x_kᵀQx_k + u_kᵀRu_k] = tr(P_K S0) per plant (inf if
    unstable), P_K = Acl ᵀ P_K Acl + Q + KᵀRK."""
    import scipy.linalg

    A, B, _ = _family_matrices(params, dt)
    K = np.atleast_2d(K)
    out = np.empty(len(params))
    for i in range(len(params)):
        Acl = A[i] - B[i] @ K
        if np.abs(np.linalg.eigvals(Acl)).max() >= 1.0:
            out[i] = math.inf
            continue
        P = scipy.linalg.solve_discrete_lyapunov(Acl.T, Q + K.T @ R @ K)
        out[i] = float(np.trace(P @ S0))
    return out


def design_baselines(s: dict, Qe, Re) -> dict:
    """K_H2, (K_H∞, γ_min) on the nominal plant and the LMI family gain (vertices of the box)."""
    from e2eqp_cli.baselines import (
        double_integrator,
        family_vertices,
        h2_optimal_gain,
        hinf_state_feedback,
        lmi_hinf_family,
    )

    A, B, Bw = double_integrator(s["b"], s["c"], s["dt"])
    K2 = h2_optimal_gain(A, B, Bw, Qe, Re)
    Kinf, gmin = hinf_state_feedback(A, B, Bw, Qe, Re)
    out = {
        "K_H2": K2,
        "K_Hinf": Kinf,
        "gamma_min": gmin,
        "nominal_K_H2": nominal_norms(K2, s, Qe, Re),
        "nominal_K_Hinf": nominal_norms(Kinf, s, Qe, Re),
    }
    if s["family"]:
        Kl, gc = lmi_hinf_family(family_vertices(s["b_range"], s["c_range"], s["dt"]), Bw, Qe, Re)
        out.update({"K_LMI": Kl, "gamma_cert": gc})
    return out
