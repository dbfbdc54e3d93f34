"""Cart-pole in manipulator form (Robotic Exploration Lab convention).

State x = [p, ṗ, θ, θ̇]: cart position p (m, positive right), pole angle θ (rad) measured from
hanging DOWN (θ = 0 hanging, θ = π upright), counter-clockwise positive seen with p to the right
and up up, so the pole's point mass sits at (p + l sin θ, −l cos θ). Input u: horizontal force on
the cart (N, positive right); disturbance w: an extra horizontal force on the cart (N).

The pole is massless with a point mass m_p at distance l from the pivot (l is that distance;
it is not a rod's half-length). With q = [p, θ]:

    M(q) q̈ + C(q, q̇) q̇ + G(q) = B (u + w),
    M = [[m_c + m_p, m_p l cos θ], [m_p l cos θ, m_p l²]],
    C = [[0, −m_p l θ̇ sin θ], [0, 0]],   G = [0, m_p g l sin θ],   B = [1, 0]ᵀ,

solved in closed form (det M = m_p l² (m_c + m_p sin² θ) > 0) and integrated with RK4 at
``substeps`` sub-steps per control period. Energy E = ½(m_c + m_p)ṗ² + m_p l cos θ ṗ θ̇ +
½ m_p l² θ̇² − m_p g l cos θ.

Gymnasium's CartPole uses a rod of half-length L with θ_g = 0 upright; it reduces to these
equations with θ_g = π − θ, masspole = 4/3 m_p, length = 3/4 l, polemass_length = m_p l,
total_mass = m_c + m_p (see tests/plants/test_plants_cartpole.py).
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from pydantic import Field

from e2eqp_cli.plants.base import ContinuousParams, ContinuousPlant, ParamValues, Tensor


class CartPoleParams(ContinuousParams):
    cart_mass: float = Field(1.0, gt=0, description="cart mass m_c in kg (> 0), 1.0 nominal; randomizable")
    pole_mass: float = Field(0.2, gt=0, description="pole point mass m_p in kg (> 0), 0.2 nominal; randomizable")
    pole_length: float = Field(0.5, gt=0, description="pivot-to-point-mass distance l in m (> 0; massless pole), 0.5 nominal; randomizable")
    gravity: float = Field(9.81, ge=0, description="gravitational acceleration g in m/s^2 (>= 0), 9.81 nominal")
    dt: float = Field(0.05, gt=0, description="control period in s (> 0), 0.05 nominal")
    force_max: float | None = Field(None, gt=0, description="actuator limit |u| <= force_max in N (> 0); none = unbounded")


class CartPole(ContinuousPlant):
    """Cart-pole, θ = 0 hanging down, θ = π upright; y = x."""

    name = "cartpole"
    Params = CartPoleParams
    state_names = ("p", "p_dot", "theta", "theta_dot")
    input_names = ("force",)
    units: ClassVar[dict[str, str]] = {"p": "m", "p_dot": "m/s", "theta": "rad", "theta_dot": "rad/s", "force": "N", "force_disturbance": "N"}
    disturbance_names = ("force_disturbance",)
    output_names = ("p", "p_dot", "theta", "theta_dot")
    randomizable: ClassVar[tuple[str, ...]] = ("cart_mass", "pole_mass", "pole_length")

    def _xdot(self, x: Tensor, u: Tensor, w: Tensor, P: ParamValues) -> Tensor:
        mc, mp, l = P["cart_mass"], P["pole_mass"], P["pole_length"]
        g = self.params.gravity
        pd, th, thd = x[:, 1], x[:, 2], x[:, 3]
        s, c = torch.sin(th), torch.cos(th)
        # M q̈ = r with r = B(u + w) − C q̇ − G
        r1 = u[:, 0] + w[:, 0] + mp * l * s * thd**2
        r2 = -mp * g * l * s
        m11, m12, m22 = mc + mp, mp * l * c, mp * l**2
        det = m11 * m22 - m12**2
        pdd = (m22 * r1 - m12 * r2) / det
        thdd = (m11 * r2 - m12 * r1) / det
        return torch.stack((pd, pdd, thd, thdd), dim=1)

    def energy(self, x: Tensor, p=None) -> Tensor:
        """Kinetic plus potential energy in J (zero potential at the pivot height)."""
        self._check_x(x)
        P = self._resolve(p, x)
        mc, mp, l = P["cart_mass"], P["pole_mass"], P["pole_length"]
        pd, th, thd = x[:, 1], x[:, 2], x[:, 3]
        c = torch.cos(th)
        T = 0.5 * (mc + mp) * pd**2 + mp * l * c * pd * thd + 0.5 * mp * l**2 * thd**2
        return T - mp * self.params.gravity * l * c

    def input_bounds(self):
        fmax = self.params.force_max
        if fmax is None:
            return None
        return torch.tensor([-fmax], dtype=torch.float64), torch.tensor([fmax], dtype=torch.float64)

    def operating_points(self):
        def at(theta: float):
            return lambda: (
                torch.tensor([0.0, 0.0, theta, 0.0], dtype=torch.float64),
                torch.zeros(1, dtype=torch.float64),
            )

        return {"down": at(0.0), "upright": at(math.pi)}
