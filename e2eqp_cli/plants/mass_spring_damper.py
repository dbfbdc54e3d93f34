"""Mass on a hardening (Duffing) spring with viscous damping, force input, position output.

    m ẍ = −k x − k₃ x³ − c ẋ + u + w,     y = x,

integrated with RK4 at ``substeps`` sub-steps per control period (u, w held). The output is the
position only, as in a data-driven (DeePC) experiment where the controller sees input-output
data and no state. State [position, velocity], input force u, disturbance force w (both N).
"""

from __future__ import annotations

from typing import ClassVar

import torch
from pydantic import Field, model_validator

from e2eqp_cli.plants.base import ContinuousParams, ContinuousPlant, ParamValues, Tensor


class MassSpringDamperParams(ContinuousParams):
    mass: float = Field(1.0, gt=0, description="mass m in kg (> 0), 1.0 nominal; randomizable")
    stiffness: float = Field(1.0, ge=0, description="linear spring constant k in N/m (>= 0), 1.0 nominal; randomizable")
    cubic_stiffness: float = Field(0.5, ge=0, description="hardening spring constant k3 in N/m^3 (>= 0), 0.5 nominal; randomizable")
    damping: float = Field(0.2, ge=0, description="viscous damping c in N·s/m (>= 0), 0.2 nominal; randomizable")
    dt: float = Field(0.1, gt=0, description="control period in s (> 0), 0.1 nominal")
    force_max: float | None = Field(None, gt=0, description="actuator limit |u| <= force_max in N (> 0); none = unbounded")

    @model_validator(mode="after")
    def _resolved(self):
        # RK4 is stable only for h·ω below ~2.8; ask for more substeps rather than return garbage.
        omega = (self.stiffness / self.mass) ** 0.5
        if omega * self.dt / self.substeps > 1.0:
            raise ValueError(
                f"substeps = {self.substeps} is too few: the spring's natural frequency {omega:.3g} rad/s "
                f"times the sub-step {self.dt / self.substeps:.3g} s exceeds 1; raise substeps"
            )
        return self


class MassSpringDamper(ContinuousPlant):
    """m ẍ = −k x − k₃ x³ − c ẋ + u + w; y = x (position)."""

    name = "mass_spring_damper"
    Params = MassSpringDamperParams
    state_names = ("position", "velocity")
    input_names = ("force",)
    units: ClassVar[dict[str, str]] = {"position": "m", "velocity": "m/s", "force": "N", "force_disturbance": "N"}
    disturbance_names = ("force_disturbance",)
    output_names = ("position",)
    randomizable: ClassVar[tuple[str, ...]] = ("mass", "stiffness", "cubic_stiffness", "damping")

    def _xdot(self, x: Tensor, u: Tensor, w: Tensor, P: ParamValues) -> Tensor:
        pos, vel = x[:, 0], x[:, 1]
        force = u[:, 0] + w[:, 0] - P["stiffness"] * pos - P["cubic_stiffness"] * pos**3 - P["damping"] * vel
        return torch.stack((vel, force / P["mass"]), dim=1)

    def output(self, x: Tensor) -> Tensor:
        self._check_x(x)
        return x[:, :1]

    def energy(self, x: Tensor, p=None) -> Tensor:
        """½ m v² + ½ k x² + ¼ k₃ x⁴ in J."""
        self._check_x(x)
        P = self._resolve(p, x)
        pos, vel = x[:, 0], x[:, 1]
        return 0.5 * P["mass"] * vel**2 + 0.5 * P["stiffness"] * pos**2 + 0.25 * P["cubic_stiffness"] * pos**4

    def input_bounds(self):
        fmax = self.params.force_max
        if fmax is None:
            return None
        return torch.tensor([-fmax], dtype=torch.float64), torch.tensor([fmax], dtype=torch.float64)

    def operating_points(self):
        return {"origin": lambda: (torch.zeros(2, dtype=torch.float64), torch.zeros(1, dtype=torch.float64))}
