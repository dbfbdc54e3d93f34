"""Robust H-infinity state feedback over a plant family: common-Lyapunov-function LMI design.

Discrete bounded-real lemma (Boyd, El Ghaoui, Feron, Balakrishnan 1994, §7; Gahinet & Apkarian
1994): a Schur-stable ``(Acl, Bw, Ccl, Dcl)`` has ``||G||_inf < gamma`` iff some ``P ≻ 0``
gives ``[Acl Bw; Ccl Dcl]ᵀ diag(P, I) [Acl Bw; Ccl Dcl] - diag(P, gamma^2 I) ≺ 0``. Dividing
by ``gamma``, a Schur complement and the congruence ``diag(X, I, I, I)`` with
``X = gamma P^{-1}`` give the equivalent, for ``Acl = A - B K``, ``Ccl = [Qe^{1/2}; -Re^{1/2} K]``,
``Dcl = 0`` and the change of variables ``Y = -K X`` (so ``K = -Y X^{-1}``, ``u = -K x``),

    [[ X,           0,      (A X + B Y)ᵀ,  (Qe^{1/2} X)ᵀ, (Re^{1/2} Y)ᵀ ],
     [ 0,           γ I,    Bwᵀ,           0,             0            ],
     [ A X + B Y,   Bw,     X,             0,             0            ],
     [ Qe^{1/2} X,  0,      0,             γ I,           0            ],
     [ Re^{1/2} Y,  0,      0,             0,             γ I          ]]  ≻ 0,

which is linear in ``(X, Y, γ)``. Imposing it for every plant ``(A_i, B_i)`` with one common
``(X, Y)`` (a common Lyapunov function ``P = γ X^{-1}``) and minimizing ``γ`` is an SDP; its
value ``γ_cert`` certifies ``||T_i(K)||_inf <= γ_cert`` for every listed plant and, since the
LMI is affine in ``(A, B)``, for every plant in their convex hull (so the four vertices
certify the whole double-integrator box ``b ∈ [b0, b1]``, ``c ∈ [c0, c1]``).
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np

from e2eqp_cli.baselines._checks import as_matrix, as_weight, check_gain, check_plant, psd_sqrt
from e2eqp_cli.baselines.norms import closed_loop, hinf_norm
from e2eqp_cli.errors import ShapeError, SolverError

DT = 0.1


def double_integrator(b: float = 1.0, c: float = 0.0, dt: float = DT):
    """The paper's double-integrator family member and its nominal disturbance input.

    ``A = [[1, dt], [0, 1 - c dt]]``, ``B = b [[dt^2/2], [dt]]``, ``Bw = [[dt^2/2], [dt]]``
    (``Bw`` stays nominal).

    Returns:
        ``(A, B, Bw)`` with shapes (2, 2), (2, 1), (2, 1).
    """
    Bn = np.array([[dt**2 / 2.0], [dt]])
    A = np.array([[1.0, dt], [0.0, 1.0 - c * dt]])
    return A, b * Bn, Bn.copy()


def _check_range(name, r):
    r = np.asarray(r, dtype=np.float64)
    if r.shape != (2,) or not np.all(np.isfinite(r)) or r[0] > r[1]:
        raise ShapeError(f"Expected {name} to be (low, high) with low <= high, got {r.tolist()}.")
    return r


def family_vertices(b_range=(0.7, 1.3), c_range=(0.0, 0.5), dt: float = DT):
    """The four vertex plants ``(A, B)`` of the box, ordered (b0,c0), (b0,c1), (b1,c0), (b1,c1)."""
    b_range, c_range = _check_range("b_range", b_range), _check_range("c_range", c_range)
    return [double_integrator(b, c, dt)[:2] for b in b_range for c in c_range]


def family_grid(
    b_range=(0.7, 1.3),
    c_range=(0.0, 0.5),
    n_b: int = 41,
    n_c: int = 41,
    dt: float = DT,
    *,
    return_params: bool = False,
):
    """An ``n_b × n_c`` grid of plants ``(A, B)``, ``b`` outer and ``c`` inner.

    Plant ``k`` has ``b = linspace(b_range, n_b)[k // n_c]``, ``c = linspace(c_range, n_c)[k % n_c]``.

    Returns:
        The list of plants, and with ``return_params`` also the (n_b·n_c, 2) array of ``(b, c)``.
    """
    b_range, c_range = _check_range("b_range", b_range), _check_range("c_range", c_range)
    if int(n_b) < 1 or int(n_c) < 1:
        raise ValueError(f"Expected n_b, n_c >= 1, got {n_b}, {n_c}.")
    params = np.array(
        [(b, c) for b in np.linspace(*b_range, int(n_b)) for c in np.linspace(*c_range, int(n_c))]
    )
    plants = [double_integrator(b, c, dt)[:2] for b, c in params]
    return (plants, params) if return_params else plants


def _check_plants(plants, Bw, Qe, Re):
    plants = list(plants)
    if not plants:
        raise ValueError("Expected at least one plant, got an empty list.")
    checked = []
    for i, p in enumerate(plants):
        if len(p) != 2:
            raise ShapeError(f"Expected plant {i} to be a pair (A, B), got {len(p)} items.")
        A, B = check_plant(*p)
        if checked and (A.shape != checked[0][0].shape or B.shape != checked[0][1].shape):
            raise ShapeError(
                f"Expected plant {i} to have A {checked[0][0].shape} and B {checked[0][1].shape}, "
                f"got {A.shape} and {B.shape}."
            )
        checked.append((A, B))
    n, m = checked[0][1].shape
    Bw = as_matrix("Bw", Bw, rows=n)
    Qe = as_weight("Qe", Qe, n, definite=False)
    Re = as_weight("Re", Re, m, definite=True)
    return checked, Bw, Qe, Re


def _lmi_blocks(A, B, Bw, Qh, Rh, X, Y, g):
    """The bounded-real LMI matrix of the module docstring (cvxpy or numpy operands)."""
    n, m = B.shape
    nw = Bw.shape[1]
    Z = lambda r, c: np.zeros((r, c))  # noqa: E731
    AXBY = A @ X + B @ Y
    M = [
        [X, Z(n, nw), AXBY.T, (Qh @ X).T, (Rh @ Y).T],
        [Z(nw, n), g * np.eye(nw), Bw.T, Z(nw, n), Z(nw, m)],
        [AXBY, Bw, X, Z(n, n), Z(n, m)],
        [Qh @ X, Z(n, nw), Z(n, n), g * np.eye(n), Z(n, m)],
        [Rh @ Y, Z(m, nw), Z(m, n), Z(m, n), g * np.eye(m)],
    ]
    return M


def lmi_hinf_family(plants, Bw, Qe, Re, solver: str = "CLARABEL", eps: float = 1e-9, **solver_opts):
    """Common-Lyapunov H∞ state feedback for all ``plants`` (SDP, see module docstring).

    minimize γ  over  X = Xᵀ ⪰ eps·I, Y, γ  s.t. the bounded-real LMI holds at every plant.

    Args:
        plants: list of ``(A_i, B_i)``, each (n, n), (n, m).  Bw: (n, n_w), common.
        Qe: (n, n) PSD.  Re: (m, m) PD.  solver: a cvxpy SDP solver name.
        eps: lower bound on ``X`` (keeps ``X^{-1}`` finite).

    Returns:
        ``(K, gamma_cert)``: gain (m, n) with ``u = -K x`` and the certified bound.

    Raises:
        SolverError: the solver failed, or the returned point violates an LMI beyond 1e-6
        (relative), so it would not be a certificate.
    """
    plants, Bw, Qe, Re = _check_plants(plants, Bw, Qe, Re)
    n, m = plants[0][1].shape
    Qh, Rh = psd_sqrt(Qe), psd_sqrt(Re)
    X = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((m, n))
    g = cp.Variable()
    cons = [X >> eps * np.eye(n)]
    for A, B in plants:
        M = cp.bmat(_lmi_blocks(A, B, Bw, Qh, Rh, X, Y, g))
        cons.append(0.5 * (M + M.T) >> 0)
    prob = cp.Problem(cp.Minimize(g), cons)
    try:
        prob.solve(solver=solver, **solver_opts)
    except cp.error.SolverError as exc:
        raise SolverError(f"lmi_hinf_family: {solver} failed ({exc}).") from exc
    if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or g.value is None:
        raise SolverError(f"lmi_hinf_family: {solver} returned status {prob.status!r}.")
    Xv, Yv, gv = X.value, Y.value, float(g.value)
    for i, (A, B) in enumerate(plants):
        Mv = np.block(_lmi_blocks(A, B, Bw, Qh, Rh, Xv, Yv, gv))
        lam = np.linalg.eigvalsh(0.5 * (Mv + Mv.T)).min()
        if lam < -1e-6 * max(1.0, np.abs(Mv).max()):
            raise SolverError(
                f"lmi_hinf_family: LMI of plant {i} violated (min eigenvalue {lam:.3g})."
            )
    K = -np.linalg.solve(Xv.T, Yv.T).T  # K = -Y X^{-1}
    return K, gv


def worst_case_hinf(K, plants, Bw, Qe, Re, *, return_omega: bool = False):
    """Largest true closed-loop H∞ norm of gain ``K`` over ``plants``.

    Returns:
        ``(gamma_max, i_max)``, the index into ``plants`` of the worst plant (``inf`` if some
        closed loop is unstable; the first such plant); with ``return_omega`` also the peak
        frequency of that plant's closed loop.
    """
    plants, Bw, Qe, Re = _check_plants(plants, Bw, Qe, Re)
    n, m = plants[0][1].shape
    K = check_gain(K, m, n)
    best, i_best, w_best = -np.inf, 0, float("nan")
    for i, (A, B) in enumerate(plants):
        val, w = hinf_norm(*closed_loop(A, B, Bw, K, Qe, Re), return_omega=True)
        if val > best:
            best, i_best, w_best = val, i, w
        if val == np.inf:
            break
    return (float(best), i_best, w_best) if return_omega else (float(best), i_best)
