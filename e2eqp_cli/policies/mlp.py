"""The one-hidden-layer ReLU network u = s(W2 relu(W1 φ(x) + b1) + b2): the baseline the
projection QP is equivalent to. Same parameter layout as `projection` (copy the state dict)."""

from __future__ import annotations

from typing import Literal

import torch

from e2eqp_cli.policies.base import Policy
from e2eqp_cli.policies.projection import OneHiddenLayer, ProjectionSpec


class MLPSpec(ProjectionSpec):
    """u = W2 relu(W1 x + b1) + b2, same parameter layout as `projection`."""

    structure: Literal["mlp"]  # type: ignore[assignment]

Tensor = torch.Tensor


class MLPPolicy(OneHiddenLayer, Policy):
    structure = "mlp"

    def __init__(self, spec, plant, *, obs_kind: str = "state", dtype=torch.float64, generator=None):
        super().__init__()
        self._init_layer(spec, plant, obs_kind, dtype, generator)

    def forward(self, obs: Tensor, warm_start=None):
        obs = self.check_obs(obs)
        return self.output(torch.relu(self.pre_activation(obs))), None

    def describe(self) -> str:
        return (
            f"mlp (no QP): u = s·(W2 relu(W1 φ(x) + b1) + b2), hidden width {self.hidden}\n  "
            + self._layout_text()
        )


def _register() -> None:
    from e2eqp_cli.policies import register_structure

    register_structure("mlp", MLPSpec, lambda spec, ctx: MLPPolicy(
        spec, ctx.plant, obs_kind=ctx.obs_kind, dtype=ctx.dtype, generator=ctx.generator))


_register()
