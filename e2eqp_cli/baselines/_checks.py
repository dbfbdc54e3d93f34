"""Shape and value checks shared by the baselines (float64 numpy arrays in, clear errors out)."""

from __future__ import annotations

import numpy as np

from e2eqp_cli.errors import ShapeError


def as_matrix(name: str, M, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    """Return ``M`` as a finite float64 2-D array, checking its shape.

    Raises:
        ShapeError: ``M`` is not 2-D or has the wrong number of rows/columns.
        ValueError: ``M`` holds NaN or inf.
    """
    M = np.asarray(M, dtype=np.float64)
    if M.ndim != 2:
        raise ShapeError(f"Expected {name} to be a 2-D matrix, got shape {M.shape}.")
    if rows is not None and M.shape[0] != rows:
        raise ShapeError(f"Expected {name} to have {rows} rows, got shape {M.shape}.")
    if cols is not None and M.shape[1] != cols:
        raise ShapeError(f"Expected {name} to have {cols} columns, got shape {M.shape}.")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name} contains NaN or inf.")
    return M


def as_square(name: str, M, n: int | None = None) -> np.ndarray:
    """Return ``M`` as a square float64 matrix (of size ``n`` when given)."""
    M = as_matrix(name, M)
    if M.shape[0] != M.shape[1]:
        raise ShapeError(f"Expected {name} to be square, got shape {M.shape}.")
    if n is not None and M.shape[0] != n:
        raise ShapeError(f"Expected {name} to have shape ({n}, {n}), got {M.shape}.")
    return M


def as_weight(name: str, M, n: int, *, definite: bool) -> np.ndarray:
    """Return a symmetric weight of size ``n``; PSD (``definite=False``) or PD (``True``)."""
    M = as_square(name, M, n)
    if not np.allclose(M, M.T, rtol=1e-10, atol=1e-12):
        raise ValueError(f"Expected {name} to be symmetric.")
    M = 0.5 * (M + M.T)
    lam_min = np.linalg.eigvalsh(M).min()
    scale = max(1.0, np.abs(M).max())
    if definite and lam_min <= 1e-14 * scale:
        raise ValueError(
            f"Expected {name} to be positive definite, smallest eigenvalue {lam_min:.3g}."
        )
    if not definite and lam_min < -1e-12 * scale:
        raise ValueError(
            f"Expected {name} to be positive semidefinite, smallest eigenvalue {lam_min:.3g}."
        )
    return M


def check_plant(A, B, Bw=None):
    """Check ``A`` (n, n), ``B`` (n, m) and, when given, ``Bw`` (n, n_w); return them."""
    A = as_square("A", A)
    n = A.shape[0]
    B = as_matrix("B", B, rows=n)
    if Bw is None:
        return A, B
    Bw = as_matrix("Bw", Bw, rows=n)
    return A, B, Bw


def check_gain(K, m: int, n: int) -> np.ndarray:
    """Check a state-feedback gain ``K`` of shape (m, n) (``u = -K x``)."""
    K = np.asarray(K, dtype=np.float64)
    if K.ndim == 1 and m == 1:
        K = K[None, :]
    return as_matrix("K", K, rows=m, cols=n)


def psd_sqrt(M: np.ndarray) -> np.ndarray:
    """Symmetric PSD square root ``M^{1/2}`` (eigenvalues clipped at zero)."""
    lam, V = np.linalg.eigh(0.5 * (M + M.T))
    return (V * np.sqrt(np.clip(lam, 0.0, None))) @ V.T


def spectral_radius(A: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A)))) if A.size else 0.0
