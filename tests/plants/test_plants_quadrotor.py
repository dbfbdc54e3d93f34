"""Quadrotor: hover fixed point, wind direction and strength, sign conventions, hover model."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from pydantic import ValidationError
from scipy.linalg import expm

from e2eqp_cli.plants import make_plant

F64 = torch.float64


def _hover(plant, M=1):
    x0, u0 = plant.operating_point("hover")
    return x0.expand(M, -1).clone(), u0.expand(M, -1).clone()


def test_hover_is_a_fixed_point():
    plant = make_plant("quadrotor")
    x, u = _hover(plant)
    assert math.isclose(float(u[0, 2]), 0.032 * 9.81)
    x1 = x
    for _ in range(45):
        x1 = plant.step(x1, u, torch.zeros(1, 3, dtype=F64))
    assert torch.allclose(x1, x, atol=1e-14)


@pytest.mark.parametrize("wind, axis, sign", [([5.0, 0.0, 0.0], 0, 1.0), ([0.0, -5.0, 0.0], 1, -1.0), ([-3.0, 0.0, 0.0], 0, -1.0)])
def test_wind_pushes_downwind(wind, axis, sign):
    plant = make_plant("quadrotor")
    x, u = _hover(plant)
    w = torch.tensor([wind], dtype=F64)
    for _ in range(45):  # 1 s at hover commands
        x = plant.step(x, u, w)
    assert sign * float(x[0, axis]) > 0.05 and sign * float(x[0, 3 + axis]) > 0.2
    other = 1 - axis
    assert abs(float(x[0, other])) < 1e-12 and abs(float(x[0, 2])) < 1e-12
    # the drift velocity approaches the wind (time constant m / k_d = 3.2 s)
    for _ in range(45 * 30):
        x = plant.step(x, u, w)
    assert math.isclose(float(x[0, 3 + axis]), wind[axis], rel_tol=1e-3)


def test_vehicle_can_hold_position_against_5mps_wind():
    plant = make_plant("quadrotor")
    P = plant.params
    drag = P.drag_coefficient * 5.0
    weight = P.mass * P.gravity
    pitch = -math.atan2(drag, weight)  # lean into a +x wind
    assert 0.2 < abs(pitch) / P.max_tilt < 0.6  # a sizeable, feasible fraction of the tilt authority
    T = math.hypot(drag, weight)
    assert T < P.thrust_max
    x = torch.zeros(1, 9, dtype=F64)
    x[0, 7], x[0, 8] = pitch, T
    u = torch.tensor([[0.0, pitch, T]], dtype=F64)
    w = torch.tensor([[5.0, 0.0, 0.0]], dtype=F64)
    assert torch.allclose(plant.step(x, u, w), x, atol=1e-14)


def test_sign_conventions_and_lag():
    plant = make_plant("quadrotor")
    x, u = _hover(plant)
    T0 = plant.hover_thrust()
    x_p = x.clone()
    x_p[0, 7] = 0.1  # positive pitch
    a = plant.xdot(x_p, u)[0, 3:6]
    assert float(a[0]) > 0 and abs(float(a[1])) < 1e-15
    x_r = x.clone()
    x_r[0, 6] = 0.1  # positive roll
    a = plant.xdot(x_r, u)[0, 3:6]
    assert float(a[1]) < 0 and abs(float(a[0])) < 1e-15
    # the commanded roll is reached through a first-order lag: φ(dt) = φ_c (1 − e^{−dt/τ})
    u_r = u.clone()
    u_r[0, 0] = 0.2
    x1 = plant.step(x, u_r)
    tau = plant.params.attitude_time_constant
    assert math.isclose(float(x1[0, 6]), 0.2 * (1 - math.exp(-plant.dt / tau)), rel_tol=1e-5)
    u_t = u.clone()
    u_t[0, 2] = 1.5 * T0
    x1 = plant.step(x, u_t)
    tau_t = plant.params.thrust_time_constant
    assert math.isclose(float(x1[0, 8]) - T0, 0.5 * T0 * (1 - math.exp(-plant.dt / tau_t)), rel_tol=1e-5)
    assert float(x1[0, 5]) > 0  # more thrust climbs


def test_hover_model_matches_continuous_jacobian_and_zoh():
    plant = make_plant("quadrotor")
    x0, u0 = plant.operating_point("hover")
    # continuous Jacobian of the translational rows wrt [p, v] and the achieved [roll, pitch, T]
    J = torch.autograd.functional.jacobian(lambda x: plant.xdot(x[None], u0[None])[0], x0)
    Ac, Bc = J[:6, :6].numpy(), J[:6, 6:9].numpy()
    P = plant.params
    assert np.isclose(Bc[3, 1], P.gravity) and np.isclose(Bc[4, 0], -P.gravity) and np.isclose(Bc[5, 2], 1 / P.mass)
    big = expm(np.block([[Ac, Bc], [np.zeros((3, 9))]]) * plant.dt)
    A, B = plant.hover_model()
    assert A.shape == (6, 6) and B.shape == (6, 3) and A.dtype == F64
    assert np.allclose(A.numpy(), big[:6, :6], atol=1e-13) and np.allclose(B.numpy(), big[:6, 6:], atol=1e-13)
    A0, B0 = plant.hover_model(drag=False)
    assert np.allclose(A0[:3, 3:].numpy(), plant.dt * np.eye(3)) and np.allclose(A0[3:, 3:].numpy(), np.eye(3))
    A2, B2 = plant.hover_model(p={"mass": 0.064})
    assert math.isclose(float(B2[5, 2]), float(B[5, 2]) / 2, rel_tol=2e-3)


def test_output_and_bounds():
    plant = make_plant("quadrotor")
    x = torch.randn(4, 9, dtype=F64)
    assert torch.equal(plant.output(x), x[:, :3])
    lo, hi = plant.input_bounds()
    t = math.radians(25.0)
    assert np.allclose(lo.numpy(), [-t, -t, 0.0]) and np.allclose(hi.numpy(), [t, t, 0.6])
    assert math.isclose(plant.dt, 1 / 45)


@pytest.mark.parametrize(
    "override, message",
    [
        ({"mass": -0.03}, r"mass\n.*greater than 0"),
        ({"dt": 0.0}, r"dt\n.*greater than 0"),
        ({"drag_coefficient": -0.01}, r"drag_coefficient\n.*greater than or equal to 0"),
        ({"attitude_time_constant": 0.0}, r"attitude_time_constant\n.*greater than 0"),
        ({"max_tilt": 2.0}, r"max_tilt\n.*less than 1.57"),
        ({"thrust_max": 0.2}, r"thrust_max = 0.2 N cannot lift the weight"),
        ({"thrust_time_constant": 0.001, "substeps": 2}, r"substeps = 2 is too few"),
    ],
)
def test_validation_messages(override, message):
    with pytest.raises(ValidationError, match=message):
        make_plant("quadrotor", override)
