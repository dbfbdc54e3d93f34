"""The spec's sections that hold no registered kind: plant, initial state, train, log, sweep
(`schema.py` generates the rest from the registries), and the tag checks the generated unions use."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator

from e2eqp_cli.blackbox_spec import Gradient, gradient_tag
from e2eqp_cli.config.types import Dist, NonNegInt, PathError, PositiveInt, Strict
from e2eqp_cli.errors import did_you_mean


def _check_tag(v: Any, key: str, allowed: tuple[str, ...] | list[str], what: str, default: str | None = None) -> Any:
    """Turn an unknown discriminator into a message with the allowed values and a suggestion."""
    if isinstance(v, dict):
        tag = v.get(key, default)
        if tag is None:
            raise ValueError(f"missing `{key}`; allowed: {', '.join(allowed)}")
        if key not in v:
            v = {key: tag, **v}  # the default member of the union
        if tag not in allowed:
            raise ValueError(
                f"unknown {what} `{tag}`; allowed: {', '.join(allowed)}.{did_you_mean(str(tag), allowed)}"
            )
    return v


def _tag_or_raise(v: Any, key: str, allowed: tuple[str, ...] | list[str], what: str, default: str | None) -> Any:
    try:
        return _check_tag(v, key, allowed, what, default)
    except ValueError as exc:
        raise PathError((key,), str(exc)) from None


# --------------------------------------------------------------------------------------- plant
class PlantSpec(Strict):
    """The simulated plant: a registered kind, its parameters, and per-rollout randomization."""

    kind: str = Field(description="registered plant kind (see `e2eqp validate --explain`)")
    params: dict[str, Any] = Field(default_factory=dict, description="plant parameters (validated by the plant)")
    randomize: dict[str, Dist] = Field(
        default_factory=dict, description="parameter name -> distribution, sampled per plant instance"
    )
    sampling: Literal["random", "grid"] = Field(
        "random", description="plant instances drawn at random each iteration, or a fixed tensor grid"
    )

    @model_validator(mode="before")
    @classmethod
    def _lift_plant_fields(cls, v: Any) -> Any:
        """`{kind: gymnasium, id: Pendulum-v1}`: a plant may take its parameters next to `kind`."""
        if isinstance(v, dict) and isinstance(v.get("kind"), str):
            from e2eqp_cli.plants import PLANTS
            from e2eqp_cli.plants.gym_env import lift_spec_fields

            if v["kind"] in PLANTS:
                return lift_spec_fields(PLANTS[v["kind"]], v)
        return v

    @field_validator("kind")
    @classmethod
    def _known_kind(cls, v: str) -> str:
        from e2eqp_cli.plants import PLANTS

        if v not in PLANTS:
            known = sorted(PLANTS)
            raise ValueError(f"unknown plant kind `{v}`; known: {', '.join(known)}.{did_you_mean(v, known)}")
        return v

    @model_validator(mode="after")
    def _check_params(self) -> PlantSpec:
        from pydantic import ValidationError

        from e2eqp_cli.plants import PLANTS

        cls = PLANTS[self.kind]
        try:
            cls.Params.model_validate(self.params)
        except ValidationError as exc:
            e = exc.errors()[0]
            raise PathError(("params", *e["loc"]), _clean(e["msg"]) + _given(e)) from None
        for name, dist in self.randomize.items():
            if not _can_randomize(cls, name):
                known = list(cls.randomizable)
                raise PathError(
                    ("randomize", name),
                    f"`{self.kind}` cannot randomize `{name}`; allowed: "
                    f"{', '.join(known) or getattr(cls, 'randomizable_hint', '(none)')}.{did_you_mean(name, known)}",
                )
            lo, hi = dist.support
            for end in (lo, hi):  # both ends of the support must be physical
                try:
                    cls.Params.model_validate({**self.params, name: end})
                except ValidationError as exc:
                    e = exc.errors()[0]
                    raise PathError(
                        ("randomize", name),
                        f"the distribution reaches {end:g}, outside the physical range: {_clean(e['msg'])}",
                    ) from None
        return self


def _can_randomize(cls, name: str) -> bool:
    """A plant class lists its randomizable parameters, or (a model-defined plant such as
    `mujoco`) recognizes their names."""
    accepts = getattr(cls, "accepts_randomizable", None)
    return name in cls.randomizable or (accepts is not None and accepts(name))


def _clean(msg: str) -> str:
    return msg.removeprefix("Value error, ")


def _given(e: dict) -> str:
    return f" (given: {e['input']!r})" if "input" in e and not isinstance(e["input"], dict) else ""


# ------------------------------------------------------------------------------ initial state
class InitialState(Strict):
    """Initial-state distribution, per state name (missing names: the operating point's value)."""

    operating_point: str | None = None
    states: dict[str, Dist] = Field(default_factory=dict)
    common: bool = Field(
        False, description="the same initial states for every plant instance (common random numbers): per-plant costs then differ by the plant only"
    )


# ------------------------------------------------------------------------------ train, eval, log

class CurriculumSpec(Strict):
    horizons: list[PositiveInt] = Field(description="rollout horizons, in order")
    iterations: list[PositiveInt] = Field(description="iterations spent on each horizon")

    @model_validator(mode="after")
    def _same_len(self) -> CurriculumSpec:
        if len(self.horizons) != len(self.iterations):
            raise ValueError("horizons and iterations must have the same length")
        return self


class TrainSpec(Strict):
    iterations: NonNegInt = 200
    plants: PositiveInt = Field(1, description="plant instances per batch (N)")
    rollouts: PositiveInt = Field(
        32, description="rollouts per plant instance (M); a sinusoid bank fixes it to its frequency count"
    )
    optimizer: Literal["adam", "sgd", "adamw"] = "adam"
    lr: Annotated[float, Field(gt=0)] = 1e-2
    lr_schedule: Literal["constant", "cosine", "step"] = "constant"
    grad_clip: Annotated[float, Field(gt=0)] | None = 10.0
    checkpoint_every: PositiveInt = 25
    log_every: PositiveInt = 1
    resample: bool = Field(True, description="draw a new batch each iteration (False: one fixed batch)")
    curriculum: CurriculumSpec | None = None
    max_qp_failures: Annotated[float, Field(ge=0, le=1)] = Field(
        0.05, description="fraction of failed QPs in an iteration above which the step is skipped"
    )
    gradient: Gradient = Field(default_factory=lambda: {"kind": "analytic"}, description="where ∇L comes from: analytic, es, spsa")

    @field_validator("gradient", mode="before")
    @classmethod
    def _gradient_tag(cls, v: Any) -> Any:
        return gradient_tag(v)


class LogSpec(Strict):
    rollouts: NonNegInt = Field(4, description="rollouts written to MCAP")
    every: PositiveInt = Field(50, description="log training rollouts every k iterations")
    signals: list[Literal["state", "input", "disturbance", "qp", "loss", "estimate", "pose"]] = Field(
        default_factory=lambda: ["state", "input", "disturbance", "qp", "loss"]
    )
    tensorboard: bool = Field(False, description="also write TensorBoard event files (run/tensorboard/): scalars, learned parameters, figures")


class SweepSpec(Strict):
    """One parameter (`path` + `values`), a grid over several (`grid`), or `n` random points (`random`)."""

    path: str | None = Field(None, description="dotted path of the field to sweep, e.g. objective.over_plants.beta")
    values: list[Any] | None = Field(None, min_length=1, description="the values of `path`")
    grid: dict[str, list[Any]] | None = Field(None, description="dotted path -> values: every combination (a tensor grid)")
    random: dict[str, Dist] | None = Field(None, description="dotted path -> distribution: `n` points drawn independently")
    n: PositiveInt = Field(20, description="number of random points (with `random`)")
    seed: int = Field(0, description="seed of the random points")

    @model_validator(mode="after")
    def _one_form(self) -> SweepSpec:
        forms = [k for k, v in (("path/values", self.path), ("grid", self.grid), ("random", self.random)) if v is not None]
        if len(forms) != 1:
            raise ValueError(f"give exactly one of path + values, grid, random (got {', '.join(forms) or 'none'})")
        if (self.path is None) != (self.values is None):
            raise ValueError("path and values go together")
        for d in (self.grid, self.random):
            if d is not None and not d:
                raise ValueError("grid/random needs at least one dotted path")
        for k, v in (self.grid or {}).items():
            if not v:
                raise ValueError(f"grid.{k}: give at least one value")
        return self
