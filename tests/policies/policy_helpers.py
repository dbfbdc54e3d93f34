"""Fixtures: small linear plants with the plant contract, and a Clarabel reference solve."""

from __future__ import annotations

import numpy as np
import torch


class LinPlant:
    """x⁺ = A x + B u + Bw w, y = C x, with named coordinates (the plant contract, minimal)."""

    name = "lin_test"

    def __init__(self, A, B, C=None, dt=0.1, bounds=None, state_names=None, op=None):
        self.A = torch.as_tensor(A, dtype=torch.float64)
        self.B = torch.as_tensor(B, dtype=torch.float64)
        nx, nu = self.B.shape
        self.C = torch.eye(nx, dtype=torch.float64) if C is None else torch.as_tensor(C, dtype=torch.float64)
        self.Bw = torch.zeros(nx, 0, dtype=torch.float64)
        self.dt = dt
        self.state_names = tuple(state_names or [f"x{i}" for i in range(nx)])
        self.input_names = tuple(f"u{i}" for i in range(nu))
        self.output_names = tuple(f"y{i}" for i in range(self.C.shape[0]))
        self.nx, self.nu, self.nw, self.ny = nx, nu, 0, self.C.shape[0]
        self._bounds = bounds
        self._op = op or {}

    def step(self, x, u, w=None, p=None):
        return x @ self.A.T + u @ self.B.T

    def output(self, x):
        return x @ self.C.T

    def linearize(self, x0, u0, p=None):
        return self.A, self.B, self.Bw

    def operating_point(self, name):
        from e2eqp_cli.errors import SpecError

        if name not in self._op:
            raise SpecError(f"unknown operating point `{name}`")
        x0, u0 = self._op[name]
        return torch.as_tensor(x0, dtype=torch.float64), torch.as_tensor(u0, dtype=torch.float64)

    def input_bounds(self):
        if self._bounds is None:
            return None
        return tuple(torch.as_tensor(b, dtype=torch.float64) for b in self._bounds)


def double_integrator(dt=0.1, **kw):
    A = [[1.0, dt], [0.0, 1.0]]
    B = [[0.5 * dt * dt], [dt]]
    return LinPlant(A, B, dt=dt, state_names=["pos", "vel"], **kw)


def random_lti(nx, nu, seed=0, ny=None, **kw):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((nx, nx))
    A = 0.95 * A / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((nx, nu))
    C = None if ny is None else rng.standard_normal((ny, nx))
    return LinPlant(A, B, C=C, **kw)


def ref_solve(d):
    """z* for every member of a QPData batch, solved by cvxpy/Clarabel (the independent reference)."""
    import cvxpy as cp

    M, n = d.q.shape

    def member(x, i, batched_dim):
        if x is None:
            return None
        x = x.detach().double()
        return (x[i] if x.dim() == batched_dim else x).numpy()

    out = []
    for i in range(M):
        H = member(d.H, i, 3)
        z = cp.Variable(n)
        H = 0.5 * (H + H.T)
        obj = 0.5 * cp.quad_form(z, cp.psd_wrap(H)) + member(d.q, i, 2) @ z
        cons = []
        if d.G is not None:
            cons.append(member(d.G, i, 3) @ z <= member(d.h, i, 2))
        if d.E is not None:
            cons.append(member(d.E, i, 3) @ z == member(d.b, i, 2))
        prob = cp.Problem(cp.Minimize(obj), cons)
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
        assert prob.status == "optimal", prob.status
        out.append(z.value)
    return torch.tensor(np.array(out), dtype=torch.float64)


