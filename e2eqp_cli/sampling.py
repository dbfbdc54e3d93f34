"""Seeded sampling of rollout batches: plant parameters, initial states, disturbance sequences and
measurement noise. A batch is a grid of n_plants × n_rollouts flattened plant-major (rollout b
belongs to plant b // n_rollouts), so that the nested risk ρ_p(ρ_w(J)) is a reshape away."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from e2eqp_cli.config.types import Distribution
from e2eqp_cli.errors import SpecError, did_you_mean


@dataclass
class Batch:
    """One batch of rollouts. Shapes: x0 (B, nx); p name -> (B,); w (T, B, nw); v (T, B, ny) unit
    normal measurement noise (scaled by the estimator); omega (B,) for a sinusoid bank."""

    x0: torch.Tensor
    p: dict[str, torch.Tensor]
    w: torch.Tensor
    v: torch.Tensor
    n_plants: int
    n_rollouts: int
    omega: torch.Tensor | None = None

    @property
    def size(self) -> int:
        return self.x0.shape[0]


def sample_dist(d: Distribution, n: int, gen: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    """n i.i.d. draws of a scalar distribution (on the CPU, from `gen`)."""
    a = d.args
    if d.kind == "constant":
        return torch.full((n,), a[0], dtype=dtype)
    if d.kind == "uniform":
        return a[0] + (a[1] - a[0]) * torch.rand(n, generator=gen, dtype=dtype)
    if d.kind == "loguniform":
        lo, hi = math.log(a[0]), math.log(a[1])
        return torch.exp(lo + (hi - lo) * torch.rand(n, generator=gen, dtype=dtype))
    if d.kind == "normal":
        return a[0] + a[1] * torch.randn(n, generator=gen, dtype=dtype)
    if d.kind == "choice":
        idx = torch.randint(len(a), (n,), generator=gen)
        return torch.tensor(a, dtype=dtype)[idx]
    raise ValueError(f"unknown distribution kind {d.kind}")


def grid_values(d: Distribution, n: int, dtype=torch.float64) -> torch.Tensor:
    """n evenly spaced points over a distribution's support (the values of a `choice`)."""
    if d.kind == "choice":
        return torch.tensor(sorted(set(d.args)), dtype=dtype)
    lo, hi = d.support
    if d.kind == "constant" or n == 1:
        return torch.tensor([d.center], dtype=dtype)
    return torch.linspace(lo, hi, n, dtype=dtype)


def plant_instances(randomize: dict[str, Distribution], n: int, mode: str, gen: torch.Generator, dtype=torch.float64) -> tuple[dict[str, torch.Tensor], int]:
    """Parameters of the plant instances: `random` draws n; `grid` takes n points per randomized
    parameter and their tensor product (n^d instances)."""
    if not randomize:
        return {}, n
    if mode == "grid":
        axes = [grid_values(d, n, dtype) for d in randomize.values()]
        mesh = torch.meshgrid(*axes, indexing="ij")
        vals = {k: m.reshape(-1) for k, m in zip(randomize, mesh)}
        return vals, next(iter(vals.values())).numel()
    return {k: sample_dist(d, n, gen, dtype) for k, d in randomize.items()}, n


def initial_states(plant, init, n: int, gen: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    """x0 (n, nx): the operating point's state (or zero) plus per-coordinate draws."""
    names = list(plant.state_names)
    if init.operating_point is not None:
        x_op, _ = plant.operating_point(init.operating_point)
        base = torch.as_tensor(x_op, dtype=dtype).reshape(-1)
    else:
        base = torch.zeros(len(names), dtype=dtype)
    x0 = base.repeat(n, 1)
    for name, d in init.states.items():
        if name not in names:
            raise SpecError(
                f"initial_state.states.{name}: `{plant.name}` has no state `{name}`; states: "
                f"{', '.join(names)}.{did_you_mean(name, names)}"
            )
        x0[:, names.index(name)] = sample_dist(d, n, gen, dtype)
    return x0


def disturbances(dist, plant, B: int, n_rollouts: int, T: int, gen: torch.Generator, dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Disturbance sequences w (T, B, nw) and, for a sinusoid bank, the frequency of each rollout
    (the registered kind's sampler, `e2eqp_cli.disturbances`)."""
    from e2eqp_cli.disturbances import sample_disturbance

    return sample_disturbance(dist, plant, B, n_rollouts, T, gen, dtype)


def rollouts_per_plant(spec) -> int:
    """The rollouts of each plant: a disturbance bank fixes them (one per frequency), else train.rollouts."""
    from e2eqp_cli.disturbances import fixed_rollouts

    n = fixed_rollouts(spec.disturbance)
    return spec.train.rollouts if n is None else n


def sample_batch(spec, plant, *, n_plants: int, n_rollouts: int, T: int, gen: torch.Generator,
                 randomize=None, init=None, plant_sampling: str | None = None, dtype=torch.float64,
                 device=None, disturbance=None) -> Batch:
    """Draw a full batch (plant-major grid). `randomize`/`init`/`disturbance` override the spec's
    (evaluation)."""
    if hasattr(plant, "sample_batch"):  # a black box that draws its own batches (gymnasium: reset seeds)
        return plant.sample_batch(spec, n_plants=n_plants, n_rollouts=n_rollouts, T=T, gen=gen, randomize=randomize,
                                  init=init, dtype=dtype, device=device)
    randomize = spec.plant.randomize if randomize is None else randomize
    init = spec.initial_state if init is None else init
    mode = plant_sampling or spec.plant.sampling
    pvals, n_plants = plant_instances(randomize, n_plants, mode, gen, dtype)
    B = n_plants * n_rollouts
    p = {k: v.repeat_interleave(n_rollouts) for k, v in pvals.items()}
    if getattr(init, "common", False):  # rollout b has the initial state b mod n_rollouts
        x0 = initial_states(plant, init, n_rollouts, gen, dtype).repeat(n_plants, 1)
    else:
        x0 = initial_states(plant, init, B, gen, dtype)
    w, omega = disturbances(spec.disturbance if disturbance is None else disturbance, plant, B, n_rollouts, T, gen, dtype)
    v = torch.randn(T, B, plant.ny, generator=gen, dtype=dtype)
    to = (lambda t: t.to(device)) if device is not None else (lambda t: t)
    return Batch(
        x0=to(x0), p={k: to(t) for k, t in p.items()}, w=to(w), v=to(v),
        n_plants=n_plants, n_rollouts=n_rollouts, omega=None if omega is None else to(omega),
    )
