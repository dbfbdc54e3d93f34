"""The spec: one YAML file declares plant, sampling, policy (QP structure), estimator, objective,
training, evaluation, logging and sweeps. Strict pydantic models; every field is described.

The sections with extension points (policy structures, estimators, disturbances, losses, risk
operators) are discriminated unions generated from their registries, whose spec models live
beside their implementations (`e2eqp_cli.policies`, `.estimators`, `.disturbances`,
`.objective`, `.risk`). `current()` returns the `Spec` model of the registries as they are now
(registering a new kind regenerates it); `Spec`, `ObjectiveSpec` and `EvalSpec` of this module
are that model's classes. Plant parameters are validated against the plant's own `Params` model.
"""

from __future__ import annotations

import functools
import operator
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator

from e2eqp_cli.config import registry
from e2eqp_cli.config.sections import (  # noqa: F401  (the static sections, importable from here)
    CurriculumSpec,
    InitialState,
    LogSpec,
    PlantSpec,
    SweepSpec,
    TrainSpec,
    _can_randomize,
    _check_tag,
    _tag_or_raise,
)
from e2eqp_cli.config.types import Dist, PathError, PositiveInt, Strict
from e2eqp_cli.errors import did_you_mean


def _risk_shorthand(v: Any) -> Any:
    """`mean` for {kind: mean}; a null beta/alpha (the flat form's defaults) is no field."""
    if isinstance(v, str):
        return {"kind": v}
    if isinstance(v, dict):
        return {k: a for k, a in v.items() if not (k in ("beta", "alpha") and a is None)}
    return v


def _union(models: list[type], key: str) -> Any:
    if len(models) == 1:
        return models[0]
    return Annotated[functools.reduce(operator.or_, models), Field(discriminator=key)]


def _objective_model(losses: dict, risks: dict) -> type:
    """`objective`: the horizon, a registered loss and the two registered risk operators."""
    LossU = _union([k.spec for k in losses.values()], "kind")  # noqa: F841 (read by pydantic)
    RiskU = _union([k.spec for k in risks.values()], "kind")  # noqa: F841

    class ObjectiveSpec(Strict):
        horizon: PositiveInt = Field(description="rollout horizon T (control steps)")

        @field_validator("loss", mode="before")
        @classmethod
        def _loss_tag(cls, v: Any) -> Any:
            return _tag_or_raise(v, "kind", list(losses), "loss kind", "quadratic")

        @field_validator("over_disturbances", "over_plants", mode="before")
        @classmethod
        def _risk_tag(cls, v: Any) -> Any:
            return _tag_or_raise(_risk_shorthand(v), "kind", list(risks), "risk operator", "mean")

        loss: LossU = Field(default_factory=lambda: losses["quadratic"].spec())
        over_disturbances: RiskU = Field(default_factory=lambda: risks["mean"].spec(), description="ρ_w over the rollouts of one plant")
        over_plants: RiskU = Field(default_factory=lambda: risks["mean"].spec(), description="ρ_p over plant instances")

    return ObjectiveSpec


def _eval_model(disturbances: dict) -> type:
    """`eval`: the fleet, its seed, horizon, dispersion, disturbance and metrics."""
    DisturbanceU = _union([k.spec for k in disturbances.values()], "kind")  # noqa: F841 (read by pydantic)

    class EvalSpec(Strict):
        fleet: PositiveInt = 256
        seed: int = 12345
        horizon: PositiveInt | None = Field(None, description="rollout horizon (default: the objective's)")
        randomize: dict[str, Dist] | None = Field(None, description="plant dispersion for evaluation (default: training's)")
        disturbance: DisturbanceU | None = Field(None, description="disturbance for evaluation (default: training's)")
        initial_state: InitialState | None = None
        metrics: list[str] = Field(default_factory=list, description="experiment metrics (registered in e2eqp_cli.metrics)")

        @field_validator("disturbance", mode="before")
        @classmethod
        def _disturbance_tag(cls, v: Any) -> Any:
            return v if v is None else _tag_or_raise(v, "kind", list(disturbances), "disturbance kind", "none")

        @field_validator("metrics")
        @classmethod
        def _known_metrics(cls, v: list[str]) -> list[str]:
            from e2eqp_cli.metrics import METRICS

            for i, m in enumerate(v):
                if m not in METRICS:
                    known = list(METRICS)
                    raise PathError((i,), f"unknown metric `{m}`; known: {', '.join(known)}.{did_you_mean(m, known)}")
            return v
        radii: list[float] = Field(default_factory=lambda: [0.5, 1, 2, 5, 10], description="landing radii (m)")

    return EvalSpec


def _build() -> dict[str, type]:
    """The models of the sections that hold a registered kind, from the registries as they are."""
    from e2eqp_cli.disturbances import DISTURBANCES as disturbances
    from e2eqp_cli.estimators import ESTIMATORS as estimators
    from e2eqp_cli.objective import LOSSES as losses
    from e2eqp_cli.policies import STRUCTURES as structures
    from e2eqp_cli.risk import RISKS as risks

    PolicyU = _union([k.spec for k in structures.values()], "structure")  # noqa: F841 (read by pydantic)
    EstimatorU = _union([k.spec for k in estimators.values()], "kind")  # noqa: F841
    DisturbanceU = _union([k.spec for k in disturbances.values()], "kind")  # noqa: F841
    ObjectiveSpec = _objective_model(losses, risks)
    EvalSpec = _eval_model(disturbances)

    class Spec(Strict):
        """An experiment."""

        name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$", description="run name (directory under runs/)")
        description: str = ""
        seed: int = 0
        dtype: Literal["float64", "float32"] = "float64"
        plant: PlantSpec
        initial_state: InitialState = Field(default_factory=InitialState)
        disturbance: DisturbanceU = Field(default_factory=lambda: disturbances["none"].spec())
        policy: PolicyU
        estimator: EstimatorU = Field(default_factory=lambda: estimators["none"].spec())
        objective: ObjectiveSpec
        train: TrainSpec = Field(default_factory=TrainSpec)
        eval: EvalSpec = Field(default_factory=EvalSpec)
        log: LogSpec = Field(default_factory=LogSpec)
        sweep: SweepSpec | None = None

        @field_validator("policy", mode="before")
        @classmethod
        def _policy_tag(cls, v: Any) -> Any:
            return _tag_or_raise(v, "structure", list(structures), "policy structure", None)

        @field_validator("estimator", mode="before")
        @classmethod
        def _estimator_tag(cls, v: Any) -> Any:
            return _tag_or_raise(v, "kind", list(estimators), "estimator kind", "none")

        @field_validator("disturbance", mode="before")
        @classmethod
        def _disturbance_tag(cls, v: Any) -> Any:
            return _tag_or_raise(v, "kind", list(disturbances), "disturbance kind", "none")

        @model_validator(mode="after")
        def _cross(self) -> Spec:
            _cross_check(self)
            return self

    return {"ObjectiveSpec": ObjectiveSpec, "EvalSpec": EvalSpec, "Spec": Spec}


def _cross_check(spec: Any) -> None:
    """The checks across sections: state names, eval randomization, the sweep's paths."""
    from e2eqp_cli.plants import PLANTS

    cls = PLANTS[spec.plant.kind]
    _check_blackbox(spec, cls)
    from_model = getattr(cls, "names_from_model", False)  # names known once the model is read
    states = list(cls.state_names)
    checks = [] if from_model else [(("initial_state", "states", n), n) for n in spec.initial_state.states]
    if spec.eval.initial_state is not None and not from_model:
        checks += [(("eval", "initial_state", "states", n), n) for n in spec.eval.initial_state.states]
    if not from_model:
        checks += [(("objective", "loss", "wrap"), n) for n in getattr(spec.objective.loss, "wrap", [])]
    for path, n in checks:
        if n not in states:
            raise PathError(path, f"`{spec.plant.kind}` has no state `{n}`; states: {', '.join(states)}.{did_you_mean(n, states)}")
    for n in spec.eval.randomize or {}:
        if not _can_randomize(cls, n):
            known = list(cls.randomizable)
            raise PathError(("eval", "randomize", n), f"`{spec.plant.kind}` cannot randomize `{n}`; allowed: {', '.join(known) or '(none)'}.{did_you_mean(n, known)}")
    if spec.sweep is not None:
        sw = spec.sweep
        for where, p in ([(("sweep", "path"), sw.path)] if sw.path is not None else []) + [
                (("sweep", form, k), k) for form in ("grid", "random") for k in (getattr(sw, form) or {})]:
            try:
                _resolve_path(spec, p)
            except ValueError as exc:
                raise PathError(where, str(exc)) from None


def _check_blackbox(spec: Any, cls) -> None:
    """Analytic gradients need a differentiable plant; a return loss needs one with rewards."""
    if spec.train.gradient.kind == "analytic" and not getattr(cls, "differentiable", True):
        raise PathError(
            ("train", "gradient", "kind"),
            f"plant `{spec.plant.kind}` is a black box (no derivatives), so `analytic` gradients are "
            "not available; choose a gradient estimator: train.gradient: {kind: es} (antithetic "
            "evolution strategies) or {kind: spsa}; allowed: analytic (differentiable plants), es, spsa",
        )
    if spec.objective.loss.kind == "return" and not getattr(cls, "has_rewards", False):
        raise PathError(
            ("objective", "loss", "kind"),
            f"`return` forms the loss from the rewards of an environment; plant `{spec.plant.kind}` "
            "reports none; use quadratic (or gain_ratio), or a gymnasium plant",
        )


_models: dict[str, type] = {}
_built_at = -1


def current() -> type:
    """The `Spec` model of the registries as they are now."""
    global _built_at
    if _built_at != registry.version() or not _models:
        v = registry.version()
        _models.update(_build())
        _built_at = v
    return _models["Spec"]


#: the section models' names before they moved beside their implementations (module, new name)
_MOVED = {
    "ProjectionPolicy": ("e2eqp_cli.policies.projection", "ProjectionSpec"),
    "MLPPolicy": ("e2eqp_cli.policies.mlp", "MLPSpec"),
    "MPCPolicy": ("e2eqp_cli.policies.mpc", "MPCSpec"),
    "ModelSpec": ("e2eqp_cli.policies.mpc", "ModelSpec"),
    "CostSpec": ("e2eqp_cli.policies.mpc", "CostSpec"),
    "SoftStateBounds": ("e2eqp_cli.policies.mpc", "SoftStateBoundsSpec"),
    "BoundsSpec": ("e2eqp_cli.policies.context", "BoundsSpec"),
    "DeePCPolicy": ("e2eqp_cli.policies.deepc", "DeePCSpec"),
    "DeePCData": ("e2eqp_cli.policies.deepc", "DeePCDataSpec"),
    "CvxpyPolicy": ("e2eqp_cli.policies.cvxpy_qp", "CvxpySpec"),
    "LinearGainPolicy": ("e2eqp_cli.policies.linear_gain", "LinearGainSpec"),
    "QuadraticLoss": ("e2eqp_cli.objective", "QuadraticLossSpec"),
    "GainRatioLoss": ("e2eqp_cli.objective", "GainRatioLossSpec"),
    "NoEstimator": ("e2eqp_cli.estimators", "NoEstimatorSpec"),
    "LuenbergerEstimator": ("e2eqp_cli.estimators", "LuenbergerSpec"),
    "HistoryEstimator": ("e2eqp_cli.estimators", "HistorySpec"),
    "NoDisturbance": ("e2eqp_cli.disturbances", "NoDisturbanceSpec"),
    "GaussianDisturbance": ("e2eqp_cli.disturbances", "GaussianDisturbanceSpec"),
    "ConstantDisturbance": ("e2eqp_cli.disturbances", "ConstantDisturbanceSpec"),
    "SinusoidBank": ("e2eqp_cli.disturbances", "SinusoidBankSpec"),
    "WindDisturbance": ("e2eqp_cli.disturbances", "WindDisturbanceSpec"),
}


def __getattr__(name: str) -> Any:
    if name in ("Spec", "ObjectiveSpec", "EvalSpec"):
        current()
        return _models[name]
    if name in _MOVED:  # the same class under its old name (code written before the move)
        import importlib

        mod, new = _MOVED[name]
        return getattr(importlib.import_module(mod), new)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _resolve_path(spec: Any, path: str) -> Any:
    obj: Any = spec
    for part in path.split("."):
        if isinstance(obj, dict):
            if part not in obj:
                raise ValueError(f"sweep.path `{path}`: no field `{part}`")
            obj = obj[part]
        elif hasattr(type(obj), "model_fields") and part in type(obj).model_fields:
            obj = getattr(obj, part)
        else:
            fields = list(type(obj).model_fields) if hasattr(type(obj), "model_fields") else []
            raise ValueError(f"sweep.path `{path}`: no field `{part}`{'; allowed: ' + ', '.join(fields) if fields else ''}")
    return obj
