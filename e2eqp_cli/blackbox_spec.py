"""Spec sections of the black-box path (torch-free, imported by the schema).

`train.gradient` says where the gradient of L(θ) comes from:

- ``analytic``: backpropagation through the differentiable closed loop (the default);
- ``es``: antithetic evolution strategies on θ, with common random numbers across each pair;
- ``spsa``: simultaneous-perturbation stochastic approximation (Rademacher directions).

`objective.loss: {kind: return}` forms the per-rollout loss from the rewards a black-box
environment reports: J = −scale · Σ_t γ^t r_t (a cost, so that the risk operators and the
optimizer minimise it as they do every other loss).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field

from e2eqp_cli.config.types import Strict  # the one base of every spec model

PositiveInt = Annotated[int, Field(ge=1)]

GRADIENTS = ("analytic", "es", "spsa")


class AnalyticGradient(Strict):
    """∇L by backpropagation through the differentiable closed loop (needs a differentiable plant)."""

    kind: Literal["analytic"] = "analytic"


class ESGradient(Strict):
    """Antithetic ES: ε_k ~ N(0, I), L±_k = L(θ ± σ ε_k) on the same batch (common random
    numbers: the same initial states, plant instances, disturbances and environment seeds),
    ĝ = Σ_k (s(L+_k) − s(L−_k)) ε_k / (2 σ n) with s the return shaping."""

    kind: Literal["es"]
    pairs: PositiveInt = Field(16, description="antithetic pairs n per iteration (2n perturbed evaluations of L)")
    sigma: Annotated[float, Field(gt=0)] = Field(0.05, description="perturbation scale σ in θ units (> 0)")
    shaping: Literal["none", "rank", "normalize"] = Field(
        "rank",
        description="none: raw antithetic differences (an estimate of the smoothed gradient); rank: "
        "centred ranks of the 2n losses in [−0.5, 0.5]; normalize: losses divided by their std",
    )


class SPSAGradient(Strict):
    """SPSA: Δ_k ∈ {±1}^d, ĝ = Σ_k (L(θ + cΔ_k) − L(θ − cΔ_k)) Δ_k / (2 c n) (Δ_k⁻¹ = Δ_k)."""

    kind: Literal["spsa"]
    pairs: PositiveInt = Field(4, description="simultaneous perturbations n per iteration (2n evaluations of L)")
    c: Annotated[float, Field(gt=0)] = Field(0.01, description="perturbation size c in θ units (> 0)")


Gradient = Annotated[AnalyticGradient | ESGradient | SPSAGradient, Field(discriminator="kind")]


class ReturnLossSpec(Strict):
    """J = −scale · Σ_t γ^t r_t with the environment's rewards r_t (steps after the episode ended
    count zero). Needs a plant that reports rewards (`gymnasium`)."""

    kind: Literal["return"]
    scale: Annotated[float, Field(gt=0)] = Field(1.0, description="J = −scale · discounted return")
    discount: Annotated[float, Field(gt=0, le=1)] = Field(1.0, description="γ in (0, 1]")


def gradient_tag(v: Any) -> Any:
    """Default the gradient kind and name the allowed ones for an unknown tag."""
    from e2eqp_cli.config.schema import _tag_or_raise

    return _tag_or_raise(v, "kind", GRADIENTS, "gradient kind", "analytic")


__all__ = ["GRADIENTS", "AnalyticGradient", "ESGradient", "SPSAGradient", "Gradient", "ReturnLossSpec", "gradient_tag"]
