"""The MPC's QP stated for people and for cvxpy: `describe` (what `e2eqp show` prints) and
`to_cvxpy` (the same problem as a DPP `cvxpy.Problem`, in the uncondensed form with the states
x_0..x_N as variables, which the tests solve with Clarabel against `MPCPolicy.build`)."""

from __future__ import annotations

import numpy as np

from e2eqp_cli.policies.base import CvxpyForm
from e2eqp_cli.policies.mpc_model import steady_state_target


class MPCStatement:
    """The statement half of `MPCPolicy` (a mixin over its attributes)."""

    def to_cvxpy(self) -> CvxpyForm:
        import cvxpy as cp

        N, n, nu, nb, nc = self.N, self.n, self.nu, self.nb, self.nc
        npf = lambda t: t.detach().double().numpy()  # noqa: E731
        obs = cp.Parameter(self.n_obs, name="obs")
        theta = {
            "Q": cp.Parameter((n, n), name="Q_sqrt", value=self.Qw.sqrt_factor()),
            "R": cp.Parameter((nu, nu), name="R_sqrt", value=self.Rw.sqrt_factor()),
        }
        theta["P"] = theta["Q"] if self.Pw is None else cp.Parameter((n, n), name="P_sqrt", value=self.Pw.sqrt_factor())
        A = cp.Parameter((n, n), name="A", value=npf(self.A)) if self.A.requires_grad else npf(self.A)
        B = cp.Parameter((n, nu), name="B", value=npf(self.B)) if self.B.requires_grad else npf(self.B)
        for k, v in (("A", A), ("B", B)):
            if isinstance(v, cp.Parameter):
                theta[k] = v
        z = cp.Variable(self.nz, name="z")
        X = [cp.Variable(n, name=f"x{k}") for k in range(N + 1)]
        U = [z[k * nu:(k + 1) * nu] for k in range(N)]
        r, x_op = npf(self.r), npf(self.x_op)
        if self.obs_kind == "state":
            S = np.zeros((n, self.n_obs))
            S[np.arange(n), self.state_idx] = 1.0
            cons = [X[0] == S @ obs - x_op]
        else:
            cons = [X[0] == obs[:n]]
        Ec = npf(self.E) @ obs[n:n + nc] if self.disturbance_input else 0.0
        for k in range(N):
            cons.append(X[k + 1] == A @ X[k] + B @ U[k] + Ec)
        xs, us = r, np.zeros(nu)
        if self.disturbance_input:  # target variables keep θ·(affine in obs) DPP
            x_r, K_x, u_r, K_u = (npf(t) for t in steady_state_target(self.A, self.B, self.E, self.r))
            xs, us = cp.Variable(n, name="x_s"), cp.Variable(nu, name="u_s")
            cons += [xs == x_r + K_x @ obs[n:n + nc], us == u_r + K_u @ obs[n:n + nc]]
        cost = sum(cp.sum_squares(theta["Q"] @ (X[k] - xs)) for k in range(1, N))
        cost += cp.sum_squares(theta["P"] @ (X[N] - xs))
        cost += sum(cp.sum_squares(theta["R"] @ (U[k] - us)) for k in range(N))
        for i in self.iu_hi:
            cons += [U[k][i] <= float(self.u_hi[i] - self.u_op[i]) for k in range(N)]
        for i in self.iu_lo:
            cons += [U[k][i] >= float(self.u_lo[i] - self.u_op[i]) for k in range(N)]
        if nb:
            bi = self.bound_idx
            if self.ns:
                s = z[N * nu:]
                cost += self.rho * (cp.sum(s) + cp.sum_squares(s))
                cons.append(s >= 0)
            sl = (lambda j: s[j]) if self.ns else (lambda j: 0.0)
            for j in self.ix_hi:
                cons += [X[k][bi[j]] <= float(self.x_hi_dev[j]) + sl(j) for k in range(1, N + 1)]
            for j in self.ix_lo:
                cons += [X[k][bi[j]] >= float(self.x_lo_dev[j]) - sl(j) for k in range(1, N + 1)]
        return CvxpyForm(cp.Problem(cp.Minimize(cost), cons), obs, z, theta)

    def describe(self) -> str:
        N, n, nu, nb = self.N, self.n, self.nu, self.nb
        learned = ", ".join(self.learn_names) or "(none)"
        dep_H = "θ (" + ", ".join(k for k in ("Q", "R", "P", "A", "B") if k in self.learn_names) + ")"
        lines = [
            f"mpc (condensed): {self.nz} variables (N·nu = {N}·{nu} inputs + {self.ns} slacks), "
            f"{self.m} inequalities, 0 equalities; horizon N = {N}",
            f"  model: {n} states [{', '.join(self.state_names)}], {nu} inputs, "
            f"x_op = {self.x_op.tolist()}, u_op = {self.u_op.tolist()}"
            + (", offset-free: x⁺ = A x + B u + E ĉ, E = [0; dt·I], target (x_s, u_s)(ĉ) with "
               f"x_s[{', '.join(self.state_names[: n - self.nc])}] = r" if self.disturbance_input else ""),
            ("  min Σ_{k=1}^{N-1} ‖x_k − x_s‖²_Q + ‖x_N − x_s‖²_P + Σ_{k=0}^{N-1} ‖u_k − u_s‖²_R"
             if self.disturbance_input else "  min Σ_{k=1}^{N-1} ‖x_k − r‖²_Q + ‖x_N − r‖²_P + Σ_{k=0}^{N-1} ‖u_k‖²_R")
            + (" + ρ(1ᵀs + sᵀs)" if self.ns else "")
            + f"   (P: {self.P_source})",
            f"  s.t. input bounds lo ≤ u_k + u_op ≤ hi ({len(self.iu_lo) + len(self.iu_hi)} per step)"
            + (f"; soft state bounds on [{', '.join(self.state_names[i] for i in self.bound_idx)}] with slack s ≥ 0, ρ = {self.rho:g}" if self.ns else "")
            + (f"; hard state bounds on [{', '.join(self.state_names[i] for i in self.bound_idx)}] on every predicted step" if nb and not self.ns else ""),
            f"  H = 2(ΓᵀQ̄Γ + R̄) depends on {dep_H if dep_H != 'θ ()' else 'nothing learned'}, not on the observation (unbatched)",
            "  q = 2ΓᵀQ̄(Φx₀ + Ψĉ − x̄_s) − 2R̄ū_s depends on θ and the observation; G "
            + ("and h depend on the observation (predicted bounded states)" if nb else "and h are constant"),
            f"  u = z[:nu] + u_op;  θ (learned): {learned} ({self.Qw.parametrization} weights)",
        ]
        return "\n".join(lines)
