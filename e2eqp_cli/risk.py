"""Risk operators over rollout losses and the paper's two-knob nesting
L = ρ_p({ρ_w({J_ij}_j)}_i) (eq. two_knob).

Every operator reduces one dimension of a tensor of losses and is differentiable.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Literal

import torch
from pydantic import Field

from e2eqp_cli.config.types import Strict
from e2eqp_cli.errors import ShapeError, did_you_mean


def mean(J: torch.Tensor, dim: int = -1) -> torch.Tensor:
    return J.mean(dim)


def maximum(J: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """max_j J_j (its gradient goes to the arg-max)."""
    return J.amax(dim)


def entropic(J: torch.Tensor, beta: float, dim: int = -1) -> torch.Tensor:
    """(1/β) log( (1/n) Σ exp(β J) ), computed with logsumexp. β→0 gives the mean, β→∞ the max."""
    if not beta > 0:
        raise ValueError(f"entropic risk: beta must be > 0, got {beta}")
    n = J.shape[dim]
    if beta * float((J.detach().amax(dim) - J.detach().amin(dim)).max()) < 1.0:
        # exact, and free of cancellation when β·spread is small: m + log1p(mean expm1(β(J−m)))/β
        m = J.mean(dim, keepdim=True)
        return m.squeeze(dim) + torch.log1p(torch.expm1(beta * (J - m)).mean(dim)) / beta
    return (torch.logsumexp(beta * J, dim) - math.log(n)) / beta


def cvar(J: torch.Tensor, alpha: float, dim: int = -1) -> torch.Tensor:
    """Conditional value at risk: the mean of the worst α-fraction of the n values (exact for a
    discrete uniform distribution: the boundary sample gets a fractional weight)."""
    if not (0 < alpha <= 1):
        raise ValueError(f"cvar: alpha must be in (0, 1], got {alpha}")
    Js = torch.sort(J.movedim(dim, -1), dim=-1, descending=True).values
    n = Js.shape[-1]
    k = torch.arange(n, dtype=J.dtype, device=J.device)
    w = torch.clamp(alpha * n - k, 0.0, 1.0) / (alpha * n)
    return (Js * w).sum(-1)


def trapezoid_weights(n: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """Normalized trapezoid weights α_j of n uniformly spaced samples (sum to 1)."""
    if n < 2:
        return torch.ones(n, dtype=dtype, device=device)
    w = torch.ones(n, dtype=dtype, device=device)
    w[0] = w[-1] = 0.5
    return w / w.sum()


def trapezoid_mean(J: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Σ_j α_j J_j with normalized trapezoid weights over an ordered bank (e.g. frequencies)."""
    Jm = J.movedim(dim, -1)
    return (Jm * trapezoid_weights(Jm.shape[-1], J.dtype, J.device)).sum(-1)


# ------------------------------------------------------------------------------ the registry
class MeanRiskSpec(Strict):
    """The mean of the group's losses."""

    kind: Literal["mean"] = "mean"


class MaxRiskSpec(Strict):
    """The worst loss of the group (robust design)."""

    kind: Literal["max"]


class EntropicRiskSpec(Strict):
    """(1/β) log mean exp(β J): β→0 the mean, β→∞ the max."""

    kind: Literal["entropic"]
    beta: Annotated[float, Field(gt=0, description="entropic risk parameter β > 0 (β→0: mean, β→∞: max)")]


class CVaRRiskSpec(Strict):
    """The mean of the worst α fraction of the group's losses."""

    kind: Literal["cvar"]
    alpha: Annotated[float, Field(gt=0, le=1, description="CVaR level α in (0, 1]: mean of the worst α fraction")]


class TrapezoidMeanRiskSpec(Strict):
    """Normalized trapezoid weights over an ordered bank (e.g. frequencies)."""

    kind: Literal["trapezoid_mean"]


@dataclass(frozen=True)
class RiskKind:
    """A registered risk operator: its spec model and `fn(J, spec, dim) -> reduced J`."""

    name: str
    spec: type
    fn: Callable


RISKS: dict[str, RiskKind] = {}


def register_risk(name: str, spec: type, fn: Callable) -> None:
    """Register a risk operator: `spec` the strict model of `objective.over_*` (its `kind` a
    Literal of `name`), `fn(J, spec, dim)` a differentiable reduction of dimension `dim`."""
    RISKS[name] = RiskKind(name, spec, fn)
    from e2eqp_cli.config import registry

    registry.changed()


register_risk("mean", MeanRiskSpec, lambda J, op, dim: mean(J, dim))
register_risk("max", MaxRiskSpec, lambda J, op, dim: maximum(J, dim))
register_risk("entropic", EntropicRiskSpec, lambda J, op, dim: entropic(J, op.beta, dim))
register_risk("cvar", CVaRRiskSpec, lambda J, op, dim: cvar(J, op.alpha, dim))
register_risk("trapezoid_mean", TrapezoidMeanRiskSpec, lambda J, op, dim: trapezoid_mean(J, dim))


def apply(op, J: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Apply a spec risk operator (one of the registered `*RiskSpec`) along `dim`."""
    kind = RISKS.get(op.kind)
    if kind is None:
        known = list(RISKS)
        raise ValueError(f"unknown risk operator `{op.kind}`; allowed: {', '.join(known)}.{did_you_mean(str(op.kind), known)}")
    return kind.fn(J, op, dim)


def nested(J: torch.Tensor, over_disturbances, over_plants) -> torch.Tensor:
    """L = ρ_p(ρ_w(J)) for J of shape (n_plants, n_rollouts)."""
    if J.dim() != 2:
        raise ShapeError(f"nested risk: J must be (n_plants, n_rollouts), got {tuple(J.shape)}")
    return apply(over_plants, apply(over_disturbances, J, dim=1), dim=0)


def __getattr__(name: str):
    if name == "gain_ratio":  # its home is the objective module now
        from e2eqp_cli.objective import gain_ratio

        return gain_ratio
    raise AttributeError(name)
