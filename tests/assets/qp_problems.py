"""Small cvxpy problems for the `cvxpy` structure tests (one function each)."""

import cvxpy as cp
import numpy as np

A = np.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.1], [0.0, 0.0, 0.9]])
B = np.array([[0.0, 0.1], [0.1, 0.0], [0.1, 0.1]])


def one_step():
    """One-step lookahead: min ‖F_q x⁺‖² + ‖f_r ∘ u‖² s.t. x⁺ = A x + B u, |u| ≤ 1, u₀ + u₁ ≤ 0.5."""
    x = cp.Parameter(3, name="x")
    Fq = cp.Parameter((3, 3), name="Fq", value=np.eye(3))
    fr = cp.Parameter(2, name="fr", value=np.array([0.3, 0.5]))
    u = cp.Variable(2, name="u")
    xn = cp.Variable(3, name="xn")
    prob = cp.Problem(
        cp.Minimize(cp.sum_squares(Fq @ xn) + cp.sum_squares(cp.multiply(fr, u))),
        [xn == A @ x + B @ u, u <= 1, u >= -1, cp.sum(u) <= 0.5],
    )
    return prob, {"x": x, "Fq": Fq, "fr": fr}, u


def two_observations():
    """A box projection of p·y + c with two observed parameters y (2,) and c (2,) and θ = p (scalar)."""
    y = cp.Parameter(2, name="y")
    c = cp.Parameter(2, name="c")
    p = cp.Parameter(name="p", value=2.0)
    u = cp.Variable(2, name="u")
    prob = cp.Problem(cp.Minimize(cp.sum_squares(u - p * np.ones(2)) + u @ y + u @ c), [u >= -1, u <= 1])
    return prob, {"y": y, "c": c, "p": p}, u


def not_dpp():
    x = cp.Parameter(3, name="x")
    Fq = cp.Parameter((3, 3), name="Fq", value=np.eye(3))
    u = cp.Variable(2, name="u")
    prob = cp.Problem(cp.Minimize(cp.sum_squares(Fq @ (A @ x) + B @ u)))
    return prob, {"x": x, "Fq": Fq}, u


def not_qp():
    x = cp.Parameter(3, name="x")
    u = cp.Variable(2, name="u")
    prob = cp.Problem(cp.Minimize(cp.norm(B @ u + x, 2)))
    return prob, {"x": x}, u


def unlisted():
    x = cp.Parameter(3, name="x")
    w = cp.Parameter(2, name="w", value=np.ones(2))
    u = cp.Variable(2, name="u")
    prob = cp.Problem(cp.Minimize(cp.sum_squares(u) + w @ u + x[:2] @ u))
    return prob, {"x": x, "w": w}, u


def no_value():
    x = cp.Parameter(3, name="x")
    w = cp.Parameter(2, name="w")
    u = cp.Variable(2, name="u")
    return cp.Problem(cp.Minimize(cp.sum_squares(u) + w @ u + x[:2] @ u)), {"x": x, "w": w}, u


def bad_return():
    u = cp.Variable(2)
    return cp.Problem(cp.Minimize(cp.sum_squares(u)))


def di_box():
    """For the double integrator (x (2,), u (1,)): min (u − p)² + u (x₀ + x₁) s.t. |u| ≤ 1, θ = p."""
    x = cp.Parameter(2, name="x")
    p = cp.Parameter(1, name="p", value=np.zeros(1))
    u = cp.Variable(1, name="u")
    prob = cp.Problem(cp.Minimize(cp.sum_squares(u - p) + u @ (np.ones((1, 2)) @ x)), [u <= 1, u >= -1])
    return prob, {"x": x, "p": p}, u
