"""The typed results every solver path returns (see `paths`)."""

from __future__ import annotations

from typing import Any, NamedTuple

import torch


class PathResult(NamedTuple):
    """A path's forward answer for every member of the batch it was given."""

    z: torch.Tensor  # (M, n)
    lam: torch.Tensor  # (M, m), ≥ 0
    nu: torch.Tensor  # (M, p)
    active: torch.Tensor  # (M, m) bool, weakly active rows included
    iters: torch.Tensor  # (M,) long
    status: torch.Tensor  # (M,) long: SOLVED, MAX_ITER (unverified), PRIMAL/DUAL_INFEASIBLE
    residuals: tuple | None  # (pres, dres) of (z, λ, ν) when the path computed them, else None
    state: Any  # what the path's `adjoint` needs (its own typed state)


class Adjoint(NamedTuple):
    """[u; v] = K_A⁻¹ [g; 0] on the final active set A, and which members it is valid for."""

    u: torch.Tensor  # (M, n)
    v: torch.Tensor  # (M, m + p)
    ok: torch.Tensor  # (M,) bool
