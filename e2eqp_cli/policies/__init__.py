"""QP policy structures, one module each, registered by name in `STRUCTURES`.

`make_policy(policy_spec, plant, obs_kind=..., base_dir=...)` builds the torch module a rollout
calls as ``u, info = policy(obs, warm_start)``.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Literal

import torch

from e2eqp_cli.errors import SpecError, did_you_mean
from e2eqp_cli.policies.base import CvxpyForm, Policy, QPData, QPPolicy

# structure -> "module:Class", imported on first use
STRUCTURES: dict[str, str] = {
    "projection": "e2eqp_cli.policies.projection:ProjectionPolicy",
    "mlp": "e2eqp_cli.policies.mlp:MLPPolicy",
    "mpc": "e2eqp_cli.policies.mpc:MPCPolicy",
    "linear_gain": "e2eqp_cli.policies.linear_gain:LinearGainPolicy",
    "deepc": "e2eqp_cli.policies.deepc:DeePCPolicy",
    "cvxpy": "e2eqp_cli.policies.cvxpy_qp:CvxpyQPPolicy",
}


def get_structure(name: str) -> type[Policy]:
    """The policy class registered as `name`; unknown names raise SpecError with a suggestion."""
    if name not in STRUCTURES:
        known = list(STRUCTURES)
        raise SpecError(f"unknown policy structure `{name}`; known: {', '.join(known)}.{did_you_mean(str(name), known)}")
    mod, cls = STRUCTURES[name].split(":")
    return getattr(importlib.import_module(mod), cls)


def make_policy(
    policy_spec,
    plant,
    *,
    obs_kind: Literal["state", "estimate", "history"] = "state",
    base_dir: Path | str = ".",
    dtype: torch.dtype = torch.float64,
    history: int | None = None,
    loss=None,
    family=None,
    generator: torch.Generator | None = None,
) -> Policy:
    """Build the policy a spec's `policy` section describes.

    Args:
        policy_spec: one of the spec's policy models (`ProjectionPolicy`, `MPCPolicy`, ...).
        plant: the plant (names, sizes, linearization, operating points, input bounds).
        obs_kind: what the rollout feeds: the plant state, an estimate
            [x̂ (model coordinates); ĉ], or the input/output history.
        base_dir: directory the spec file lives in (a cvxpy problem path is relative to it).
        dtype: parameter dtype (float64 by default).
        history: T_ini of the history estimator (DeePC checks it matches its own T_ini).
        loss: the objective's loss spec; a `linear_gain` with K: lqr/hinf takes its weights from it
            (identity when None).
        family: plant family [(A_i, B_i), ...] for a `linear_gain` with K: lmi.
        generator: random generator for the initial weights of projection/mlp.
    """
    if obs_kind not in ("state", "estimate", "history"):
        raise SpecError(f"obs_kind must be one of state, estimate, history; got `{obs_kind}`")
    cls = get_structure(policy_spec.structure)
    kw = dict(obs_kind=obs_kind, dtype=dtype)
    s = policy_spec.structure
    if s in ("projection", "mlp"):
        kw["generator"] = generator
    elif s == "linear_gain":
        kw["loss"] = loss
        kw["family"] = family
    elif s == "deepc":
        kw["history"] = history
    elif s == "cvxpy":
        kw["base_dir"] = Path(base_dir)
    pol = cls(policy_spec, plant, **kw)
    solver = getattr(policy_spec, "solver", None)
    if solver is not None:  # policy.solver → the SolverOptions of every solve_qp call
        from e2eqp_cli.qp import SolverOptions

        pol.solver_options = {"options": SolverOptions(**solver.model_dump(exclude_none=True))}
    return pol


__all__ = ["STRUCTURES", "Policy", "QPPolicy", "QPData", "CvxpyForm", "make_policy", "get_structure"]
