"""The exported QP in solve form (the projection of w0 + Fw φ onto {w: M w ≤ c0 + Fc φ}, computed
in extended precision) and the estimator in state-space form, as `export.extract` documents them.
Re-exported by `extract`."""

from __future__ import annotations

import numpy as np

from e2eqp_cli.errors import SpecError


def solve_form(qp: dict, ro: dict) -> dict:
    """The QP as the projection of w0 + Fw φ onto {w: M w ≤ c0 + Fc φ} and the readout in w (module
    docstring). z = T w + z_p(φ) with T = N L⁻ᵀ: ½zᵀHz + qᵀz = ½|w|² + (Tᵀ(q + H z_p))ᵀw + const.

    Computed in extended precision (numpy longdouble: a Householder QR of Eᵀ for N and z_p, a
    Cholesky factor, triangular solves) and rounded once to float64: an ill-conditioned H (DeePC's
    Hankel-data QP, cond ≈ 1e6) would otherwise cost its condition number in the maps' accuracy."""
    X = np.longdouble
    H, n = qp["H"].astype(X), qp["H"].shape[0]
    nphi = qp["Fq"].shape[1]
    N, zp0, Zp = np.eye(n, dtype=X), np.zeros(n, X), np.zeros((n, nphi), X)
    if qp["E"] is not None:
        Q, Rt = _householder_qr(qp["E"].T.astype(X))  # Eᵀ = Q [R; 0]
        p = qp["E"].shape[0]
        d = np.abs(np.diag(Rt[:p]))
        if d.size and d.min() <= d.max() * max(qp["E"].shape) * 1e-13:
            raise SpecError("export: the QP's equality constraints E are linearly dependent; cannot export")
        N = Q[:, p:]
        # E z_p = b with z_p in range(Eᵀ): z_p = Q₁ R⁻ᵀ b
        Rinv_t = _tri_inv(Rt[:p].T, lower=True)
        Ep = Q[:, :p] @ Rinv_t
        zp0, Zp = Ep @ qp["b0"].astype(X), Ep @ qp["Fb"].astype(X)
    Hr = N.T @ H @ N
    L = _cholesky(0.5 * (Hr + Hr.T))
    if L is None:
        raise SpecError("export: the QP's H is not positive definite (on the null space of E); only strictly "
                        "convex QPs can be exported")
    T = N @ _tri_inv(L, lower=True).T  # N L⁻ᵀ
    out = {"w0": -T.T @ (qp["q0"].astype(X) + H @ zp0), "Fw": -T.T @ (qp["Fq"].astype(X) + H @ Zp)}
    if qp["G"] is not None:
        G = qp["G"].astype(X)
        keep = ~np.isposinf(qp["h0"])  # a row with h = +inf never binds: not in the solve form
        G = G[keep]
        M, c0, Fc = G @ T, qp["h0"][keep].astype(X) - G @ zp0, qp["Fh"][keep].astype(X) - G @ Zp
        sc = np.sqrt((M * M).sum(1))
        if (sc == 0).any():
            raise SpecError("export: the QP has an inequality constraint with a zero row in G; cannot export")
        out.update({"M": M / sc[:, None], "c0": c0 / sc, "Fc": Fc / sc[:, None]})
    else:
        out.update({"M": np.zeros((0, T.shape[1])), "c0": np.zeros(0), "Fc": np.zeros((0, nphi))})
    C = ro["C"].astype(X)
    Fd = ro.get("Fd", np.zeros((ro["C"].shape[0], nphi))).astype(X)
    out.update({"R": C @ T, "r0": ro["d"].astype(X) + C @ zp0, "Fr": Fd + C @ Zp})
    return {k: np.asarray(v, dtype=np.float64) for k, v in out.items()}


def _householder_qr(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A (n × p, n ≥ p) = Q R with Q (n × n) orthogonal, in A's dtype (numpy's linalg has no longdouble)."""
    n, p = A.shape
    R, Q = A.copy(), np.eye(n, dtype=A.dtype)
    for k in range(p):
        x = R[k:, k].copy()
        nx = np.sqrt((x * x).sum())
        if nx == 0:
            continue
        v = x
        v[0] += nx if x[0] >= 0 else -nx
        v /= np.sqrt((v * v).sum())
        R[k:] -= 2 * np.outer(v, v @ R[k:])
        Q[:, k:] -= 2 * np.outer(Q[:, k:] @ v, v)
    return Q, R


def _cholesky(A: np.ndarray) -> np.ndarray | None:
    """Lower L with A = L Lᵀ, in A's dtype; None when A is not positive definite."""
    n = A.shape[0]
    L = np.zeros_like(A)
    for j in range(n):
        dj = A[j, j] - (L[j, :j] * L[j, :j]).sum()
        if not dj > 0:
            return None
        L[j, j] = np.sqrt(dj)
        L[j + 1:, j] = (A[j + 1:, j] - L[j + 1:, :j] @ L[j, :j]) / L[j, j]
    return L


def _tri_inv(L: np.ndarray, lower: bool) -> np.ndarray:
    """The inverse of a triangular matrix by substitution, in its dtype."""
    if not lower:
        return _tri_inv(L.T, True).T
    n = L.shape[0]
    X = np.zeros_like(L)
    eye = np.eye(n, dtype=L.dtype)
    for i in range(n):
        X[i] = (eye[i] - L[i, :i] @ X[:i]) / L[i, i]
    return X


def estimator_form(est: dict, n_obs: int, nu: int) -> dict:
    """The estimator as s₀ = S0 y₀ + s0; obs = Os s + Oy y; s ← As s + Ay y + Au u + a (module docstring)."""
    k = est["kind"]
    ny = est["n_meas"]
    if k == "luenberger":
        A, B, L, C = est["A"], est["B"], est["L"], est["C"]
        ns = A.shape[0]
        return {"S0": est["K0"], "s0": -est["K0"] @ est["y_op"], "Os": np.eye(ns), "Oy": np.zeros((ns, ny)),
                "As": A - L @ C, "Ay": L, "Au": B, "a": -B @ est["u_op"] - L @ est["y_op"]}
    if k == "history":  # s = [u_{t−T} … u_{t−1}, y_{t−T} … y_{t−1}]; obs = [u_{t−T} … u_{t−1}, y_{t−T+1} … y_t]
        T = est["T_ini"]
        nU, ns = T * nu, T * (nu + ny)
        shift = np.zeros((ns, ns))
        shift[: nU - nu, nu:nU] = np.eye(nU - nu)
        shift[nU: ns - ny, nU + ny:] = np.eye(ns - nU - ny)
        last_u, last_y = np.zeros((ns, nu)), np.zeros((ns, ny))
        last_u[nU - nu: nU] = np.eye(nu)
        last_y[ns - ny:] = np.eye(ny)
        S0 = np.zeros((ns, ny))
        S0[nU:] = np.tile(np.eye(ny), (T, 1))
        s0 = np.concatenate([np.tile(est["u_init"], T), np.zeros(ns - nU)])
        Os = np.eye(ns)
        Os[nU:] = shift[nU:]
        return {"S0": S0, "s0": s0, "Os": Os, "Oy": last_y, "As": shift, "Ay": last_y, "Au": last_u, "a": np.zeros(ns)}
    return {"S0": np.zeros((0, ny)), "s0": np.zeros(0), "Os": np.zeros((n_obs, 0)), "Oy": np.eye(n_obs),
            "As": np.zeros((0, 0)), "Ay": np.zeros((0, ny)), "Au": np.zeros((0, nu)), "a": np.zeros(0)}
