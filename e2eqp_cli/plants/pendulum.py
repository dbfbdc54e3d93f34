"""Torque-driven pendulum with the discrete dynamics of Gymnasium's ``Pendulum-v1``, in torch.

State x = [θ, θ̇]: θ in rad from UPRIGHT (θ = 0 up, θ = π hanging), counter-clockwise positive;
input u: torque at the pivot (N·m), saturated at ±max_torque. A uniform rod of mass m and
length l about its end (inertia m l²/3), semi-implicit Euler at dt as Gymnasium writes it:

    u'    = clip(u, −u_max, u_max)
    θ̇⁺   = clip(θ̇ + (3g/(2l) sin θ + 3/(m l²) u') dt, −ω_max, ω_max)
    θ⁺    = θ + θ̇⁺ dt

With the default parameters one step equals the environment's step to rounding (the
environment computes in float32 on its observation; tests/plants/test_plants_pendulum.py), so the
environment's reward −(wrap(θ)² + 0.1 θ̇² + 0.001 u'²) is, summed over an episode, the
quadratic loss with Q = diag(1, 0.1), R = 0.001, θ wrapped: the same task can be trained with
analytic gradients through this model and with ES through the black-box environment.
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from pydantic import Field

from e2eqp_cli.plants.base import ParamValues, Plant, PlantParams, Tensor


class PendulumParams(PlantParams):
    mass: float = Field(1.0, gt=0, description="rod mass m in kg (> 0), 1.0 nominal; randomizable")
    length: float = Field(1.0, gt=0, description="rod length l in m (> 0), 1.0 nominal; randomizable")
    gravity: float = Field(10.0, ge=0, description="gravitational acceleration g in m/s^2 (>= 0), 10.0 as Pendulum-v1")
    dt: float = Field(0.05, gt=0, description="control period in s (> 0), 0.05 as Pendulum-v1")
    max_torque: float = Field(2.0, gt=0, description="actuator limit |u| <= max_torque in N·m (> 0), 2.0 as Pendulum-v1")
    max_speed: float = Field(8.0, gt=0, description="angular speed clip |θ̇| <= max_speed in rad/s (> 0), 8.0 as Pendulum-v1")


class Pendulum(Plant):
    """Gymnasium Pendulum-v1 dynamics, θ = 0 upright; y = x."""

    name = "pendulum"
    Params = PendulumParams
    state_names = ("theta", "theta_dot")
    input_names = ("torque",)
    disturbance_names = ("torque_disturbance",)
    output_names = ("theta", "theta_dot")
    randomizable: ClassVar[tuple[str, ...]] = ("mass", "length")
    units: ClassVar[dict[str, str]] = {"theta": "rad", "theta_dot": "rad/s", "torque": "N·m", "torque_disturbance": "N·m"}

    def _step(self, x: Tensor, u: Tensor, w: Tensor, P: ParamValues) -> Tensor:
        m, l = P["mass"], P["length"]
        p = self.params
        th, thd = x[:, 0], x[:, 1]
        tau = torch.clamp(u[:, 0], -p.max_torque, p.max_torque) + w[:, 0]
        thd_n = thd + (3.0 * p.gravity / (2.0 * l) * torch.sin(th) + 3.0 / (m * l**2) * tau) * p.dt
        thd_n = torch.clamp(thd_n, -p.max_speed, p.max_speed)
        return torch.stack((th + thd_n * p.dt, thd_n), dim=1)

    def energy(self, x: Tensor, p=None) -> Tensor:
        """½ (m l²/3) θ̇² + m g (l/2) cos θ in J (zero potential at the pivot)."""
        self._check_x(x)
        P = self._resolve(p, x)
        m, l = P["mass"], P["length"]
        return 0.5 * m * l**2 / 3.0 * x[:, 1] ** 2 + m * self.params.gravity * 0.5 * l * torch.cos(x[:, 0])

    def input_bounds(self):
        t = self.params.max_torque
        return torch.tensor([-t], dtype=torch.float64), torch.tensor([t], dtype=torch.float64)

    def operating_points(self):
        def at(theta: float):
            return lambda: (torch.tensor([theta, 0.0], dtype=torch.float64), torch.zeros(1, dtype=torch.float64))

        return {"upright": at(0.0), "down": at(math.pi)}
