"""The MPC's prediction model and its condensing (`policies/mpc.py` states the QP).

In deviation coordinates x = x_plant[states] − x_op, u = u_plant − u_op the model is

    x_{k+1} = A x_k + B u_k + E c,         E = [0; dt·I] (nc = n//2, acts on the last nc states)

`resolve_model` turns a spec's `policy.model` into (A, B, …) — the plant's linearization at a
named operating point, optionally a reduced model, or given matrices; `condense` stacks the
prediction X = Φ x_0 + Γ U + Ψ c of x_1..x_N; `steady_state_target` is offset-free MPC's target
(x_s, u_s)(c); `dare` the terminal weight P of `cost.P: dare`.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np
import torch
from pydantic import Field, model_validator

from e2eqp_cli.config.types import Matrix, Strict
from e2eqp_cli.errors import SpecError
from e2eqp_cli.policies.base import as_rect, state_indices

Tensor = torch.Tensor


class ModelSpec(Strict):
    """Prediction model of a model-based QP: given matrices, or the plant's linearization at a
    named operating point (optionally a named reduced model of the plant, e.g. the lander's rigid
    body), restricted to a subset of state coordinates."""

    source: Literal["plant", "matrices"] = "plant"
    operating_point: str | None = Field(None, description="named operating point of the plant")
    reduced: str | None = Field(None, description="a reduced model the plant provides (e.g. `rigid`, `hover`)")
    states: list[str] | None = Field(None, description="plant state names kept in the model (default: all)")
    A: Matrix | None = None
    B: Matrix | None = None
    learn: list[Literal["A", "B"]] = Field(default_factory=list, description="model matrices that are learned")

    @model_validator(mode="after")
    def _check(self) -> ModelSpec:
        if self.source == "matrices" and (self.A is None or self.B is None):
            raise ValueError("source: matrices needs A and B")
        return self


class ResolvedModel(NamedTuple):
    """An MPC's prediction model in deviation coordinates."""

    A: Tensor  # (n, n)
    B: Tensor  # (n, nu)
    state_idx: list[int]  # plant state indices of the model's states
    x_op: Tensor  # (n,)
    u_op: Tensor  # (nu,)
    names: list[str]  # the model's state names


class Condensed(NamedTuple):
    """x_k = Φ_{k-1} x_0 + Γ_{k-1} U + Ψ_{k-1} c for k = 1..N."""

    Phi: Tensor  # (N, n, n)
    Gam: Tensor  # (N, n, N·nu)
    Psi: Tensor  # (N, n, nc)


class SteadyStateTarget(NamedTuple):
    """(x_s, u_s) = (x_r + K_x c, u_r + K_u c), affine in the disturbance c."""

    x_r: Tensor  # (n,)
    K_x: Tensor  # (n, nc)
    u_r: Tensor  # (nu,)
    K_u: Tensor  # (nu, nc)


def _matrices_model(mspec, plant):
    """(A, B, names) of `source: matrices`."""
    nu = plant.nu
    n = len(mspec.A) if isinstance(mspec.A, list) and isinstance(mspec.A[0], list) else None
    if n is None:
        raise SpecError("policy.model.A: expected a list of rows (n × n)")
    A = as_rect(mspec.A, n, n, "policy.model.A")
    B = as_rect(mspec.B, n, nu, "policy.model.B") if isinstance(mspec.B[0], list) else None
    if B is None:
        raise SpecError(f"policy.model.B: expected a list of rows ({n} × {nu})")
    if mspec.states is not None:
        names = list(mspec.states)
        if len(names) != n:
            raise SpecError(f"policy.model.states: {len(names)} names given for a model with {n} states")
    elif n == plant.nx:
        names = list(plant.state_names)
    else:
        raise SpecError(
            f"policy.model: the model has {n} states but the plant has {plant.nx}; "
            "name the plant states it uses in policy.model.states"
        )
    return A, B, names


def _plant_model(mspec, plant, x_full, u_op):
    """(A, B, names) of `source: plant`: the (reduced) plant's linearization, states selected."""
    src = plant
    if mspec.reduced is not None:
        fn = getattr(plant, "reduced_model", None)
        if fn is None:
            raise SpecError(
                f"policy.model.reduced: plant `{getattr(plant, 'name', '?')}` provides no reduced models"
            )
        src = fn(mspec.reduced)
    names = list(src.state_names)
    x0 = x_full[state_indices(names, plant.state_names, "policy.model.reduced")] if src is not plant else x_full
    A, B, _ = src.linearize(x0, u_op)
    A, B = torch.as_tensor(A, dtype=torch.float64), torch.as_tensor(B, dtype=torch.float64)
    if mspec.states is not None:
        keep = state_indices(mspec.states, names, "policy.model.states")
        A, B, names = A[keep][:, keep], B[keep], [names[i] for i in keep]
    return A, B, names


def resolve_model(mspec, plant, dtype=torch.float64) -> ResolvedModel:
    """(A, B, state_idx, x_op (n,), u_op (nu,), state names) of an MPC's prediction model."""
    nu = plant.nu
    x_full = torch.zeros(plant.nx, dtype=torch.float64)
    u_op = torch.zeros(nu, dtype=torch.float64)
    if mspec.operating_point is not None:
        try:
            op = plant.operating_point(mspec.operating_point)
        except SpecError as exc:
            raise SpecError(f"policy.model.operating_point: {exc}") from None
        x_full, u_op = (t.to(torch.float64) for t in op)
    if mspec.source == "plant":
        A, B, names = _plant_model(mspec, plant, x_full, u_op)
    else:
        A, B, names = _matrices_model(mspec, plant)
    idx = state_indices(names, plant.state_names, "policy.model.states")
    return ResolvedModel(A.to(dtype), B.to(dtype), idx, x_full[idx].to(dtype), u_op.to(dtype), names)


def condense(A: Tensor, B: Tensor, E: Tensor, N: int) -> Condensed:
    """Φ (N, n, n), Γ (N, n, N·nu), Ψ (N, n, nc) with x_k = Φ_{k-1} x_0 + Γ_{k-1} U + Ψ_{k-1} c."""
    n, nu = B.shape
    Phi, Psi, cols = [], [], []
    Ak, S = torch.eye(n, dtype=A.dtype), torch.zeros_like(E)
    AkB = []  # A^k B
    for _ in range(N):
        S = S + Ak @ E
        AkB.append(Ak @ B)
        Ak = A @ Ak
        Phi.append(Ak)
        Psi.append(S)
    zero = torch.zeros(n, nu, dtype=A.dtype)
    for k in range(N):  # row block k is x_{k+1}: column j holds A^{k-j} B for j ≤ k
        cols.append(torch.cat([AkB[k - j] if j <= k else zero for j in range(N)], dim=1))
    return Condensed(torch.stack(Phi), torch.stack(cols), torch.stack(Psi))


def steady_state_target(A: Tensor, B: Tensor, E: Tensor, r: Tensor) -> SteadyStateTarget:
    """Offset-free target (x_s, u_s) = (x_r + K_x c, u_r + K_u c), affine in the disturbance c.

    Solves (A − I) x_s + B u_s = −E c with x_s[:n−nc] = r[:n−nc] for the minimum-norm
    (x_s − r, u_s). A (n, n), B (n, nu), E (n, nc), r (n,) -> x_r (n,), K_x (n, nc), u_r (nu,),
    K_u (nu, nc). Differentiable in A and B (a learned model)."""
    n, nu = B.shape
    nc = E.shape[1]
    nt = n - nc
    eye = torch.eye(n, dtype=A.dtype)
    M = torch.cat([torch.cat([A - eye, B], 1), torch.cat([eye[:nt], torch.zeros(nt, nu, dtype=A.dtype)], 1)], 0)
    Mp = torch.linalg.pinv(M)  # (n + nu, n + nt)
    rhs_r = torch.cat([-(A - eye) @ r, torch.zeros(nt, dtype=A.dtype)])
    rhs_c = torch.cat([-E, torch.zeros(nt, nc, dtype=A.dtype)], 0)
    d_r, K = Mp @ rhs_r, Mp @ rhs_c
    return SteadyStateTarget(r + d_r[:n], K[:n], d_r[n:], K[n:])


def dare(A: Tensor, B: Tensor, Q: Tensor, R: Tensor) -> Tensor:
    """The stabilizing solution P of the discrete algebraic Riccati equation (symmetrized)."""
    from scipy.linalg import solve_discrete_are

    try:
        P = solve_discrete_are(A.double().numpy(), B.double().numpy(), Q.double().numpy(), R.double().numpy())
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise SpecError(f"policy.cost.P: dare has no stabilizing solution for this model and Q, R ({exc})") from None
    return torch.tensor(0.5 * (P + P.T), dtype=A.dtype)
