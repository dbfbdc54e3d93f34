"""One set of contract checks run over every registered plant (float64 unless stated)."""

from __future__ import annotations

import pytest
import torch
from pydantic import ValidationError

from e2eqp_cli.errors import ShapeError, SpecError
from e2eqp_cli.plants import PLANTS, Plant, get_plant_class, make_plant

# Every registered plant must appear here (test_registry_complete); None = default params.
PLANT_CASES: dict[str, dict | None] = {
    "lti": {
        "A": [[1.0, 0.1, 0.0], [0.0, 0.9, 0.2], [0.05, 0.0, 0.8]],
        "B": [[0.0, 0.1], [0.1, 0.0], [0.3, 0.2]],
        "Bw": [[0.01], [0.1], [0.0]],
        "C": [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
        "dt": 0.1,
    },
    "double_integrator": {"damping": 0.3, "input_gain": 1.2},
    "mass_spring_damper": {"force_max": 5.0},
    "cartpole": {"force_max": 20.0},
    "lander": {"ground_contact": False},  # free flight about hover (CoM at z = 0 is under the pad); ground: test_touchdown.py
    "quadrotor": None,
    "pendulum": {"max_torque": 2.0},
}
# Black boxes (differentiable = False: gymnasium, mujoco) have no pure differentiable step; their
# own tests cover them (tests/plants/test_plants_gymnasium.py, test_plants_mujoco.py).
KINDS = sorted(k for k, cls in PLANTS.items() if getattr(cls, "differentiable", True))


def plant_of(kind: str) -> Plant:
    return make_plant(kind, PLANT_CASES[kind])


def sample_xuw(plant: Plant, M: int, scale: float = 0.1, gen_seed: int = 0):
    """Points near the plant's first operating point (or the origin), float64."""
    g = torch.Generator().manual_seed(gen_seed)
    points = plant.operating_points()
    if points:
        x0, u0 = plant.operating_point(sorted(points)[0])
    else:
        x0, u0 = torch.zeros(plant.nx, dtype=torch.float64), torch.zeros(plant.nu, dtype=torch.float64)
    ux = scale * (1.0 + u0.abs())
    x = x0 + scale * torch.randn(M, plant.nx, generator=g, dtype=torch.float64)
    u = u0 + ux * torch.randn(M, plant.nu, generator=g, dtype=torch.float64)
    w = scale * torch.randn(M, plant.nw, generator=g, dtype=torch.float64)
    return x, u, w


def test_registry_complete():
    assert set(KINDS) == set(PLANT_CASES)
    for kind, cls in PLANTS.items():
        assert cls.name == kind


def test_unknown_kind_suggests_closest():
    with pytest.raises(SpecError, match=r"unknown plant kind `double_integratr`; known: .*double_integrator.*Did you mean `double_integrator`\?"):
        get_plant_class("double_integratr")
    with pytest.raises(SpecError, match=r"unknown plant kind `zzz`; known: "):
        get_plant_class("zzz")


@pytest.mark.parametrize("kind", KINDS)
def test_params_strict_and_described(kind):
    cls = get_plant_class(kind)
    for fname, info in cls.Params.model_fields.items():
        assert info.description, f"{kind}.{fname} has no description"
    base = PLANT_CASES[kind] or {}
    with pytest.raises(ValidationError, match="bogus_key"):
        cls({**base, "bogus_key": 1.0})
    with pytest.raises(SpecError, match="must be a dict"):
        cls([1, 2])
    plant = cls(cls.Params(**base))  # a Params instance is accepted as is
    assert isinstance(plant.params, cls.Params)
    for name in cls.randomizable:
        assert isinstance(getattr(plant.params, name), float)


@pytest.mark.parametrize("kind", KINDS)
def test_shapes_dtype_names(kind):
    plant = plant_of(kind)
    assert plant.dt > 0
    assert (plant.nx, plant.nu, plant.nw, plant.ny) == tuple(
        len(n) for n in (plant.state_names, plant.input_names, plant.disturbance_names, plant.output_names)
    )
    x, u, w = sample_xuw(plant, 5)
    xn = plant.step(x, u, w)
    assert xn.shape == (5, plant.nx) and xn.dtype == torch.float64
    assert plant.output(x).shape == (5, plant.ny)
    xn32 = plant.step(x.float(), u.float(), w.float())
    assert xn32.dtype == torch.float32
    assert torch.allclose(xn32.double(), xn, rtol=1e-3, atol=1e-3)
    # u and w follow x's dtype even when given in another one
    assert plant.step(x, u.float(), w.float()).dtype == torch.float64
    # a missing w means zero disturbance
    assert torch.equal(plant.step(x, u), plant.step(x, u, torch.zeros(5, plant.nw, dtype=torch.float64)))


@pytest.mark.parametrize("kind", KINDS)
def test_deterministic_and_pure(kind):
    plant = plant_of(kind)
    x, u, w = sample_xuw(plant, 4)
    x_copy = x.clone()
    a = plant.step(x, u, w)
    b = plant_of(kind).step(x, u, w)
    c = plant.step(x, u, w)
    assert torch.equal(a, b) and torch.equal(a, c)
    assert torch.equal(x, x_copy)  # inputs untouched


@pytest.mark.parametrize("kind", KINDS)
def test_batch_of_one_and_batch_consistency(kind):
    plant = plant_of(kind)
    x, u, w = sample_xuw(plant, 3)
    full = plant.step(x, u, w)
    one = plant.step(x[:1], u[:1], w[:1])
    assert one.shape == (1, plant.nx)
    assert torch.allclose(one, full[:1], rtol=1e-12, atol=1e-12)
    assert plant.output(x[:1]).shape == (1, plant.ny)


def _fd_jacobians(plant, x0, u0, eps=1e-6):
    w0 = torch.zeros(plant.nw, dtype=torch.float64)
    f = lambda x, u, w: plant.step(x[None], u[None], w[None])[0]  # noqa: E731
    cols = []
    for which, v in enumerate((x0, u0, w0)):
        J = torch.zeros(plant.nx, v.numel(), dtype=torch.float64)
        for i in range(v.numel()):
            h = eps * max(1.0, abs(float(v[i])))
            args_p = [x0.clone(), u0.clone(), w0.clone()]
            args_m = [x0.clone(), u0.clone(), w0.clone()]
            args_p[which][i] += h
            args_m[which][i] -= h
            J[:, i] = (f(*args_p) - f(*args_m)) / (2 * h)
        cols.append(J)
    return cols


@pytest.mark.parametrize("kind", KINDS)
def test_linearize_matches_central_differences(kind):
    plant = plant_of(kind)
    x, u, _ = sample_xuw(plant, 1, scale=0.2)
    x0, u0 = x[0], u[0]
    A, B, Bw = plant.linearize(x0, u0)
    assert A.shape == (plant.nx, plant.nx) and B.shape == (plant.nx, plant.nu) and Bw.shape == (plant.nx, plant.nw)
    assert A.dtype == B.dtype == Bw.dtype == torch.float64
    for J, Jfd in zip((A, B, Bw), _fd_jacobians(plant, x0, u0)):
        scale = max(1.0, float(J.abs().max())) if J.numel() else 1.0
        assert torch.allclose(J, Jfd, rtol=1e-6, atol=1e-6 * scale)


@pytest.mark.parametrize("kind", KINDS)
def test_p_overrides_per_batch_member(kind):
    plant = plant_of(kind)
    base = plant.params.model_dump()
    x, u, w = sample_xuw(plant, 2)
    x = x[:1].expand(2, -1)
    u, w = u[:1].expand(2, -1), w[:1].expand(2, -1)
    for name in plant.randomizable:
        nominal = getattr(plant.params, name)
        changed = nominal * 1.3 if nominal != 0 else 0.2
        other = type(plant)({**base, name: changed})
        ref = other.step(x[:1], u[:1], w[:1])
        got = plant.step(x, u, w, p={name: torch.tensor([changed, nominal], dtype=torch.float64)})
        assert torch.allclose(got[0], ref[0], rtol=1e-12, atol=1e-12), name
        assert torch.allclose(got[1], plant.step(x[:1], u[:1], w[:1])[0], rtol=1e-12, atol=1e-12), name
        assert not torch.allclose(got[0], got[1]), f"{kind}: {name} has no effect on one step"
        # a scalar broadcasts; linearize accepts floats
        assert torch.allclose(plant.step(x, u, w, p={name: changed})[0], ref[0], rtol=1e-12, atol=1e-12)
        A1 = plant.linearize(x[0], u[0], p={name: changed})[0]
        assert torch.allclose(A1, other.linearize(x[0], u[0])[0], rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("kind", KINDS)
def test_step_gradcheck(kind):
    plant = plant_of(kind)
    x, u, w = sample_xuw(plant, 2)
    names = plant.randomizable
    pv = [torch.full((2,), float(getattr(plant.params, n)), dtype=torch.float64) for n in names]
    args = [t.clone().requires_grad_(True) for t in (x, u, w, *pv)]

    def f(x, u, w, *pv):
        return plant.step(x, u, w, p=dict(zip(names, pv)))

    assert torch.autograd.gradcheck(f, tuple(args), eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("kind", KINDS)
def test_operating_points_are_equilibria(kind):
    plant = plant_of(kind)
    points = plant.operating_points()
    assert points, f"{kind} names no operating point"
    for name in points:
        x0, u0 = plant.operating_point(name)
        assert x0.shape == (plant.nx,) and u0.shape == (plant.nu,) and x0.dtype == torch.float64
        xn = plant.step(x0[None], u0[None])[0]
        assert torch.allclose(xn, x0, atol=1e-12), (kind, name)
        bounds = plant.input_bounds()
        if bounds is not None:
            lo, hi = bounds
            assert lo.shape == hi.shape == (plant.nu,) and bool((lo < hi).all())
            assert bool(((lo <= u0) & (u0 <= hi)).all()), (kind, name)
    with pytest.raises(SpecError, match=rf"unknown operating point `nowhere` for plant `{kind}`; known: "):
        plant.operating_point("nowhere")


@pytest.mark.parametrize("kind", KINDS)
def test_energy_defined_or_not_implemented(kind):
    plant = plant_of(kind)
    x, _, _ = sample_xuw(plant, 3)
    try:
        E = plant.energy(x)
    except NotImplementedError as e:
        assert kind in str(e)
    else:
        assert E.shape == (3,)


@pytest.mark.parametrize("kind", KINDS)
def test_shape_and_override_errors(kind):
    plant = plant_of(kind)
    x, u, w = sample_xuw(plant, 3)
    with pytest.raises(ShapeError, match=rf"x: expected shape \(M, {plant.nx}\)"):
        plant.step(x[0], u, w)
    with pytest.raises(ShapeError, match=rf"u: expected shape \(3, {plant.nu}\)"):
        plant.step(x, u[:2], w)
    with pytest.raises(ShapeError, match=rf"w: expected shape \(3, {plant.nw}\)"):
        plant.step(x, u, torch.zeros(3, plant.nw + 1, dtype=torch.float64))
    with pytest.raises(ShapeError, match=rf"x0: expected shape \({plant.nx},\)"):
        plant.linearize(x, u[0])
    with pytest.raises(SpecError, match="is not a randomizable parameter"):
        plant.step(x, u, w, p={"no_such_param": torch.ones(3)})
    if plant.randomizable:
        name = plant.randomizable[0]
        with pytest.raises(SpecError, match=rf"Did you mean `{name}`"):
            plant.step(x, u, w, p={name + "x": torch.ones(3)})
        with pytest.raises(ShapeError, match=rf"p\['{name}'\]: expected shape \(3,\)"):
            plant.step(x, u, w, p={name: torch.ones(2, dtype=torch.float64)})
        with pytest.raises(ShapeError, match="must be a scalar"):
            plant.linearize(x[0], u[0], p={name: torch.ones(2)})
