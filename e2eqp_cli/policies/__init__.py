"""QP policy structures, one module each, registered by name in `STRUCTURES`.

A structure is one file: its spec model (`*Spec`, the YAML `policy:` section whose `structure`
field is a Literal of its name), its torch module, and one `register_structure(name, spec,
build)` call, where `build(spec, ctx: BuildContext)` returns the module. The schema's `policy`
union, `validate --explain` and "did you mean" come from this registry.
`make_policy(policy_spec, plant, obs_kind=..., base_dir=...)` builds the torch module a rollout
calls as ``u, info = policy(obs, warm_start)``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch

from e2eqp_cli.errors import SpecError, did_you_mean
from e2eqp_cli.policies.base import (
    BuildContext,
    CvxpyForm,
    Policy,
    PredictionModel,
    QPData,
    QPPolicy,
)


@dataclass(frozen=True)
class StructureKind:
    name: str
    spec: type
    build: Callable  # (spec, ctx: BuildContext) -> Policy
    example: tuple | None = None  # (policy section, estimator section) on the double integrator, for the contract test


STRUCTURES: dict[str, StructureKind] = {}

#: the structures shipped with the package, imported (and so registered) with it
BUILTIN = ("projection", "mlp", "mpc", "linear_gain", "deepc", "cvxpy_qp")


def register_structure(name: str, spec: type, build: Callable, example: tuple | None = None) -> None:
    """Register a QP structure: `spec` its strict pydantic model, `build(spec, ctx)` its module,
    `example` a (policy, estimator) section pair the contract test builds on the double integrator."""
    STRUCTURES[name] = StructureKind(name, spec, build, example)
    from e2eqp_cli.config import registry

    registry.changed()


def _known(name: str) -> StructureKind:
    if name not in STRUCTURES:
        known = list(STRUCTURES)
        raise SpecError(f"unknown policy structure `{name}`; known: {', '.join(known)}.{did_you_mean(str(name), known)}")
    return STRUCTURES[name]


def get_structure(name: str) -> StructureKind:
    """The structure registered as `name`; unknown names raise SpecError with a suggestion."""
    return _known(name)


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
    randomize: dict | None = None,
) -> Policy:
    """Build the policy a spec's `policy` section describes.

    Args:
        policy_spec: one of the registered spec models (`ProjectionSpec`, `MPCSpec`, ...).
        plant: the plant (names, sizes, linearization, operating points, input bounds).
        obs_kind: what the rollout feeds: the plant state, an estimate
            [x̂ (model coordinates); ĉ], or the input/output history.
        base_dir: directory the spec file lives in (a cvxpy problem path is relative to it).
        dtype: parameter dtype (float64 by default).
        history: T_ini of the history estimator (DeePC checks it matches its own T_ini).
        loss: the objective's loss spec; a `linear_gain` with K: lqr/hinf takes its weights from it
            (identity when None).
        family: plant family [(A_i, B_i), ...] for a `linear_gain` with K: lmi (default: the
            vertices of `randomize`).
        generator: random generator for the initial weights of projection/mlp.
        randomize: the plant's randomized parameters (the family a design may need).
    """
    ctx = BuildContext(plant=plant, obs_kind=obs_kind, base_dir=Path(base_dir), dtype=dtype, history=history,
                       loss=loss, generator=generator, randomize=randomize, family_override=family)
    return build_policy(policy_spec, ctx)


def build_policy(policy_spec, ctx: BuildContext) -> Policy:
    """The policy of a spec's `policy` section in a construction context."""
    if ctx.obs_kind not in ("state", "estimate", "history"):
        raise SpecError(f"obs_kind must be one of state, estimate, history; got `{ctx.obs_kind}`")
    pol = _known(policy_spec.structure).build(policy_spec, ctx)
    solver = getattr(policy_spec, "solver", None)
    if solver is not None:  # policy.solver → the SolverOptions of every solve_qp call
        from e2eqp_cli.qp import SolverOptions

        pol.solver_options = {"options": SolverOptions(**solver.model_dump(exclude_none=True))}
    return pol


for _m in BUILTIN:
    importlib.import_module(f"e2eqp_cli.policies.{_m}")

__all__ = ["STRUCTURES", "BuildContext", "Policy", "PredictionModel", "QPPolicy", "QPData", "CvxpyForm",
           "build_policy", "get_structure", "make_policy", "register_structure"]
