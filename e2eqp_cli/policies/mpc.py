"""Trajectory-optimization QP (linear MPC), condensed: the states are eliminated.

Prediction model in deviation coordinates x = x_plant[states] − x_op, u = u_plant − u_op:

    x_{k+1} = A x_k + B u_k + E c,         E = [0; dt·I] (nc = n//2, acts on the last nc states)

c is the disturbance estimate ĉ (offset-free MPC, `disturbance_input: true`): with the paper's
quadrotor x = [p; v], so ĉ is an unknown acceleration. The stacked prediction of x_1..x_N is
X = Φ x_0 + Γ U + Ψ c. The QP, with decision z = [U (N·nu); s (nb)], is

    min  Σ_{k=1}^{N-1} ‖x_k − x_s‖²_Q + ‖x_N − x_s‖²_P + Σ_{k=0}^{N-1} ‖u_k − u_s‖²_R + ρ (1ᵀs + sᵀs)
    s.t. lo_u ≤ u_k + u_op ≤ hi_u                                   (input bounds, hard)
         lo_x − s ≤ x_k[b] + x_op[b] ≤ hi_x + s,   s ≥ 0,  k = 1..N  (state bounds, soft)

i.e. H = 2 blkdiag(ΓᵀQ̄Γ + R̄, ρI) (unbatched), q = [2ΓᵀQ̄(Φx_0 + Ψc − x̄_s) − 2R̄ū_s; ρ1] (batched,
affine in the observation). Without a disturbance input (x_s, u_s) = (r, 0). With one, (x_s, u_s)
is the steady-state target of offset-free MPC (Pannocchia): the model's equilibrium under ĉ whose
first n − nc coordinates (the `position` half, the one E does not drive) equal r's,

    x_s = A x_s + B u_s + E ĉ,   x_s[:n−nc] = r[:n−nc]   (minimum-norm (x_s − r, u_s) if not unique),

so that at a closed-loop steady state the regulated coordinates sit on r exactly; penalizing
‖u‖²_R instead would trade a steady offset against the input that holds off the disturbance. One slack per bounded state coordinate, shared over the horizon, so the QP is
always feasible and the slack count does not grow with N. The action is u = z[:nu] + u_op.

The structure is four files: this one (the spec, the policy module, the QP's cost), `mpc_model.py`
(the prediction model, condensing, the offset-free target, the DARE), `mpc_bounds.py` (the input
and state bound rows of G z ≤ h) and `mpc_statement.py` (`to_cvxpy`, `describe`).

Observation: `state` → the plant state (M, plant.nx) (the model's states are selected and x_op
subtracted); `estimate` → [x̂ (n, model coordinates); ĉ (nc)] from the disturbance observer.
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field

from e2eqp_cli.config.types import Matrix, PositiveInt, Strict
from e2eqp_cli.errors import SpecError, did_you_mean
from e2eqp_cli.policies.base import (
    BoundsSpec,
    PDWeight,
    PolicySpecBase,
    PredictionModel,
    QPData,
    QPPolicy,
    as_matrix,
    disturbance_input_matrix,
    pick_learned,
    reference_vector,
)
from e2eqp_cli.policies.mpc_bounds import MPCConstraints, SoftStateBoundsSpec
from e2eqp_cli.policies.mpc_model import (
    ModelSpec,
    SteadyStateTarget,
    condense,
    dare,
    resolve_model,
    steady_state_target,
)
from e2eqp_cli.policies.mpc_statement import MPCStatement


class CostSpec(Strict):
    """Initial QP cost weights. Q, R, P: scalar, diagonal list or full matrix; P may be `dare`."""

    Q: Matrix = 1.0
    R: Matrix = 1.0
    P: Matrix | Literal["dare", "Q"] = "dare"
    parametrization: Literal["log_diag", "cholesky"] = Field(
        "log_diag", description="positive-definite parametrization of learned weights"
    )


class MPCSpec(PolicySpecBase):
    """Condensed trajectory-optimization QP over the horizon N on a linear model."""

    structure: Literal["mpc"]
    horizon: PositiveInt = Field(10, description="MPC horizon N (steps)")
    model: ModelSpec = Field(default_factory=ModelSpec)
    cost: CostSpec = Field(default_factory=CostSpec)
    input_bounds: BoundsSpec | None = None
    state_bounds: SoftStateBoundsSpec | None = None
    reference: list[float] | None = Field(None, description="set-point in model coordinates (default 0)")
    disturbance_input: bool = Field(False, description="offset-free: the estimator's disturbance enters the prediction")

    def memory_bytes(self, plant, rollouts: int, itemsize: int = 8) -> int:
        """The condensed QP's matrices (N·nu)², (N·n)×(N·nu), (N·n)×n and a batch of QP
        variables and multipliers (before anything is allocated)."""
        n = len(self.model.states) if self.model.states else plant.nx
        N, nu = self.horizon, plant.nu
        nz = N * nu
        return itemsize * (3 * nz * nz + 2 * N * n * nz + N * n * n + 8 * rollouts * nz)


Tensor = torch.Tensor


class MPCPolicy(MPCConstraints, MPCStatement, QPPolicy):
    """Condensed linear MPC (see the module docstring for the QP)."""

    structure = "mpc"

    def __init__(self, spec, plant, *, obs_kind: str = "state", dtype=torch.float64):
        super().__init__()
        if obs_kind == "history":
            raise SpecError("the mpc policy needs the state or a state estimate, not `history` (use deepc)")
        if spec.disturbance_input and obs_kind != "estimate":
            raise SpecError(
                "policy.disturbance_input: true needs a disturbance estimate ĉ: use estimator.kind: luenberger"
            )
        if spec.features is not None:
            raise SpecError("policy.features: the mpc policy takes its model's states, not features (use model.states)")
        A, B, idx, x_op, u_op, names = resolve_model(spec.model, plant, dtype)
        n, nu, N = A.shape[0], B.shape[1], spec.horizon
        nc = n // 2
        self.n, self.nu, self.N, self.nc, self.obs_kind = n, nu, N, nc, obs_kind
        self.state_idx, self.state_names = idx, names
        self.disturbance_input = bool(spec.disturbance_input)
        self.n_obs = plant.nx if obs_kind == "state" else n + nc
        self.register_buffer("x_op", x_op)
        self.register_buffer("u_op", u_op)
        E = disturbance_input_matrix(n, plant.dt, dtype)
        self.register_buffer("E", E)

        model_learn = list(spec.model.learn)
        tied = spec.cost.P == "Q"
        allowed = ["Q", "R", "A", "B"] + ([] if tied else ["P"])
        learn = pick_learned(spec.learn, allowed, ["Q", "R"] + ([] if tied else ["P"]), "mpc")
        learn = learn + [k for k in model_learn if k not in learn]
        self.learn_names = learn
        self.A_param = torch.nn.Parameter(A.clone(), requires_grad="A" in learn)
        self.B_param = torch.nn.Parameter(B.clone(), requires_grad="B" in learn)
        self.model_learned = "A" in learn or "B" in learn

        par = spec.cost.parametrization
        Q0 = as_matrix(spec.cost.Q, n, "policy.cost.Q", dtype)
        R0 = as_matrix(spec.cost.R, nu, "policy.cost.R", dtype)
        self.Qw = PDWeight(Q0, "Q" in learn, par, "policy.cost.Q")
        self.Rw = PDWeight(R0, "R" in learn, par, "policy.cost.R")
        if tied:
            self.Pw = None
        else:
            P0 = dare(A, B, Q0, R0) if spec.cost.P == "dare" else as_matrix(spec.cost.P, n, "policy.cost.P", dtype)
            # a DARE solution is not diagonal: learn it through its Cholesky factor
            ppar = "cholesky" if spec.cost.P == "dare" else par
            self.Pw = PDWeight(P0, "P" in learn, ppar, "policy.cost.P")
        self.P_source = spec.cost.P if isinstance(spec.cost.P, str) else "given"

        self.register_buffer("r", reference_vector(spec.reference, n, f"model states {', '.join(names)}", dtype))
        if self.disturbance_input and not self.model_learned:
            for k, t in zip(("x_r", "K_x", "u_r", "K_u"), steady_state_target(A, B, E, self.r)):
                self.register_buffer(k, t, persistent=False)

        self._init_bounds(spec, plant, names, x_op, dtype)
        self.nz = N * nu + self.ns
        self._build_constant_blocks(dtype)
        if not self.model_learned:
            Phi, Gam, Psi = condense(A, B, E, N)
            self.register_buffer("Phi", Phi, persistent=False)
            self.register_buffer("Gam", Gam, persistent=False)
            self.register_buffer("Psi", Psi, persistent=False)

    # ------------------------------------------------------------------ model access
    @property
    def A(self) -> Tensor:
        return self.A_param

    @property
    def B(self) -> Tensor:
        return self.B_param

    @property
    def Q(self) -> Tensor:
        return self.Qw()

    @property
    def R(self) -> Tensor:
        return self.Rw()

    @property
    def P(self) -> Tensor:
        return self.Qw() if self.Pw is None else self.Pw()

    # ------------------------------------------------------------------ QP
    def _split_obs(self, obs: Tensor) -> tuple[Tensor, Tensor | None]:
        if self.obs_kind == "state":
            return obs[:, self.state_idx] - self.x_op, None
        x0 = obs[:, : self.n]
        return x0, (obs[:, self.n:] if self.disturbance_input else None)

    def _theta_terms(self, with_c: bool) -> dict:
        """Everything in the QP that depends on θ alone (not on the observation)."""
        N, nb = self.N, self.nb
        if self.model_learned:
            Phi, Gam, Psi = condense(self.A, self.B, self.E, N)
        else:
            Phi, Gam, Psi = self.Phi, self.Gam, self.Psi
        Q, R, P = self.Q, self.R, self.P
        # Q̄Γ block-wise: Q on x_1..x_{N-1}, P on x_N
        n, Nn = self.n, N * self.n
        QG = torch.cat([torch.matmul(Q, Gam[:-1]), (P @ Gam[-1])[None]], dim=0).reshape(Nn, -1)  # Q̄Γ
        Huu = 2.0 * (Gam.reshape(Nn, -1).T @ QG) + 2.0 * torch.kron(torch.eye(N, dtype=R.dtype), R)
        t = {"Phi": Phi, "Psi": Psi, "Fx": 2.0 * (QG.T @ Phi.reshape(Nn, n))}  # q_u = Fx x0 + Fc c + f0
        if not with_c:
            t["f0"] = -2.0 * (self.r.repeat(N) @ QG)
        else:  # x_s = x_r + K_x c, u_s = u_r + K_u c (the offset-free target)
            x_r, K_x, u_r, K_u = self._target()
            t["f0"] = -2.0 * (x_r.repeat(N) @ QG) - 2.0 * (R @ u_r).repeat(N)
            t["Fc"] = 2.0 * (QG.T @ (Psi - K_x).reshape(Nn, -1)) - 2.0 * (R @ K_u).repeat(N, 1)
        if nb == 0:
            t["H"] = 0.5 * (Huu + Huu.T)
            return t
        ns = self.ns
        t["H"] = torch.block_diag(0.5 * (Huu + Huu.T), 2.0 * self.rho * torch.eye(ns, dtype=Huu.dtype))
        t["G"] = self._state_bound_G(Gam, Huu.dtype)
        return t

    def build(self, obs: Tensor) -> QPData:
        nb = self.nb
        x0, c = self._split_obs(obs)
        M = obs.shape[0]
        t = self.scoped("mpc" if c is None else "mpc_c", lambda: self._theta_terms(c is not None))
        q_u = x0 @ t["Fx"].T + t["f0"]
        if c is not None:
            q_u = q_u + c @ t["Fc"].T
        if nb == 0:
            G = self.G_u if self.m else None
            h = self.h_u if self.m else None
            return QPData(t["H"], q_u, G, h)
        H = t["H"]
        q = torch.cat([q_u, torch.full((M, self.ns), self.rho, dtype=q_u.dtype)], dim=1)
        return QPData(H, q, t["G"], self._state_bound_h(t, x0, c, H.dtype))

    def _target(self) -> SteadyStateTarget:
        if self.model_learned:
            return steady_state_target(self.A, self.B, self.E, self.r)
        return SteadyStateTarget(self.x_r, self.K_x, self.u_r, self.K_u)

    def readout(self, z: Tensor) -> Tensor:
        # The QP holds the input bounds to its relative KKT tolerance, which with inputs of mixed
        # units (N and rad) can leave a bound exceeded by ~tol·max|G z|; the applied input is
        # projected onto the box, a change no larger than that (identity inside the bounds).
        u = z[:, : self.nu] + self.u_op
        if self.iu_lo or self.iu_hi:
            u = torch.clamp(u, min=self.u_lo.to(u), max=self.u_hi.to(u))
        return u

    def next_warm_start(self, info):
        """The active set shifted one step along the horizon (the last step repeated)."""
        if info is None or info.active is None or self.m == 0:
            return None
        a = info.active.clone()
        N = self.N
        for off, w in self.blocks:
            blk = info.active[:, off: off + N * w].reshape(-1, N, w)
            a[:, off: off + N * w] = torch.cat([blk[:, 1:], blk[:, -1:]], dim=1).reshape(-1, N * w)
        return a

    def prediction_model(self) -> PredictionModel:
        return PredictionModel(A=self.A.detach(), B=self.B.detach(), E=self.E, x_op=self.x_op, u_op=self.u_op,
                               state_idx=list(self.state_idx))


def _register() -> None:
    from e2eqp_cli.policies import register_structure

    register_structure("mpc", MPCSpec, lambda spec, ctx: MPCPolicy(spec, ctx.plant, obs_kind=ctx.obs_kind, dtype=ctx.dtype))


_register()

__all__ = [
    "CostSpec", "MPCPolicy", "MPCSpec", "ModelSpec", "SoftStateBoundsSpec",
    "condense", "dare", "resolve_model", "steady_state_target", "did_you_mean",
]
