"""What a structure is built from: the spec pieces every structure shares, the construction
context (`BuildContext`) a registered `build(spec, ctx)` receives, and the prediction model a
model-based policy exposes (`PredictionModel`, with the disturbance-model convention E = [0; dt·I])."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import torch
from pydantic import Field

from e2eqp_cli.config.types import PositiveInt, Strict
from e2eqp_cli.errors import SpecError

Tensor = torch.Tensor


class SolverSpec(Strict):
    """The QP solver's options (e2eqp_cli.qp.SolverOptions) for this policy's QPs."""

    tol: Annotated[float, Field(gt=0)] | None = Field(None, description="relative KKT tolerance (default 1e-9)")
    max_iter: PositiveInt | None = Field(None, description="interior-point fallback iterations (default 50)")
    active_set_iter: PositiveInt | None = Field(None, description="torch active-set iterations before the fallback (default 25)")
    kernel: bool | None = Field(None, description="use the compiled CPU kernels (default: on unless E2EQP_KERNEL=torch)")
    kernel_steps: PositiveInt | None = Field(None, description="the kernels' steps per member before the torch path")
    threads: PositiveInt | None = Field(None, description="threads the compiled kernels split the batch over (default: torch's)")


class PolicySpecBase(Strict):
    """Fields every policy structure's spec model has (`policy.solver`, `policy.learn`, `policy.features`)."""

    solver: SolverSpec | None = Field(None, description="QP solver options (tolerance, limits, kernels, threads)")
    learn: list[str] | None = Field(None, description="names of learned parameters (default: the structure's usual set)")
    features: list[str] | None = Field(
        None, description="observation features: state names, or sin(name)/cos(name) for angles"
    )


class BoundsSpec(Strict):
    """Box bounds; `plant` takes the plant's actuator limits."""

    lo: list[float] | None = None
    hi: list[float] | None = None
    from_plant: bool = Field(False, description="use the plant's input bounds")


@dataclass
class BuildContext:
    """Everything a structure may need to build itself besides its own spec section.

    plant: the plant; obs_kind: what the rollout feeds (`state`, `estimate` [x̂; ĉ] or `history`);
    base_dir: the spec file's folder (relative paths in a spec); history: the history estimator's
    T_ini; loss: the objective's loss section; generator: seeded generator for initial weights;
    randomize: the plant's randomized parameters (`family()` linearizes over their vertices).
    """

    plant: Any
    obs_kind: str = "state"
    base_dir: Path = Path(".")
    dtype: torch.dtype = torch.float64
    history: int | None = None
    loss: Any = None
    generator: torch.Generator | None = None
    randomize: dict | None = None
    family_override: list | None = None

    def family(self) -> list | None:
        """[(A_i, B_i)] of the plant linearized at its first operating point at every vertex of the
        randomized parameters' supports (affine families are certified by their vertices); None
        when neither a family nor the randomized parameters were given."""
        if self.family_override is not None:
            return self.family_override
        if self.randomize is None:
            return None
        return family_vertices(self.plant, self.randomize)


def disturbance_input_matrix(n: int, dt: float, dtype=torch.float64) -> Tensor:
    """The disturbance model's E (n, n/2) = [0; dt·I]: a constant disturbance ĉ enters the rate half
    of a model state [positions; rates] like an acceleration (the paper's §IV-C offset-free model)."""
    nc = n // 2
    E = torch.zeros(n, nc, dtype=dtype)
    E[n - nc:] = dt * torch.eye(nc, dtype=dtype)
    return E


@dataclass
class PredictionModel:
    """A policy's linear prediction model in deviation coordinates, x⁺ − x_op = A(x − x_op) +
    B(u − u_op) + E c, over the plant states `state_idx` (what an observer needs)."""

    A: Tensor
    B: Tensor
    E: Tensor
    x_op: Tensor
    u_op: Tensor
    state_idx: list[int]


def family_vertices(plant, randomize: dict) -> list:
    """[(A_i, B_i)] of `plant` linearized at its first operating point at every vertex of the
    supports of the randomized parameters `randomize` (name -> distribution)."""
    import itertools

    names = list(randomize)
    if not names:
        raise SpecError("policy.K: lmi needs plant.randomize (the plant family) to design over")
    ops = plant.operating_points()
    x0, u0 = next(iter(ops.values()))() if ops else (torch.zeros(plant.nx), torch.zeros(plant.nu))
    out = []
    for corner in itertools.product(*(randomize[n].support for n in names)):
        A, B, _ = plant.linearize(torch.as_tensor(x0, dtype=torch.float64), torch.as_tensor(u0, dtype=torch.float64),
                                  {n: float(v) for n, v in zip(names, corner)})
        out.append((A.numpy(), B.numpy()))
    return out
