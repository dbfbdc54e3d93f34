"""State estimators between the plant's measurement and the policy's observation.

- `none`: the policy sees the plant state x.
- `luenberger`: the paper's disturbance-augmented observer (§IV-C)
  ξ = [x̂; ĉ],  ξ⁺ = [[A, E], [0, I]] ξ + [B; 0](u − u_op) + [L_x; L_c](y − y_op − C x̂),
  in deviation coordinates of the policy's model, E = [0; dt·I] on the rate half of the state.
- `history`: the last T_ini inputs and (noisy) outputs, for DeePC.

All are batched: `init(x0, y0)`, `observe(state, x) -> obs`, and
`update(state, y=y_t, u=u_t, y_next=y_{t+1}, x_next=x_{t+1}) -> state`: the Luenberger observer is
in prediction form (it corrects with y_t), the history appends y_{t+1}.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Literal

import torch
from pydantic import Field

from e2eqp_cli.config.types import Matrix, PositiveInt, Strict
from e2eqp_cli.errors import SpecError


@dataclass(frozen=True)
class EstimatorKind:
    """A registered estimator: its spec model, what it feeds the policy (`state`, `estimate`,
    `history`), and `build(spec, plant, policy, dtype)`."""

    name: str
    spec: type
    obs_kind: str
    build: Callable


ESTIMATORS: dict[str, EstimatorKind] = {}


def register_estimator(name: str, spec: type, obs_kind: str, build: Callable) -> None:
    ESTIMATORS[name] = EstimatorKind(name, spec, obs_kind, build)
    from e2eqp_cli.config import registry

    registry.changed()


def build_estimator(spec, plant, policy, dtype=torch.float64):
    return ESTIMATORS[spec.kind].build(spec, plant, policy, dtype)


class NoEstimatorSpec(Strict):
    """The policy sees the plant state."""

    kind: Literal["none"] = "none"


class LuenbergerSpec(Strict):
    """[x; c]⁺ = [[A, E], [0, I]][x; c] + [B; 0]u + [L_x; L_c](y − ŷ), E = [0; dt·I]."""

    kind: Literal["luenberger"]
    L_x: Matrix = Field(0.5, description="initial state-correction gain (scalar, diagonal or matrix)")
    L_c: Matrix = Field(1.0, description="initial disturbance-correction gain")
    learn: bool = True
    measurement_noise: Annotated[float, Field(ge=0)] = Field(0.0, description="std of noise on y")


class HistorySpec(Strict):
    """The last T_ini inputs and outputs (for DeePC)."""

    kind: Literal["history"]
    T_ini: PositiveInt = 4
    measurement_noise: Annotated[float, Field(ge=0)] = 0.0


class NoEstimator(torch.nn.Module):
    kind = "none"
    obs_kind = "state"

    def init(self, x0: torch.Tensor, y0: torch.Tensor):
        return x0

    def observe(self, state, x: torch.Tensor) -> torch.Tensor:
        return x

    def update(self, state, *, y, u, y_next, x_next):
        return x_next

    def learnable(self) -> dict[str, torch.nn.Parameter]:
        return {}


def _gain(value, rows: int, cols: int, blocks: int, dtype) -> torch.Tensor:
    """A gain matrix from a spec matrix: scalar a -> a·[I; I; ...] (one identity per block of
    `cols` rows, zeros elsewhere), a list of `blocks` numbers -> [a₁I; a₂I; ...], a list of `rows`
    numbers (rows == cols) -> diag, or the full rows × cols matrix."""
    if isinstance(value, float):
        value = [value] * blocks
    t = torch.as_tensor(value, dtype=dtype)
    if t.dim() == 2:
        if tuple(t.shape) != (rows, cols):
            raise SpecError(f"estimator gain: expected a {rows}×{cols} matrix, got {tuple(t.shape)}")
        return t.clone()
    if t.numel() == blocks:
        L = torch.zeros(rows, cols, dtype=dtype)
        for i in range(blocks):
            r0 = i * cols
            if r0 + cols > rows:
                break
            L[r0:r0 + cols] = t[i] * torch.eye(cols, dtype=dtype)
        return L
    if t.numel() == rows and rows == cols:
        return torch.diag(t)
    raise SpecError(
        f"estimator gain: expected a scalar, {blocks} block values, or a {rows}×{cols} matrix; got {t.numel()} values"
    )


class LuenbergerEstimator(torch.nn.Module):
    """Disturbance-augmented Luenberger observer with learnable L_x (n×ny) and L_c (nc×ny).

    Args:
        A (n,n), B (n,nu): the policy's discrete model (deviation coordinates).
        C (ny,n): which model states are measured. E (n,nc): how ĉ enters the model.
        x_op (n,), u_op (nu,), y_op (ny,): operating point; plant_to_model (n_plant→n) index list.
    """

    kind = "luenberger"
    obs_kind = "estimate"

    def __init__(self, spec, A, B, C, E, x_op, u_op, y_op, state_idx, dtype=torch.float64):
        super().__init__()
        n, nc, ny = A.shape[0], E.shape[1], C.shape[0]
        for name, t in (("A", A), ("B", B), ("C", C), ("E", E)):
            self.register_buffer(name, torch.as_tensor(t, dtype=dtype))
        self.register_buffer("x_op", torch.as_tensor(x_op, dtype=dtype))
        self.register_buffer("u_op", torch.as_tensor(u_op, dtype=dtype))
        self.register_buffer("y_op", torch.as_tensor(y_op, dtype=dtype))
        self.state_idx = list(state_idx)
        self.noise = float(spec.measurement_noise)
        Lx = _gain(spec.L_x, n, ny, max(1, n // ny), dtype)
        Lc = _gain(spec.L_c, nc, ny, max(1, nc // ny), dtype)
        self.L_x = torch.nn.Parameter(Lx, requires_grad=spec.learn)
        self.L_c = torch.nn.Parameter(Lc, requires_grad=spec.learn)
        self.n, self.nc = n, nc

    def init(self, x0: torch.Tensor, y0: torch.Tensor):
        """x̂₀: measured states from y₀ (least squares through C), the rest zero; ĉ₀ = 0."""
        dy = y0 - self.y_op
        xh = dy @ torch.linalg.pinv(self.C).T
        return torch.cat([xh, torch.zeros(x0.shape[0], self.nc, dtype=x0.dtype, device=x0.device)], dim=1)

    def observe(self, state, x: torch.Tensor) -> torch.Tensor:
        return state

    def update(self, state, *, y, u, y_next, x_next):
        xh, ch = state[:, : self.n], state[:, self.n:]
        innov = (y - self.y_op) - xh @ self.C.T
        du = u - self.u_op
        xh_n = xh @ self.A.T + du @ self.B.T + ch @ self.E.T + innov @ self.L_x.T
        ch_n = ch + innov @ self.L_c.T
        return torch.cat([xh_n, ch_n], dim=1)

    def learnable(self) -> dict[str, torch.nn.Parameter]:
        return {k: p for k, p in (("L_x", self.L_x), ("L_c", self.L_c)) if p.requires_grad}


class HistoryEstimator(torch.nn.Module):
    """obs_t = [u_{t−T_ini}, …, u_{t−1}, y_{t−T_ini+1}, …, y_t] flattened (time-major)."""

    kind = "history"
    obs_kind = "history"

    def __init__(self, spec, u_init: torch.Tensor, dtype=torch.float64):
        super().__init__()
        self.T_ini = int(spec.T_ini)
        self.noise = float(spec.measurement_noise)
        self.register_buffer("u_init", torch.as_tensor(u_init, dtype=dtype).reshape(-1))

    def init(self, x0, y0):
        M = y0.shape[0]
        U = self.u_init.expand(M, self.T_ini, -1).clone()
        Y = y0[:, None, :].expand(M, self.T_ini, y0.shape[1]).clone()
        return (U, Y)

    def observe(self, state, x):
        U, Y = state
        return torch.cat([U.reshape(U.shape[0], -1), Y.reshape(Y.shape[0], -1)], dim=1)

    def update(self, state, *, y, u, y_next, x_next):
        U, Y = state
        U = torch.cat([U[:, 1:], u[:, None, :]], dim=1)
        Y = torch.cat([Y[:, 1:], y_next[:, None, :]], dim=1)
        return (U, Y)

    def learnable(self):
        return {}


# --------------------------------------------------------------------------------- builders
def _build_luenberger(spec, plant, policy, dtype):
    model = policy.prediction_model()
    if model is None:
        raise SpecError(
            f"estimator.kind: luenberger needs a model-based policy (mpc); `{policy.structure}` has no prediction model"
        )
    A, B, idx = model.A, model.B, list(model.state_idx)
    n = A.shape[0]
    names = [plant.state_names[i] for i in idx]
    C = torch.zeros(plant.ny, n, dtype=dtype)
    for r, out_name in enumerate(plant.output_names):
        if out_name not in names:
            raise SpecError(
                f"estimator.kind: luenberger: the plant output `{out_name}` is not a state of the policy's model ({', '.join(names)})"
            )
        C[r, names.index(out_name)] = 1.0
    x_op = torch.as_tensor(model.x_op, dtype=dtype)
    return LuenbergerEstimator(spec, A, B, C, model.E.to(dtype), x_op, model.u_op, C @ x_op, idx, dtype)


def _build_history(spec, plant, policy, dtype):
    pol_T = getattr(policy, "T_ini", spec.T_ini)
    if pol_T != spec.T_ini:
        raise SpecError(f"estimator.T_ini ({spec.T_ini}) must equal policy.T_ini ({pol_T})")
    u_op = getattr(policy, "u_op", None)
    u0 = torch.zeros(plant.nu, dtype=dtype) if u_op is None else torch.as_tensor(u_op, dtype=dtype)
    return HistoryEstimator(spec, u0, dtype)


register_estimator("none", NoEstimatorSpec, "state", lambda spec, plant, policy, dtype: NoEstimator())
register_estimator("luenberger", LuenbergerSpec, "estimate", _build_luenberger)
register_estimator("history", HistorySpec, "history", _build_history)
