"""The one-hidden-layer ReLU network u = s(W2 relu(W1 φ(x) + b1) + b2): the baseline the
projection QP is equivalent to. Same parameter layout as `projection` (copy the state dict)."""

from __future__ import annotations

import torch

from e2eqp_cli.policies.base import Policy
from e2eqp_cli.policies.projection import OneHiddenLayer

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
