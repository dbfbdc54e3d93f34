"""Risk operators over rollout losses and the paper's two-knob nesting
L = ρ_p({ρ_w({J_ij}_j)}_i) (eq. two_knob).

Every operator reduces one dimension of a tensor of losses and is differentiable.
"""

from __future__ import annotations

import math

import torch

from e2eqp_cli.errors import ShapeError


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


def apply(op, J: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Apply a spec `RiskOp` (kind, beta, alpha) along `dim`."""
    kind = op.kind
    if kind == "mean":
        return mean(J, dim)
    if kind == "max":
        return maximum(J, dim)
    if kind == "entropic":
        return entropic(J, op.beta, dim)
    if kind == "cvar":
        return cvar(J, op.alpha, dim)
    if kind == "trapezoid_mean":
        return trapezoid_mean(J, dim)
    raise ValueError(f"unknown risk operator `{kind}`; allowed: mean, max, entropic, cvar, trapezoid_mean")


def nested(J: torch.Tensor, over_disturbances, over_plants) -> torch.Tensor:
    """L = ρ_p(ρ_w(J)) for J of shape (n_plants, n_rollouts)."""
    if J.dim() != 2:
        raise ShapeError(f"nested risk: J must be (n_plants, n_rollouts), got {tuple(J.shape)}")
    return apply(over_plants, apply(over_disturbances, J, dim=1), dim=0)


def gain_ratio(e: torch.Tensor, w: torch.Tensor, discard: int = 0) -> torch.Tensor:
    """G = Σ_k ‖e_k‖² / Σ_k ‖w_k‖² per rollout, for e (T, B, ne), w (T, B, nw), after `discard` steps."""
    num = (e[discard:] ** 2).sum(dim=(0, 2))
    den = (w[discard:] ** 2).sum(dim=(0, 2))
    return num / den.clamp_min(torch.finfo(w.dtype).tiny)
