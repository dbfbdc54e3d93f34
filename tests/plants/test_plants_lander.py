"""Lander with slosh: Lagrangian reference (sympy), energy, damping formula, rigid reduction."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from pydantic import ValidationError
from scipy.linalg import expm

from e2eqp_cli.errors import ShapeError
from e2eqp_cli.plants import make_plant

F64 = torch.float64


def _random_states(M, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(M, 8, generator=g, dtype=F64)
    x[:, 2:4] *= 0.8  # angles
    u = torch.stack((2000.0 + 3000.0 * torch.rand(M, generator=g, dtype=F64), 0.2 * torch.randn(M, generator=g, dtype=F64)), 1)
    w = 100.0 * torch.randn(M, 2, generator=g, dtype=F64)
    return x, u, w


def test_equations_match_sympy_lagrangian():
    sp = pytest.importorskip("sympy")
    t = sp.symbols("t")
    m1, J, mf, l1, l2, l3, g, c = sp.symbols("m1 J mf l1 l2 l3 g c", positive=True)
    F, d, wy, wz = sp.symbols("F delta w_y w_z")
    q = [sp.Function(n)(t) for n in ("y", "z", "phi", "psi")]
    y, z, phi, psi = q
    qd = [sp.diff(v, t) for v in q]
    rf = sp.Matrix([y - l2 * sp.sin(phi) - l3 * sp.sin(psi), z - l2 * sp.cos(phi) - l3 * sp.cos(psi)])
    rT = sp.Matrix([y - l1 * sp.sin(phi), z - l1 * sp.cos(phi)])
    vf = rf.diff(t)
    T = sp.Rational(1, 2) * (m1 * (qd[0] ** 2 + qd[1] ** 2) + J * qd[2] ** 2 + mf * (vf.T * vf)[0])
    V = g * (m1 * z + mf * rf[1])
    L = T - V
    thrust = sp.Matrix([F * sp.sin(phi + d), F * sp.cos(phi + d)])
    D = sp.Rational(1, 2) * c * (qd[3] - qd[2]) ** 2  # Rayleigh dissipation of the hinge damper
    eqs = []
    for i, qi in enumerate(q):
        Qi = (thrust.T * rT.diff(qi))[0] - sp.diff(D, qd[i]) + (wy if i == 0 else wz if i == 1 else 0)
        eqs.append(sp.diff(sp.diff(L, qd[i]), t) - sp.diff(L, qi) - Qi)
    qdd = [sp.diff(v, t, 2) for v in q]
    Msym = sp.Matrix([[sp.diff(e, a) for a in qdd] for e in eqs])
    rest = sp.Matrix([e.subs({a: 0 for a in qdd}) for e in eqs])
    syms = sp.symbols("Y Z PHI PSI YD ZD PHID PSID")
    subs = {**{qd[i]: syms[4 + i] for i in range(4)}, **{q[i]: syms[i] for i in range(4)}}
    Mf = sp.lambdify((*syms, m1, J, mf, l1, l2, l3, g, c, F, d, wy, wz), Msym.subs(subs), "numpy")
    rf_ = sp.lambdify((*syms, m1, J, mf, l1, l2, l3, g, c, F, d, wy, wz), rest.subs(subs), "numpy")

    plant = make_plant("lander")
    P = plant.params
    x, u, w = _random_states(6)
    xdot = plant.xdot(x, u, w).numpy()
    cdamp = 2 * P.slosh_damping_ratio * P.slosh_mass * P.slosh_length**2 * math.sqrt(P.gravity / P.slosh_length)
    for k in range(x.shape[0]):
        args = (*x[k].tolist(), P.dry_mass, P.inertia, P.slosh_mass, P.thrust_arm, P.slosh_hinge, P.slosh_length,
                P.gravity, cdamp, *u[k].tolist(), *w[k].tolist())
        ref = np.linalg.solve(np.asarray(Mf(*args), float), -np.asarray(rf_(*args), float).ravel())
        assert np.allclose(xdot[k, 4:], ref, rtol=1e-10, atol=1e-10)
        assert np.allclose(xdot[k, :4], x[k, 4:].numpy())


@pytest.mark.parametrize("gravity", [0.0, 1.62])
def test_energy_conserved_without_thrust_and_damping(gravity):
    plant = make_plant("lander", {"gravity": gravity, "slosh_damping_ratio": 0.0, "dt": 0.05, "substeps": 5, "ground_contact": False})
    x, _, _ = _random_states(3, seed=1)
    E0 = plant.energy(x)
    u = torch.zeros(3, 2, dtype=F64)
    for _ in range(100):  # 5 s
        x = plant.step(x, u)
    scale = E0.abs().max()
    assert float((plant.energy(x) - E0).abs().max() / scale) < 1e-9


def test_hinge_damping_dissipates():
    """Unpowered fall: the hinge damper is the only non-conservative force, so E decreases."""
    x = torch.tensor([[0.0, 0.0, 0.1, 0.5, 0.3, 0.0, 0.0, -0.4]], dtype=F64)
    plant = make_plant("lander", {"slosh_damping_ratio": 0.2, "ground_contact": False})
    u = torch.zeros(1, 2, dtype=F64)
    E = [float(plant.energy(x))]
    for _ in range(30):
        x = plant.step(x, u)
        E.append(float(plant.energy(x)))
    assert all(b < a + 1e-9 for a, b in zip(E, E[1:])) and E[-1] < E[0] - 1.0


def test_damping_ratio_formula_on_a_fixed_body():
    """With a near-immovable body at hover the slosh is ψ̈ + 2ζω ψ̇ + ω²ψ = 0 with ω = √(g/l₃)."""
    zeta, l3, g = 0.1, 0.5, 1.62
    big = 1e12
    params = {"dry_mass": big, "inertia": big, "slosh_length": l3, "slosh_damping_ratio": zeta,
              "thrust_max": 1e14, "thrust_min": 1.0, "dt": 0.05, "substeps": 4, "ground_contact": False}
    plant = make_plant("lander", params)
    x0, u0 = plant.operating_point("hover")
    psi0 = 1e-3
    x = x0.clone()[None]
    x[0, 3] = psi0
    omega = math.sqrt(g / l3)
    wd = omega * math.sqrt(1 - zeta**2)
    for k in range(1, 81):
        x = plant.step(x, u0[None])
        tk = k * plant.dt
        ref = psi0 * math.exp(-zeta * omega * tk) * (math.cos(wd * tk) + zeta * omega / wd * math.sin(wd * tk))
        assert abs(float(x[0, 3]) - ref) < 1e-6 * psi0


def test_vanishing_slosh_mass_reduces_to_rigid_body():
    plant = make_plant("lander", {"slosh_mass": 1e-9, "thrust_min": 100.0, "ground_contact": False})
    g = torch.Generator().manual_seed(3)
    M = 4
    x = torch.zeros(M, 8, dtype=F64)
    x[:, [0, 1, 2, 4, 5, 6]] = 0.3 * torch.randn(M, 6, generator=g, dtype=F64)
    x[:, 3] = 0.5 * torch.randn(M, generator=g, dtype=F64)  # the massless pendulum can do anything
    xr = x[:, [0, 1, 2, 4, 5, 6]].clone()
    for k in range(50):
        u = torch.stack((1620.0 + 300.0 * torch.sin(torch.full((M,), 0.3 * k, dtype=F64)),
                         0.1 * torch.cos(torch.full((M,), 0.2 * k, dtype=F64))), 1)
        w = torch.full((M, 2), 20.0, dtype=F64)
        x = plant.step(x, u, w)
        xr = plant.rigid_step(xr, u, w)
    assert torch.allclose(plant.output(x), xr, rtol=1e-7, atol=1e-7)


def test_rigid_model_is_zoh_of_the_rigid_linearization():
    plant = make_plant("lander")
    P = plant.params
    m = P.dry_mass + P.slosh_mass
    F0 = m * P.gravity
    Ac = np.zeros((6, 6))
    Ac[0:3, 3:6] = np.eye(3)
    Ac[3, 2] = F0 / m  # tilt toward +y accelerates toward +y
    Bc = np.zeros((6, 2))
    Bc[3, 1] = F0 / m
    Bc[4, 0] = 1.0 / m
    Bc[5, 1] = -F0 * P.thrust_arm / P.inertia
    big = expm(np.block([[Ac, Bc], [np.zeros((2, 8))]]) * plant.dt)
    A, B = plant.rigid_model()
    assert A.shape == (6, 6) and B.shape == (6, 2) and A.dtype == F64
    assert np.allclose(A.numpy(), big[:6, :6], atol=1e-12)
    assert np.allclose(B.numpy(), big[:6, 6:], atol=1e-12)
    # per-rollout parameters change the model; the slosh parameters other than the mass do not
    A2, B2 = plant.rigid_model(p={"inertia": 3000.0, "slosh_length": 2.0})
    assert torch.allclose(B2[5, 1], B[5, 1] / 2) and torch.allclose(A2, A)
    with pytest.raises(ShapeError, match=r"xr: expected shape \(M, 6\)"):
        plant.rigid_step(torch.zeros(2, 8), torch.zeros(2, 2))


def test_signs_of_pitch_and_gimbal():
    plant = make_plant("lander")
    x0, u0 = plant.operating_point("hover")
    x = x0[None].clone()
    x[0, 2] = 0.1
    xd = plant.xdot(x, u0[None])[0]
    assert float(xd[4]) > 0  # positive pitch accelerates +y
    u = u0[None].clone()
    u[0, 1] = 0.05
    xd = plant.xdot(x0[None], u)[0]
    assert float(xd[6]) < 0 and float(xd[4]) > 0  # positive gimbal: push +y, nose toward −y
    A, B, Bw = plant.linearize(x0, u0)
    assert float(B[4, 0]) == 0.0 and float(B[5, 0]) > 0  # thrust only lifts at hover
    assert plant.output(x).shape == (1, 6)
    lo, hi = plant.input_bounds()
    assert lo.tolist() == [800.0, -math.radians(10)] and hi.tolist() == [8000.0, math.radians(10)]
    assert math.isclose(float(u0[0]), 2000.0 * 1.62)


@pytest.mark.parametrize(
    "override, message",
    [
        ({"slosh_mass": -10.0}, r"slosh_mass\n.*greater than 0"),
        ({"dry_mass": 0.0}, r"dry_mass\n.*greater than 0"),
        ({"inertia": -1.0}, r"inertia\n.*greater than 0"),
        ({"slosh_length": 0.0}, r"slosh_length\n.*greater than 0"),
        ({"slosh_damping_ratio": -0.01}, r"slosh_damping_ratio\n.*greater than or equal to 0"),
        ({"dt": 0.0}, r"dt\n.*greater than 0"),
        ({"dt": -0.1}, r"dt\n.*greater than 0"),
        ({"gimbal_max": 2.0}, r"gimbal_max\n.*less than 1.57"),
        ({"thrust_min": 9000.0}, r"thrust_min = 9000.0 N must be below thrust_max = 8000.0 N"),
        ({"thrust_max": 3000.0}, r"hover thrust \(dry_mass \+ slosh_mass\)·gravity = 3240 N must lie within"),
    ],
)
def test_validation_messages(override, message):
    with pytest.raises(ValidationError, match=message):
        make_plant("lander", override)
