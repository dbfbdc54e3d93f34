"""Crazyflie-like quadrotor: translational dynamics with first-order attitude and thrust lags.

Conventions: world frame ENU (x east, y north, z up), yaw held at 0 by the onboard controller.
Roll φ and pitch θ are Z-Y-X Euler angles (right-handed rotations about the body x and y axes),
so with yaw 0 the thrust direction (body z axis) in the world is
    e_T = (sin θ cos φ, −sin φ, cos θ cos φ):
a positive PITCH accelerates toward +x, a positive ROLL accelerates toward −y.

State x = [p_x, p_y, p_z, v_x, v_y, v_z, φ, θ, T] (nx = 9; m, m/s, rad, rad, N): position,
velocity, and the ACTUAL roll, pitch and collective thrust, which track the commands
u = [φ_c, θ_c, T_c] (rad, rad, N) through first-order lags standing in for the onboard 500 Hz
attitude loop and the motors:
    ṗ = v,
    v̇ = (T/m) e_T − g e_z − (k_d/m)(v − v_wind),
    φ̇ = (φ_c − φ)/τ_att,   θ̇ = (θ_c − θ)/τ_att,   Ṫ = (T_c − T)/τ_T.
Disturbance w = v_wind (nw = 3, m/s, world frame), supplied per control step by the sampler
(mean crosswind + gust); the drag is linear and isotropic. Output y = p (ny = 3), noise-free
(the caller adds motion-capture noise). Control period dt = 1/45 s (the paper's MPC rate),
RK4 at ``substeps`` sub-steps.

Drag: k_d = 0.01 N·s/m. A 5 m/s wind then pushes with 0.05 N, 16 % of the 0.314 N weight;
holding position needs a tilt of atan(0.05/0.314) = 9.0°, 36 % of the ±25° tilt authority.

`hover_model` is what the MPC uses: the 6-state translational model x = [p, v] about hover with
inputs [φ, θ, T − m g], the lags ignored (commands taken as achieved):
    v̇ = g [θ, −φ, 0] + [0, 0, (T − m g)/m] − (k_d/m) v,
discretized exactly (zero-order hold) at dt. `reduced_model("hover")` is the same model in the
form `policy.model: {reduced: hover}` takes (state names and a `linearize`).
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from pydantic import Field, model_validator

from e2eqp_cli.errors import SpecError, did_you_mean
from e2eqp_cli.plants.base import ContinuousParams, ContinuousPlant, ParamValues, Tensor


class QuadrotorParams(ContinuousParams):
    mass: float = Field(0.032, gt=0, description="vehicle mass m in kg (> 0), 0.032 nominal (Crazyflie 2.1 with battery and mocap markers); randomizable")
    gravity: float = Field(9.81, gt=0, description="gravitational acceleration g in m/s^2 (> 0), 9.81 nominal")
    drag_coefficient: float = Field(0.01, ge=0, description="linear drag k_d in N·s/m (>= 0), 0.01 nominal: 0.05 N at 5 m/s relative wind; randomizable")
    attitude_time_constant: float = Field(0.05, gt=0, description="time constant tau_att of roll/pitch tracking in s (> 0), 0.05 nominal; randomizable")
    thrust_time_constant: float = Field(0.03, gt=0, description="time constant tau_T of thrust tracking in s (> 0), 0.03 nominal; randomizable")
    max_tilt: float = Field(math.radians(25.0), gt=0, lt=math.pi / 2, description="roll/pitch command limit in rad (0 < . < pi/2), 0.4363 (25 deg) nominal")
    thrust_max: float = Field(0.6, gt=0, description="collective thrust limit in N (> weight), 0.6 nominal (1.9 x weight); the lower limit is 0")
    dt: float = Field(1.0 / 45.0, gt=0, description="control period in s (> 0), 1/45 nominal (45 Hz MPC)")

    @model_validator(mode="after")
    def _consistent(self):
        weight = self.mass * self.gravity
        if self.thrust_max <= weight:
            raise ValueError(f"thrust_max = {self.thrust_max} N cannot lift the weight mass·gravity = {weight:.4g} N")
        h = self.dt / self.substeps
        tau = min(self.attitude_time_constant, self.thrust_time_constant)
        if h > 2.0 * tau:  # RK4 diverges on ẋ = −x/τ for h/τ > 2.78
            raise ValueError(
                f"substeps = {self.substeps} is too few: the sub-step {h:.3g} s exceeds twice the "
                f"fastest time constant {tau:.3g} s; raise substeps"
            )
        return self


class Quadrotor(ContinuousPlant):
    """Point-mass quadrotor with lagged roll, pitch, thrust; wind drag; y = position."""

    name = "quadrotor"
    Params = QuadrotorParams
    state_names = ("px", "py", "pz", "vx", "vy", "vz", "roll", "pitch", "thrust")
    input_names = ("roll_cmd", "pitch_cmd", "thrust_cmd")
    disturbance_names = ("wind_x", "wind_y", "wind_z")
    units: ClassVar[dict[str, str]] = {
        "px": "m", "py": "m", "pz": "m", "vx": "m/s", "vy": "m/s", "vz": "m/s", "roll": "rad", "pitch": "rad",
        "thrust": "N", "roll_cmd": "rad", "pitch_cmd": "rad", "thrust_cmd": "N", "wind_x": "m/s", "wind_y": "m/s",
        "wind_z": "m/s",
    }
    output_names = ("px", "py", "pz")
    randomizable: ClassVar[tuple[str, ...]] = ("mass", "drag_coefficient", "attitude_time_constant", "thrust_time_constant")

    def _xdot(self, x: Tensor, u: Tensor, w: Tensor, P: ParamValues) -> Tensor:
        m, kd = P["mass"], P["drag_coefficient"]
        v = x[:, 3:6]
        roll, pitch, T = x[:, 6], x[:, 7], x[:, 8]
        cr = torch.cos(roll)
        e_T = torch.stack((torch.sin(pitch) * cr, -torch.sin(roll), torch.cos(pitch) * cr), 1)
        acc = (T / m)[:, None] * e_T - (kd / m)[:, None] * (v - w)
        acc = acc - torch.tensor([0.0, 0.0, self.params.gravity], dtype=x.dtype, device=x.device)
        tau_a, tau_t = P["attitude_time_constant"], P["thrust_time_constant"]
        lag = torch.stack(((u[:, 0] - roll) / tau_a, (u[:, 1] - pitch) / tau_a, (u[:, 2] - T) / tau_t), 1)
        return torch.cat((v, acc, lag), 1)

    def output(self, x: Tensor) -> Tensor:
        self._check_x(x)
        return x[:, :3]

    def hover_thrust(self) -> float:
        """Nominal weight m g in N."""
        return self.params.mass * self.params.gravity

    def input_bounds(self):
        P = self.params
        lo = torch.tensor([-P.max_tilt, -P.max_tilt, 0.0], dtype=torch.float64)
        hi = torch.tensor([P.max_tilt, P.max_tilt, P.thrust_max], dtype=torch.float64)
        return lo, hi

    def operating_points(self):
        def hover():
            T0 = self.hover_thrust()
            x0 = torch.zeros(9, dtype=torch.float64)
            x0[8] = T0
            return x0, torch.tensor([0.0, 0.0, T0], dtype=torch.float64)

        return {"hover": hover}

    def hover_model(self, p=None, drag: bool = True) -> tuple[Tensor, Tensor]:
        """Discrete 6-state translational model at hover (lags ignored), exact ZOH at dt.

        x = [p (3), v (3)], u = [φ, θ, T − m g] (rad, rad, N):
            ẋ = A_c x + B_c u,  A_c = [[0, I], [0, −(k_d/m) I]] (k_d = 0 if not drag),
            B_c[v_x, θ] = g,  B_c[v_y, φ] = −g,  B_c[v_z, T] = 1/m.
        p: name -> float overriding mass / drag_coefficient. Returns A (6, 6), B (6, 3), float64.
        """
        P = self._resolve_unbatched(p)
        m = float(P["mass"][0])
        kd = float(P["drag_coefficient"][0]) if drag else 0.0
        g = self.params.gravity
        big = torch.zeros(9, 9, dtype=torch.float64)
        big[0:3, 3:6] = torch.eye(3, dtype=torch.float64)
        big[3:6, 3:6] = -(kd / m) * torch.eye(3, dtype=torch.float64)
        big[3, 7] = g
        big[4, 6] = -g
        big[5, 8] = 1.0 / m
        E = torch.linalg.matrix_exp(big * self.dt)
        return E[:6, :6], E[:6, 6:]

    def reduced_model(self, name: str) -> HoverModel:
        """A named reduced model for the MPC: `hover` (the 6-state `hover_model`, drag included)."""
        known = ["hover"]
        if name not in known:
            raise SpecError(
                f"unknown reduced model `{name}` of plant `quadrotor`; known: {', '.join(known)}.{did_you_mean(name, known)}"
            )
        return HoverModel(self)


class HoverModel:
    """`Quadrotor.hover_model` as a reduced model: state names (a subset of the plant's) and
    `linearize(x0, u0) -> (A, B, Bw)`; the model is linear, so the point is ignored."""

    state_names = ("px", "py", "pz", "vx", "vy", "vz")

    def __init__(self, plant: Quadrotor):
        self.plant = plant

    def linearize(self, x0=None, u0=None, p=None) -> tuple[Tensor, Tensor, Tensor]:
        """A (6, 6), B (6, 3) of `hover_model`, Bw (6, 3) the ZOH map of the wind velocity."""
        A, B = self.plant.hover_model(p)
        A0, _ = self.plant.hover_model(p, drag=False)
        # the drag acts on v − w, so the wind's ZOH column is what the drag takes off the v column
        return A, B, (A0 - A)[:, 3:6]
