"""Double integrator with uncertain input gain and damping: the paper's robust-control benchmark.

    x = [position, velocity],  x⁺ = A x + B u + Bw w,
    A = [[1, dt], [0, 1 − c·dt]],  B = b·[dt²/2, dt]ᵀ,  Bw = [dt²/2, dt]ᵀ,

with input gain b (``input_gain``) and damping c (``damping``), both randomizable. The damping
enters as a forward-Euler term on the velocity; Bw is the *nominal* input direction (b = 1,
c = 0) so that the disturbance channel does not change across the plant family.
"""

from __future__ import annotations

from typing import ClassVar

import torch
from pydantic import Field

from e2eqp_cli.plants.base import ParamValues, Plant, PlantParams, Tensor


class DoubleIntegratorParams(PlantParams):
    dt: float = Field(0.1, gt=0, description="control period in s (> 0), 0.1 nominal")
    input_gain: float = Field(1.0, gt=0, description="input gain b (acceleration per unit input, > 0), 1.0 nominal; randomizable")
    damping: float = Field(0.0, ge=0, description="velocity damping c in 1/s (>= 0), 0.0 nominal; randomizable")


class DoubleIntegrator(Plant):
    """x⁺ = [[1, dt], [0, 1 − c dt]] x + b [dt²/2, dt]ᵀ u + [dt²/2, dt]ᵀ w; y = x."""

    name = "double_integrator"
    Params = DoubleIntegratorParams
    state_names = ("position", "velocity")
    input_names = ("u",)
    disturbance_names = ("w",)
    output_names = ("position", "velocity")
    randomizable: ClassVar[tuple[str, ...]] = ("input_gain", "damping")
    units: ClassVar[dict[str, str]] = {"position": "m", "velocity": "m/s", "u": "m/s²", "w": "m/s²"}

    def _step(self, x: Tensor, u: Tensor, w: Tensor, P: ParamValues) -> Tensor:
        dt = self.dt
        pos, vel = x[:, 0], x[:, 1]
        bu = P["input_gain"] * u[:, 0]
        w = w[:, 0]
        return torch.stack(
            (
                pos + dt * vel + 0.5 * dt**2 * (bu + w),
                (1.0 - P["damping"] * dt) * vel + dt * (bu + w),
            ),
            dim=1,
        )

    def energy(self, x: Tensor, p=None) -> Tensor:
        """Kinetic energy ½ v² per unit mass."""
        self._check_x(x)
        return 0.5 * x[:, 1] ** 2

    def operating_points(self):
        return {"origin": lambda: (torch.zeros(2, dtype=torch.float64), torch.zeros(1, dtype=torch.float64))}
