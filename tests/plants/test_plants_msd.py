"""Mass-spring-damper: energy conservation, static equilibrium of the hardening spring, validators."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pydantic import ValidationError
from scipy.linalg import expm
from scipy.optimize import brentq

from e2eqp_cli.plants import make_plant


def test_energy_conserved_without_damping():
    plant = make_plant("mass_spring_damper", {"damping": 0.0, "cubic_stiffness": 2.0, "substeps": 20})
    x = torch.tensor([[1.0, 0.0], [0.3, -1.0]], dtype=torch.float64)
    E0 = plant.energy(x)
    u = torch.zeros(2, 1, dtype=torch.float64)
    for _ in range(100):  # 10 s, about 3 periods at the large amplitude
        x = plant.step(x, u)
    assert torch.allclose(plant.energy(x), E0, rtol=1e-7)


def test_damping_dissipates_energy():
    plant = make_plant("mass_spring_damper")
    x = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    E = [float(plant.energy(x))]
    for _ in range(20):
        x = plant.step(x, torch.zeros(1, 1))
        E.append(float(plant.energy(x)))
    assert all(b < a for a, b in zip(E, E[1:]))


def test_constant_force_settles_at_hardening_spring_equilibrium():
    params = {"mass": 2.0, "stiffness": 3.0, "cubic_stiffness": 1.5, "damping": 4.0}
    plant = make_plant("mass_spring_damper", params)
    F = 6.0
    x_star = brentq(lambda s: 3.0 * s + 1.5 * s**3 - F, 0.0, 10.0)
    x = torch.zeros(1, 2, dtype=torch.float64)
    u = torch.full((1, 1), F, dtype=torch.float64)
    for _ in range(600):
        x = plant.step(x, u)
    assert abs(float(plant.output(x)[0, 0]) - x_star) < 1e-8 and abs(float(x[0, 1])) < 1e-8
    # the force disturbance enters exactly like the input force
    assert torch.allclose(plant.step(x, u), plant.step(x, torch.zeros(1, 1), u))


def test_linearization_at_origin_is_the_linear_oscillator():
    m, k, c, dt = 1.5, 2.0, 0.3, 0.1
    plant = make_plant("mass_spring_damper", {"mass": m, "stiffness": k, "damping": c, "dt": dt, "substeps": 10})
    A, B, Bw = plant.linearize(torch.zeros(2), torch.zeros(1))
    Ac = np.array([[0.0, 1.0], [-k / m, -c / m]])
    Bc = np.array([[0.0], [1.0 / m]])
    big = expm(np.block([[Ac, Bc], [np.zeros((1, 3))]]) * dt)
    assert np.allclose(A.numpy(), big[:2, :2], atol=1e-9)
    assert np.allclose(B.numpy(), big[:2, 2:], atol=1e-9)
    assert torch.equal(B, Bw)
    assert plant.ny == 1 and plant.input_bounds() is None


@pytest.mark.parametrize(
    "override, message",
    [
        ({"mass": 0.0}, r"mass\n.*greater than 0"),
        ({"damping": -1.0}, r"damping\n.*greater than or equal to 0"),
        ({"cubic_stiffness": -1.0}, r"cubic_stiffness\n.*greater than or equal to 0"),
        ({"dt": 0.0}, r"dt\n.*greater than 0"),
        ({"substeps": 0}, r"substeps\n.*greater than or equal to 1"),
        ({"force_max": -2.0}, r"force_max\n.*greater than 0"),
        ({"stiffness": 1e4, "substeps": 1}, r"substeps = 1 is too few"),
    ],
)
def test_validation_messages(override, message):
    with pytest.raises(ValidationError, match=message):
        make_plant("mass_spring_damper", override)
