"""Disturbance kinds, each a spec model (the YAML `disturbance:` section) and its sampler,
registered by name in `DISTURBANCES`; the schema's `disturbance` union, `validate --explain` and
the "did you mean" of an unknown kind are generated from it.

A sampler draws w (T, B, nw) for a batch of B rollouts (n_rollouts per plant instance) from the
run's generator, and for a frequency bank the frequency ω (B,) of each rollout.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Literal

import torch
from pydantic import Field, field_validator

from e2eqp_cli.config.types import Dist, Strict
from e2eqp_cli.errors import SpecError


@dataclass(frozen=True)
class DisturbanceKind:
    name: str
    spec: type
    sample: Callable  # (spec, plant, B, n_rollouts, T, gen, dtype) -> (w (T, B, nw), omega (B,) | None)


DISTURBANCES: dict[str, DisturbanceKind] = {}


def register_disturbance(name: str, spec: type, sample: Callable) -> None:
    """Register a disturbance kind. `spec` is a strict pydantic model whose `kind` is a Literal of
    `name`; it may define `fixed_rollouts() -> int | None` (a bank that fixes the rollouts per plant)."""
    DISTURBANCES[name] = DisturbanceKind(name, spec, sample)
    from e2eqp_cli.config import registry

    registry.changed()


def fixed_rollouts(spec) -> int | None:
    """The rollouts per plant a disturbance fixes (a frequency bank: one per frequency), else None."""
    f = getattr(spec, "fixed_rollouts", None)
    return f() if f is not None else None


def sample_disturbance(spec, plant, B: int, n_rollouts: int, T: int, gen: torch.Generator, dtype=torch.float64):
    if plant.nw == 0:
        return torch.zeros(T, B, 0, dtype=dtype), None
    return DISTURBANCES[spec.kind].sample(spec, plant, B, n_rollouts, T, gen, dtype)


# ------------------------------------------------------------------------------------ the kinds
class NoDisturbanceSpec(Strict):
    """w = 0."""

    kind: Literal["none"] = "none"


def _none(d, plant, B, n_rollouts, T, gen, dtype):
    return torch.zeros(T, B, plant.nw, dtype=dtype), None


class GaussianDisturbanceSpec(Strict):
    """w_t ~ N(0, std²) i.i.d. per channel and step."""

    kind: Literal["gaussian"]
    std: float | list[float] = Field(description="standard deviation ≥ 0 (scalar or per channel)")

    @field_validator("std")
    @classmethod
    def _nonneg(cls, v: float | list[float]) -> float | list[float]:
        if any(a < 0 for a in (v if isinstance(v, list) else [v])):
            raise ValueError(f"a standard deviation is >= 0, got {v}")
        return v


def _gaussian(d, plant, B, n_rollouts, T, gen, dtype):
    nw = plant.nw
    std = torch.as_tensor(d.std, dtype=dtype).reshape(-1)
    if std.numel() not in (1, nw):
        n = "1" if nw == 1 else f"1 or {nw}"
        raise SpecError(f"disturbance.std: expected {n} values (nw of `{plant.name}`), got {std.numel()}")
    return std * torch.randn(T, B, nw, generator=gen, dtype=dtype), None


class ConstantDisturbanceSpec(Strict):
    """A constant w per rollout: each channel drawn from its distribution."""

    kind: Literal["constant"]
    value: list[Dist] | Dist = Field(description="distribution per channel (or one for all)")


def _constant(d, plant, B, n_rollouts, T, gen, dtype):
    from e2eqp_cli.sampling import sample_dist

    nw = plant.nw
    vals = d.value if isinstance(d.value, list) else [d.value] * nw
    if len(vals) != nw:
        raise SpecError(f"disturbance.value: expected {nw} distributions (nw of `{plant.name}`), got {len(vals)}")
    c = torch.stack([sample_dist(v, B, gen, dtype) for v in vals], dim=-1)
    return c.expand(T, B, nw).clone(), None


class SinusoidBankSpec(Strict):
    """One rollout per frequency ω_j on a uniform grid of [lo, hi] rad/sample:
    w_k = amplitude · cos(ω_j k + phase) along `direction`. Used by the H2/H∞-type objectives."""

    kind: Literal["sinusoid_bank"]
    n_frequencies: Annotated[int, Field(ge=2)] = Field(64, description="number of frequencies on the grid")
    omega_range: tuple[float, float] = Field((0.0, math.pi), strict=False, description="frequency range [lo, hi] in rad/sample")
    amplitude: Annotated[float, Field(gt=0)] = 1.0
    phase: float = Field(0.0, description="phase (rad) of every sinusoid")
    direction: list[float] | None = Field(None, description="direction in w-space, normalized (default: first channel)")

    @field_validator("omega_range")
    @classmethod
    def _range(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not (0 <= v[0] < v[1] <= math.pi + 1e-12):
            raise ValueError(f"need 0 <= lo < hi <= pi, got [{v[0]:g}, {v[1]:g}]")
        return v

    @field_validator("direction")
    @classmethod
    def _nonzero(cls, v: list[float] | None) -> list[float] | None:
        if v is not None and not any(a != 0 for a in v):
            raise ValueError("a zero direction has no unit vector; give a nonzero direction (e.g. [1, 0])")
        return v

    def fixed_rollouts(self) -> int:
        return self.n_frequencies


def _sinusoid_bank(d, plant, B, n_rollouts, T, gen, dtype):
    nw = plant.nw
    nf = d.n_frequencies
    lo, hi = d.omega_range
    omegas = torch.linspace(lo, hi, nf, dtype=dtype)
    omega = omegas.repeat(B // nf)  # rollout b of each plant has ω_{b mod nf}
    k = torch.arange(T, dtype=dtype)[:, None]
    s = d.amplitude * torch.cos(omega[None, :] * k + d.phase)  # (T, B)
    direc = torch.zeros(nw, dtype=dtype)
    if d.direction is None:
        direc[0] = 1.0
    else:
        direc = torch.as_tensor(d.direction, dtype=dtype)
        if direc.numel() != nw:
            raise SpecError(f"disturbance.direction: expected {nw} values, got {direc.numel()}")
        direc = direc / direc.norm()
    return s[..., None] * direc, omega


class WindDisturbanceSpec(Strict):
    """Mean wind of random horizontal direction and magnitude plus an Ornstein–Uhlenbeck gust."""

    kind: Literal["wind"]
    speed: Dist = Field(description="mean wind speed (m/s) per rollout")
    direction: Dist = Field(description="wind heading (rad) in the horizontal plane per rollout")
    gust_std: Annotated[float, Field(ge=0)] = Field(0.0, description="stationary std of each gust component (m/s)")
    gust_tau: Annotated[float, Field(gt=0)] = Field(1.0, description="gust correlation time (s)")


def _wind(d, plant, B, n_rollouts, T, gen, dtype):
    from e2eqp_cli.sampling import sample_dist

    nw = plant.nw
    if nw < 2:
        raise SpecError(f"disturbance.kind: wind needs a plant with a wind input (nw ≥ 2); `{plant.name}` has nw = {nw}")
    speed = sample_dist(d.speed, B, gen, dtype)
    head = sample_dist(d.direction, B, gen, dtype)
    mean = torch.zeros(B, nw, dtype=dtype)
    mean[:, 0] = speed * torch.cos(head)
    mean[:, 1] = speed * torch.sin(head)
    w = mean.expand(T, B, nw).clone()
    if d.gust_std > 0:
        a = math.exp(-plant.dt / d.gust_tau)
        g = d.gust_std * torch.randn(B, nw, generator=gen, dtype=dtype)
        gust = []
        for _ in range(T):
            gust.append(g)
            g = a * g + d.gust_std * math.sqrt(1 - a * a) * torch.randn(B, nw, generator=gen, dtype=dtype)
        w = w + torch.stack(gust)
    return w, None


register_disturbance("none", NoDisturbanceSpec, _none)
register_disturbance("gaussian", GaussianDisturbanceSpec, _gaussian)
register_disturbance("constant", ConstantDisturbanceSpec, _constant)
register_disturbance("sinusoid_bank", SinusoidBankSpec, _sinusoid_bank)
register_disturbance("wind", WindDisturbanceSpec, _wind)
