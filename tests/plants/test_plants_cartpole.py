"""Cart-pole against gymnasium's CartPole equations, energy conservation, upright instability."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from e2eqp_cli.plants import make_plant

gym = pytest.importorskip("gymnasium")

MC, MP, L, G = 1.0, 0.2, 0.5, 9.81


def _gym_env(force: float, tau: float):
    """Gymnasium's rod cart-pole set up so that its equations are the point-mass ones."""
    env = gym.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    env.gravity, env.masscart = G, MC
    env.masspole = 4.0 / 3.0 * MP  # only enters as masspole·length = m_p l in the θ̈ denominator
    env.length = 0.75 * L  # gymnasium's (4/3)·length is the point mass's l
    env.polemass_length = MP * L
    env.total_mass = MC + MP
    env.force_mag, env.tau, env.kinematics_integrator = force, tau, "euler"
    return env


def _to_gym(x):
    p, pd, th, thd = x
    return np.array([p, pd, math.pi - th, -thd], dtype=np.float64)


STATES = [
    [0.0, 0.0, math.pi - 0.1, 0.0],
    [0.3, -1.2, math.pi + 0.05, 0.8],
    [-0.5, 0.4, 2.5, -2.0],
    [0.0, 2.0, 0.7, 3.0],  # far from upright: gymnasium's equations hold everywhere
    [1.0, 0.0, 0.0, -1.0],
]


@pytest.mark.parametrize("x", STATES)
@pytest.mark.parametrize("action", [0, 1])
def test_accelerations_and_euler_step_match_gymnasium(x, action):
    plant = make_plant("cartpole", {"cart_mass": MC, "pole_mass": MP, "pole_length": L, "gravity": G})
    force = 7.5
    u = force if action == 1 else -force
    xt = torch.tensor([x], dtype=torch.float64)
    xdot = plant.xdot(xt, torch.tensor([[u]], dtype=torch.float64))[0].numpy()

    # tau = 1: the Euler update returns the accelerations themselves
    env = _gym_env(force, 1.0)
    s0 = _to_gym(x)
    env.state = s0.copy()
    env.steps_beyond_terminated = None
    env.step(action)
    s1 = np.asarray(env.state)
    pdd_gym, thdd_gym = s1[1] - s0[1], s1[3] - s0[3]
    assert np.isclose(xdot[1], pdd_gym, rtol=1e-12, atol=1e-12)
    assert np.isclose(xdot[3], -thdd_gym, rtol=1e-12, atol=1e-12)  # θ_g = π − θ

    # and one Euler step at a realistic tau, mapped back to our coordinates
    tau = 0.02
    env = _gym_env(force, tau)
    env.state = s0.copy()
    env.steps_beyond_terminated = None
    env.step(action)
    s1 = np.asarray(env.state)
    ours = np.asarray(x) + tau * xdot
    assert np.allclose(_to_gym(ours), s1, rtol=1e-12, atol=1e-12)


def test_energy_conserved_without_input():
    plant = make_plant("cartpole", {"dt": 0.01, "substeps": 4})
    x = torch.tensor([[0.0, 0.5, 2.0, 1.0], [0.2, -1.0, math.pi - 0.3, 0.0]], dtype=torch.float64)
    E0 = plant.energy(x)
    u = torch.zeros(2, 1, dtype=torch.float64)
    for _ in range(300):  # 3 s of large swings
        x = plant.step(x, u)
    drift = (plant.energy(x) - E0).abs() / E0.abs()
    assert float(drift.max()) < 1e-8


def test_force_does_work_on_the_cart():
    """dE/dt = ṗ·u: the only non-conservative force is the input on the cart."""
    plant = make_plant("cartpole")
    x = torch.tensor([[0.1, 0.7, 1.0, -0.4]], dtype=torch.float64, requires_grad=True)
    u = torch.tensor([[3.0]], dtype=torch.float64)
    (dE,) = torch.autograd.grad(plant.energy(x).sum(), x)
    power = float((dE * plant.xdot(x, u)).sum().detach())
    assert math.isclose(power, 0.7 * 3.0, rel_tol=1e-12)


def test_upright_unstable_down_stable_eigenvalues():
    plant = make_plant("cartpole")
    lam = math.sqrt(G * (MC + MP) / (MC * L))  # continuous unstable pole of the upright linearization
    A, B, _ = plant.linearize(*plant.operating_point("upright"))
    rho = float(torch.linalg.eigvals(A).abs().max())
    assert math.isclose(rho, math.exp(lam * plant.dt), rel_tol=1e-6)
    assert float(B[1, 0]) > 0  # a push accelerates the cart to the right
    A_down, _, _ = plant.linearize(*plant.operating_point("down"))
    assert float(torch.linalg.eigvals(A_down).abs().max()) <= 1.0 + 1e-9


def test_defaults_and_bounds():
    plant = make_plant("cartpole")
    assert (plant.params.cart_mass, plant.params.pole_mass, plant.params.pole_length, plant.dt) == (1.0, 0.2, 0.5, 0.05)
    assert plant.input_bounds() is None
    lo, hi = make_plant("cartpole", {"force_max": 10.0}).input_bounds()
    assert float(lo[0]) == -10.0 and float(hi[0]) == 10.0


@pytest.mark.parametrize(
    "override, message",
    [
        ({"cart_mass": -1.0}, r"cart_mass\n.*greater than 0"),
        ({"pole_mass": 0.0}, r"pole_mass\n.*greater than 0"),
        ({"pole_length": 0.0}, r"pole_length\n.*greater than 0"),
        ({"dt": 0.0}, r"dt\n.*greater than 0"),
        ({"force_max": 0.0}, r"force_max\n.*greater than 0"),
        ({"gravity": -9.81}, r"gravity\n.*greater than or equal to 0"),
    ],
)
def test_validation_messages(override, message):
    with pytest.raises(ValidationError, match=message):
        make_plant("cartpole", override)
