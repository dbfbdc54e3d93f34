"""The lander's rigid-body model for an MPC's prediction (`policy.model.reduced: rigid`): the body
with the fuel lumped at its CoM, mass m = m₁ + m_f, inertia J, lever arm l₁, no slosh coordinate
(equations in `plants/lander.py`). A mixin of `Lander`."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from e2eqp_cli.errors import ShapeError, SpecError, did_you_mean
from e2eqp_cli.plants.base import ParamValues, Tensor, rk4

if TYPE_CHECKING:
    from e2eqp_cli.plants.lander import Lander


class LanderRigidModel:
    """`Lander`'s rigid model: `reduced_model("rigid")`, `rigid_xdot`, `rigid_step`, `rigid_model`."""

    def reduced_model(self, name: str) -> RigidModel:
        """A named reduced model for an MPC's prediction (`policy.model.reduced`): `rigid`."""
        if name != "rigid":
            raise SpecError(
                f"unknown reduced model `{name}` of plant `lander`; known: rigid.{did_you_mean(name, ['rigid'])}"
            )
        return RigidModel(self)

    def _rigid_args(self, xr, u, w, p):
        if not isinstance(xr, Tensor) or xr.ndim != 2 or xr.shape[1] != 6:
            raise ShapeError(
                "xr: expected shape (M, 6) = [y, z, phi, y_dot, z_dot, phi_dot], "
                f"got {tuple(getattr(xr, 'shape', ()))}"
            )
        x8 = xr.new_zeros(xr.shape[0], 8)  # only to reuse the shape checks and parameter lookup
        _, u, w = self._check_xuw(x8, u, w)
        return u, w, self._resolve(p, x8)

    def rigid_xdot(self, xr: Tensor, u: Tensor, w: Tensor | None = None, p=None) -> Tensor:
        """Rigid-body model (fuel lumped at the CoM): xr (M, 6) = [y, z, φ, ẏ, ż, φ̇] -> ẋr (M, 6)."""
        u, w, P = self._rigid_args(xr, u, w, p)
        return self._rigid_xdot(xr, u, w, P)

    def _rigid_xdot(self, xr: Tensor, u: Tensor, w: Tensor, P: ParamValues) -> Tensor:
        m1, mf = self._masses(P)
        m = m1 + mf
        F, delta = u[:, 0], u[:, 1]
        a = xr[:, 2] + delta
        return torch.stack(
            (
                xr[:, 3],
                xr[:, 4],
                xr[:, 5],
                (F * torch.sin(a) + w[:, 0]) / m,
                (F * torch.cos(a) + w[:, 1]) / m - self.params.gravity,
                -F * P["thrust_arm"] * torch.sin(delta) / P["inertia"],
            ),
            1,
        )

    def rigid_step(self, xr: Tensor, u: Tensor, w: Tensor | None = None, p=None) -> Tensor:
        """One control period of the rigid model (same RK4 as `step`): xr (M, 6) -> (M, 6)."""
        u, w, P = self._rigid_args(xr, u, w, p)
        return rk4(lambda z: self._rigid_xdot(z, u, w, P), xr, self.dt, self.params.substeps)

    def rigid_model(self, p=None) -> tuple[Tensor, Tensor]:
        """Discrete rigid-body linearization at hover: xr⁺ ≈ A xr + B (u − u_hover).

        The MPC's model: xr = [y, z, φ, ẏ, ż, φ̇] (6 states), u = [F, δ], about φ = 0 and
        u_hover = [(m₁ + m_f) g, 0] (the `hover` operating point of the full plant). For this
        chain of integrators the RK4 step is exact, so (A, B) is the zero-order-hold
        discretization of the continuous linearization. Returns A (6, 6), B (6, 2), float64.
        """
        p1 = {k: torch.as_tensor(v, dtype=torch.float64).detach().reshape(1) for k, v in (p or {}).items()}
        m1, mf = self._masses(self._resolve(p1, torch.zeros(1, 8, dtype=torch.float64)))
        m = float(m1 + mf)
        u0 = torch.tensor([m * self.params.gravity, 0.0], dtype=torch.float64)
        x0 = torch.zeros(6, dtype=torch.float64)
        w0 = torch.zeros(1, 2, dtype=torch.float64)

        def f(xr, u):
            return self.rigid_step(xr[None], u[None], w0, p1)[0]

        A, B = torch.autograd.functional.jacobian(f, (x0, u0))
        return A, B


class RigidModel:
    """The lander's rigid-body model (fuel lumped at the CoM) as a reduced model: its state names
    and the discrete Jacobians of `Lander.rigid_step`, the interface an MPC's prediction needs."""

    def __init__(self, plant: Lander):
        self.plant = plant
        self.state_names = plant.rigid_state_names

    def linearize(self, x0: Tensor, u0: Tensor, p=None) -> tuple[Tensor, Tensor, Tensor]:
        """A (6, 6), B (6, 2), Bw (6, 2) = ∂ rigid_step / ∂(xr, u, w) at (x0 (6,), u0 (2,), w = 0)."""
        x0 = torch.as_tensor(x0, dtype=torch.float64).detach()
        if x0.shape != (6,):
            raise ShapeError(f"x0: expected shape (6,) = [y, z, phi, y_dot, z_dot, phi_dot], got {tuple(x0.shape)}")
        u0 = self.plant._unbatched(u0, 2, "u0")
        w0 = torch.zeros(2, dtype=torch.float64)
        p1 = {k: torch.as_tensor(v, dtype=torch.float64).detach().reshape(1) for k, v in (p or {}).items()}

        def f(xr, u, w):
            return self.plant.rigid_step(xr[None], u[None], w[None], p1)[0]

        A, B, Bw = torch.autograd.functional.jacobian(f, (x0, u0, w0))
        return A, B, Bw
