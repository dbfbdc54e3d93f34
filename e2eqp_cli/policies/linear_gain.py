"""Static state feedback u = −K (x − x_op) + u_op, for the robust-control comparisons.

K is given in the spec (then learned by default) or computed at construction from a baseline
(then fixed by default) on the plant's linearization (A, B, Bw) at the origin:
  `lqr`:  the DARE gain for the loss's Q, R (quadratic loss) or Q_e, R_e (gain-ratio loss);
  `hinf`: the minimal-γ H∞ state feedback for Q_e, R_e (`baselines.hinf_state_feedback`);
  `lmi`:  the common-Lyapunov H∞ gain over a plant family (`baselines.lmi_hinf_family`; pass
          `family=[(A_i, B_i), ...]` to `make_policy`).

As a QP it is ``z* = argmin ½‖z‖² + (K x)ᵀz s.t. lo ≤ z ≤ hi`` (H = I): ``−K x`` without
`input_bounds`, its saturation ``clip(−K x, lo, hi)`` with them (the projection onto a box is the
clip, exactly), which `forward` solves in closed form (no solver call); `to_cvxpy` states that QP.
A saturated linear gain is the fair baseline beside a constrained MPC: it obeys the same limits.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from pydantic import Field

from e2eqp_cli.config.types import Matrix
from e2eqp_cli.errors import SpecError
from e2eqp_cli.policies.base import (
    CvxpyForm,
    PolicySpecBase,
    QPData,
    QPPolicy,
    as_matrix,
    as_rect,
    pick_learned,
    resolve_input_bounds,
)
from e2eqp_cli.policies.context import BoundsSpec


class LinearGainSpec(PolicySpecBase):
    """u = −K x with K from a baseline (lqr, hinf, lmi) or given."""

    structure: Literal["linear_gain"]
    K: Matrix | Literal["lqr", "hinf", "lmi"] = "lqr"
    input_bounds: BoundsSpec | None = Field(
        None, description="saturate u to these bounds (u = clip(−K x); `from_plant: true` takes the actuator limits)"
    )

Tensor = torch.Tensor


def _loss_weights(loss, nx: int, nu: int):
    """(Q, R) numpy from the objective's loss spec (identity when none is given)."""
    if loss is None:
        return np.eye(nx), np.eye(nu)
    Qs, Rs = (loss.Q_e, loss.R_e) if getattr(loss, "kind", "") == "gain_ratio" else (loss.Q, loss.R)
    return as_matrix(Qs, nx, "objective.loss.Q").numpy(), as_matrix(Rs, nu, "objective.loss.R").numpy()


def baseline_gain(kind: str, plant, loss=None, family=None) -> np.ndarray:
    """K (nu, nx) of a baseline design on the plant's linearization at the origin."""
    nx, nu = plant.nx, plant.nu
    A, B, Bw = (np.asarray(t, dtype=float) for t in plant.linearize(torch.zeros(nx), torch.zeros(nu)))
    Q, R = _loss_weights(loss, nx, nu)
    from e2eqp_cli import baselines

    if kind == "lqr":
        if np.linalg.eigvalsh(0.5 * (R + R.T)).min() <= 0:
            raise SpecError("policy.K: lqr needs a positive-definite input weight R in objective.loss (got a singular R)")
        K, _ = baselines.dlqr(A, B, Q, R)
        return K
    if kind == "hinf":
        if Bw.shape[1] == 0:
            raise SpecError(f"policy.K: hinf needs a plant with disturbance inputs; `{plant.name}` has none")
        K, _ = baselines.hinf_state_feedback(A, B, Bw, Q, R)
        return K
    if family is None:
        raise SpecError("policy.K: lmi needs the plant family: pass family=[(A_i, B_i), ...] to make_policy")
    K, _ = baselines.lmi_hinf_family(family, Bw, Q, R)
    return K


class LinearGainPolicy(QPPolicy):
    structure = "linear_gain"

    def __init__(self, spec, plant, *, obs_kind: str = "state", dtype=torch.float64, loss=None, family=None):
        super().__init__()
        if obs_kind == "history":
            raise SpecError("the linear_gain policy needs the state or an estimate of it, not `history`")
        if spec.features is not None:
            raise SpecError("policy.features: linear_gain acts on the plant state; features are not supported")
        nx, nu = plant.nx, plant.nu
        self.n_obs = nx if obs_kind == "state" else nx + nx // 2
        self.nx, self.nu, self.nz = nx, nu, nu
        if isinstance(spec.K, str):
            K = torch.as_tensor(np.asarray(baseline_gain(spec.K, plant, loss, family)), dtype=dtype)
            self.source = spec.K
        else:
            K = as_rect(spec.K, nu, nx, "policy.K", dtype)
            self.source = "given"
        default = ["K"] if self.source == "given" else []
        learn = pick_learned(spec.learn, ["K"], default, "linear_gain")
        self.K = torch.nn.Parameter(K.reshape(nu, nx).clone(), requires_grad="K" in learn)
        self.register_buffer("H", torch.eye(nu, dtype=dtype), persistent=False)
        self.register_buffer("u_op", torch.zeros(nu, dtype=dtype))
        lo = torch.full((nu,), -float("inf"), dtype=dtype)
        hi = torch.full((nu,), float("inf"), dtype=dtype)
        if getattr(spec, "input_bounds", None) is not None:
            lo, hi = resolve_input_bounds(spec.input_bounds, plant, "policy.input_bounds", dtype)
        self.register_buffer("u_lo", lo, persistent=False)
        self.register_buffer("u_hi", hi, persistent=False)
        self.saturated = bool(torch.isfinite(lo).any() or torch.isfinite(hi).any())

    def build(self, obs: Tensor) -> QPData:
        q = obs[:, : self.nx] @ self.K.T
        if not self.saturated:
            return QPData(self.H, q)
        eye = torch.eye(self.nu, dtype=q.dtype, device=q.device)
        up, dn = torch.isfinite(self.u_hi), torch.isfinite(self.u_lo)
        G = torch.cat([eye[up], -eye[dn]])
        h = torch.cat([self.u_hi[up], -self.u_lo[dn]]).to(q)
        return QPData(self.H, q, G, h.expand(q.shape[0], -1))

    def readout(self, z: Tensor) -> Tensor:
        return z + self.u_op

    def forward(self, obs: Tensor, warm_start=None):
        obs = self.check_obs(obs)
        z = -(obs[:, : self.nx] @ self.K.T)
        if self.saturated:  # the box QP's solution: clip (its derivative is the QP's, 0 where a bound is active)
            z = torch.clamp(z, self.u_lo.to(z), self.u_hi.to(z))
        return self.readout(z), None

    def to_cvxpy(self) -> CvxpyForm:
        import cvxpy as cp

        obs = cp.Parameter(self.n_obs, name="obs")
        K = cp.Parameter((self.nu, self.nx), name="K", value=self.K.detach().double().numpy())
        z = cp.Variable(self.nu, name="z")
        x = cp.Variable(self.nx, name="x")  # K @ obs would multiply two parameters (not DPP)
        cons = [x == obs[: self.nx]]
        for i in range(self.nu):
            if np.isfinite(float(self.u_hi[i])):
                cons.append(z[i] <= float(self.u_hi[i]))
            if np.isfinite(float(self.u_lo[i])):
                cons.append(z[i] >= float(self.u_lo[i]))
        prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(z + K @ x)), cons)
        return CvxpyForm(prob, obs, z, {"K": K})

    def describe(self) -> str:
        return (
            f"linear_gain: u = −K x, K ({self.nu}×{self.nx}) from {self.source}, "
            f"{'learned' if self.K.requires_grad else 'fixed'}\n"
            + (f"  saturated: u = clip(−K x, lo, hi), lo = {self.u_lo.tolist()}, hi = {self.u_hi.tolist()}\n"
               f"  as a QP: z* = argmin ½‖z + K x‖² s.t. lo ≤ z ≤ hi ({self.nu} variables; the clip, in closed form)\n"
               if self.saturated else
               f"  as a QP: z* = argmin ½‖z + K x‖² ({self.nu} variables, no constraints; solved in closed form)\n")
            + f"  K = {np.array2string(self.K.detach().numpy(), precision=4)}"
        )


def _register() -> None:
    from e2eqp_cli.policies import register_structure

    register_structure("linear_gain", LinearGainSpec, lambda spec, ctx: LinearGainPolicy(
        spec, ctx.plant, obs_kind=ctx.obs_kind, dtype=ctx.dtype, loss=ctx.loss,
        family=ctx.family() if spec.K == "lmi" else None))


_register()
