"""The spec: one YAML file declares plant, sampling, policy (QP structure), estimator, objective,
training, evaluation, logging and sweeps. Strict pydantic models; every field is described.

Plant parameters are validated against the plant's own `Params` model, imported lazily (the plant
registry needs torch; this module must stay torch-free at import time).
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator

from e2eqp_cli.errors import did_you_mean
from e2eqp_cli.spec.types import Dist, Matrix, NonNegInt, PathError, PositiveInt, RiskOp, Strict

STRUCTURES = ("projection", "mlp", "mpc", "deepc", "cvxpy", "linear_gain")
ESTIMATORS = ("none", "luenberger", "history")
DISTURBANCES = ("none", "gaussian", "constant", "sinusoid_bank", "wind")
LOSSES = ("quadratic", "gain_ratio", "touchdown")


def _check_tag(v: Any, key: str, allowed: tuple[str, ...], what: str, default: str | None = None) -> Any:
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


def _tag_or_raise(v: Any, key: str, allowed: tuple[str, ...], what: str, default: str | None) -> Any:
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
            if name not in cls.randomizable:
                known = list(cls.randomizable)
                raise PathError(
                    ("randomize", name),
                    f"`{self.kind}` cannot randomize `{name}`; allowed: "
                    f"{', '.join(known) or '(none)'}.{did_you_mean(name, known)}",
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


def _clean(msg: str) -> str:
    return msg.removeprefix("Value error, ")


def _given(e: dict) -> str:
    return f" (given: {e['input']!r})" if "input" in e and not isinstance(e["input"], dict) else ""


# --------------------------------------------------------------------------------- disturbance
class NoDisturbance(Strict):
    kind: Literal["none"] = "none"


class GaussianDisturbance(Strict):
    """w_t ~ N(0, std²) i.i.d. per channel and step."""

    kind: Literal["gaussian"]
    std: float | list[float] = Field(description="standard deviation (scalar or per channel)")


class ConstantDisturbance(Strict):
    """A constant w per rollout: each channel drawn from its distribution."""

    kind: Literal["constant"]
    value: list[Dist] | Dist = Field(description="distribution per channel (or one for all)")


class SinusoidBank(Strict):
    """One rollout per frequency ω_j on a uniform grid of [lo, hi] rad/sample:
    w_k = amplitude · cos(ω_j k + phase) along `direction`. Used by the H2/H∞-type objectives."""

    kind: Literal["sinusoid_bank"]
    n_frequencies: Annotated[int, Field(ge=2)] = Field(64, description="number of frequencies on the grid")
    omega_range: tuple[float, float] = Field((0.0, math.pi), description="frequency range in rad/sample")
    amplitude: Annotated[float, Field(gt=0)] = 1.0
    phase: float = Field(0.0, description="phase (rad) of every sinusoid")
    direction: list[float] | None = Field(None, description="unit direction in w-space (default: first channel)")

    @field_validator("omega_range")
    @classmethod
    def _range(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not (0 <= v[0] < v[1] <= math.pi + 1e-12):
            raise ValueError(f"need 0 <= lo < hi <= pi, got [{v[0]:g}, {v[1]:g}]")
        return v


class WindDisturbance(Strict):
    """Mean wind of random horizontal direction and magnitude plus an Ornstein–Uhlenbeck gust."""

    kind: Literal["wind"]
    speed: Dist = Field(description="mean wind speed (m/s) per rollout")
    direction: Dist = Field(description="wind heading (rad) in the horizontal plane per rollout")
    gust_std: Annotated[float, Field(ge=0)] = Field(0.0, description="stationary std of each gust component (m/s)")
    gust_tau: Annotated[float, Field(gt=0)] = Field(1.0, description="gust correlation time (s)")


Disturbance = Annotated[
    NoDisturbance | GaussianDisturbance | ConstantDisturbance | SinusoidBank | WindDisturbance,
    Field(discriminator="kind"),
]


# -------------------------------------------------------------------------------------- policy
class ModelSpec(Strict):
    """Prediction model of a model-based QP: given matrices, or the plant's linearization at a
    named operating point (optionally a named reduced model of the plant, e.g. the lander's rigid
    body), restricted to a subset of state coordinates."""

    source: Literal["plant", "matrices"] = "plant"
    operating_point: str | None = Field(None, description="named operating point of the plant")
    reduced: str | None = Field(None, description="a reduced model the plant provides (e.g. `rigid`, `hover`)")
    states: list[str] | None = Field(None, description="plant state names kept in the model (default: all)")
    A: Matrix | None = None
    B: Matrix | None = None
    learn: list[Literal["A", "B"]] = Field(default_factory=list, description="model matrices that are learned")

    @model_validator(mode="after")
    def _check(self) -> ModelSpec:
        if self.source == "matrices" and (self.A is None or self.B is None):
            raise ValueError("source: matrices needs A and B")
        return self


class CostSpec(Strict):
    """Initial QP cost weights. Q, R, P: scalar, diagonal list or full matrix; P may be `dare`."""

    Q: Matrix = 1.0
    R: Matrix = 1.0
    P: Matrix | Literal["dare", "Q"] = "dare"
    parametrization: Literal["log_diag", "cholesky"] = Field(
        "log_diag", description="positive-definite parametrization of learned weights"
    )


class BoundsSpec(Strict):
    """Box bounds; `plant` takes the plant's actuator limits."""

    lo: list[float] | None = None
    hi: list[float] | None = None
    from_plant: bool = Field(False, description="use the plant's input bounds")


class SoftStateBounds(Strict):
    states: list[str]
    lo: list[float]
    hi: list[float]
    slack_weight: Annotated[float, Field(gt=0)] = 1e3


class _PolicyBase(Strict):
    learn: list[str] | None = Field(None, description="names of learned parameters (default: the structure's usual set)")
    features: list[str] | None = Field(
        None, description="observation features: state names, or sin(name)/cos(name) for angles"
    )


class ProjectionPolicy(_PolicyBase):
    """z* = argmin_{z≥0} ½‖z − (W1 x + b1)‖², u = W2 z* + b2 (≡ one-hidden-layer ReLU)."""

    structure: Literal["projection"]
    hidden: PositiveInt = 64
    init_scale: Annotated[float, Field(gt=0)] = 1.0
    output_scale: Annotated[float, Field(gt=0)] = Field(1.0, description="u = output_scale·(W2 z + b2)")
    input_bounds: BoundsSpec | None = Field(None, description="clip the action to these bounds (saturation)")


class MLPPolicy(ProjectionPolicy):
    """u = W2 relu(W1 x + b1) + b2, same parameter layout as `projection`."""

    structure: Literal["mlp"]  # type: ignore[assignment]


class MPCPolicy(_PolicyBase):
    """Condensed trajectory-optimization QP over the horizon N on a linear model."""

    structure: Literal["mpc"]
    horizon: PositiveInt = Field(10, description="MPC horizon N (steps)")
    model: ModelSpec = Field(default_factory=ModelSpec)
    cost: CostSpec = Field(default_factory=CostSpec)
    input_bounds: BoundsSpec | None = None
    state_bounds: SoftStateBounds | None = None
    reference: list[float] | None = Field(None, description="set-point in model coordinates (default 0)")
    disturbance_input: bool = Field(False, description="offset-free: the estimator's disturbance enters the prediction")


class DeePCData(Strict):
    length: PositiveInt = Field(200, description="samples of the exciting experiment")
    excitation: Literal["prbs", "gaussian", "uniform"] = "prbs"
    amplitude: Annotated[float, Field(gt=0)] = 1.0
    noise_std: Annotated[float, Field(ge=0)] = 0.0
    seed: int = 0


class DeePCPolicy(_PolicyBase):
    """Data-enabled predictive control from Hankel matrices of generated input-output data."""

    structure: Literal["deepc"]
    T_ini: PositiveInt = 4
    horizon: PositiveInt = 10
    data: DeePCData = Field(default_factory=DeePCData)
    Q: Matrix = 1.0
    R: Matrix = 0.1
    lambda_g: Annotated[float, Field(gt=0)] = 1.0
    lambda_y: Annotated[float, Field(gt=0)] = 1e3
    reference: list[float] | None = None
    input_bounds: BoundsSpec | None = None


class CvxpyPolicy(_PolicyBase):
    """A user's DPP QP in cvxpy: `problem: path/to/file.py:function` returning
    (problem, {name: Parameter}, output Variable)."""

    structure: Literal["cvxpy"]
    problem: str = Field(description="`path/to/file.py:function`, relative to the spec file")
    theta: list[str] = Field(description="cvxpy parameter names that are learned")
    observation: list[str] = Field(description="cvxpy parameter names filled from the observation, in order")
    init: dict[str, Matrix] = Field(default_factory=dict, description="initial values of the θ parameters")

    @field_validator("problem")
    @classmethod
    def _ref(cls, v: str) -> str:
        if ":" not in v or not v.split(":", 1)[0].endswith(".py"):
            raise ValueError(f"expected `path/to/file.py:function`, got `{v}`")
        return v


class LinearGainPolicy(_PolicyBase):
    """u = −K x with K from a baseline (lqr, hinf, lmi) or given."""

    structure: Literal["linear_gain"]
    K: Matrix | Literal["lqr", "hinf", "lmi"] = "lqr"


Policy = Annotated[
    ProjectionPolicy | MLPPolicy | MPCPolicy | DeePCPolicy | CvxpyPolicy | LinearGainPolicy,
    Field(discriminator="structure"),
]


# ----------------------------------------------------------------------------------- estimator
class NoEstimator(Strict):
    kind: Literal["none"] = "none"


class LuenbergerEstimator(Strict):
    """[x; c]⁺ = [[A, E], [0, I]][x; c] + [B; 0]u + [L_x; L_c](y − ŷ), E = [0; dt·I]."""

    kind: Literal["luenberger"]
    L_x: Matrix = Field(0.5, description="initial state-correction gain (scalar, diagonal or matrix)")
    L_c: Matrix = Field(1.0, description="initial disturbance-correction gain")
    learn: bool = True
    measurement_noise: Annotated[float, Field(ge=0)] = Field(0.0, description="std of noise on y")


class HistoryEstimator(Strict):
    """The last T_ini inputs and outputs (for DeePC)."""

    kind: Literal["history"]
    T_ini: PositiveInt = 4
    measurement_noise: Annotated[float, Field(ge=0)] = 0.0


Estimator = Annotated[NoEstimator | LuenbergerEstimator | HistoryEstimator, Field(discriminator="kind")]


# ----------------------------------------------------------------------------------- objective
class QuadraticLoss(Strict):
    """J = Σ_t (x_t − r)ᵀQ(x_t − r) + (u_t − u_ref)ᵀR(u_t − u_ref) + terminal, angles wrapped."""

    kind: Literal["quadratic"] = "quadratic"
    Q: Matrix = 1.0
    R: Matrix = 0.0
    reference: list[float] | None = None
    input_reference: list[float] | Literal["operating_point"] | None = None
    wrap: list[str] = Field(default_factory=list, description="state names that are angles (wrapped to (−π, π])")
    terminal: Matrix | Literal["dare", "none"] = Field("none", description="terminal weight P_f (or the DARE cost-to-go)")
    terminal_operating_point: str | None = Field(None, description="operating point for a `dare` terminal cost")
    terminal_gate: float | None = Field(
        None, description="apply the dare cost-to-go only within this wrapped angle distance of the reference"
    )
    discard: NonNegInt = Field(0, description="initial steps left out of the sum")
    scale: Annotated[float, Field(gt=0)] = 1.0


class GainRatioLoss(Strict):
    """G = Σ_k ‖e_k‖² / Σ_k ‖w_k‖², e_k = [Q_e^{1/2} x_k; R_e^{1/2} u_k], after `discard` steps."""

    kind: Literal["gain_ratio"]
    Q_e: Matrix = 1.0
    R_e: Matrix = 1.0
    discard: NonNegInt = Field(0, description="transient steps left out of both sums")


class TouchdownLoss(Strict):
    """Landing at touchdown (plants with ground contact; e2eqp_cli/plants/touchdown.py): running cost
    while airborne + weighted squares of the touchdown state + w_alt z_c(x_T)² if still flying at T."""

    kind: Literal["touchdown"]
    target: float = Field(0.0, description="horizontal position y of the landing target in m")
    position: Annotated[float, Field(ge=0)] = Field(1.0, description="weight on (y_td − target)², 1/m²")
    vertical_speed: Annotated[float, Field(ge=0)] = Field(1.0, description="weight on ż_td², s²/m²")
    horizontal_speed: Annotated[float, Field(ge=0)] = Field(1.0, description="weight on ẏ_td², s²/m²")
    tilt: Annotated[float, Field(ge=0)] = Field(1.0, description="weight on φ_td², 1/rad²")
    tilt_rate: Annotated[float, Field(ge=0)] = Field(1.0, description="weight on φ̇_td², s²/rad²")
    not_landed: Annotated[float, Field(ge=0)] = Field(1.0, description="weight on the footpad altitude² at T of a vehicle that has not touched down, 1/m²")
    Q: Matrix = Field(0.0, description="running state weight (airborne steps), state error to [target, 0, ...]")
    R: Matrix = Field(0.0, description="running input weight (airborne steps)")
    input_reference: list[float] | Literal["operating_point"] | None = None
    operating_point: str = Field("hover", description="operating point of `input_reference: operating_point`")
    scale: Annotated[float, Field(gt=0)] = 1.0


Loss = Annotated[QuadraticLoss | GainRatioLoss | TouchdownLoss, Field(discriminator="kind")]


class ObjectiveSpec(Strict):
    horizon: PositiveInt = Field(description="rollout horizon T (control steps)")

    @field_validator("loss", mode="before")
    @classmethod
    def _loss_tag(cls, v: Any) -> Any:
        return _tag_or_raise(v, "kind", LOSSES, "loss kind", "quadratic")

    loss: Loss = Field(default_factory=QuadraticLoss)
    over_disturbances: RiskOp = Field(default_factory=RiskOp, description="ρ_w over the rollouts of one plant")
    over_plants: RiskOp = Field(default_factory=RiskOp, description="ρ_p over plant instances")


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


class EvalSpec(Strict):
    fleet: PositiveInt = 256
    seed: int = 12345
    horizon: PositiveInt | None = Field(None, description="rollout horizon (default: the objective's)")
    randomize: dict[str, Dist] | None = Field(None, description="plant dispersion for evaluation (default: training's)")
    disturbance: Disturbance | None = Field(None, description="disturbance for evaluation (default: training's)")
    initial_state: InitialState | None = None
    metrics: list[str] = Field(default_factory=list, description="experiment metrics (e.g. landing, cartpole_upright)")
    radii: list[float] = Field(default_factory=lambda: [0.5, 1, 2, 5, 10], description="landing radii (m)")


class LogSpec(Strict):
    rollouts: NonNegInt = Field(4, description="rollouts written to MCAP")
    every: PositiveInt = Field(50, description="log training rollouts every k iterations")
    signals: list[Literal["state", "input", "disturbance", "qp", "loss", "estimate", "pose"]] = Field(
        default_factory=lambda: ["state", "input", "disturbance", "qp", "loss"]
    )


class SweepSpec(Strict):
    path: str = Field(description="dotted path of the field to sweep, e.g. objective.over_plants.beta")
    values: list[Any] = Field(min_length=1)


class Spec(Strict):
    """An experiment."""

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$", description="run name (directory under runs/)")
    description: str = ""
    seed: int = 0
    dtype: Literal["float64", "float32"] = "float64"
    plant: PlantSpec
    initial_state: InitialState = Field(default_factory=InitialState)
    disturbance: Disturbance = Field(default_factory=NoDisturbance)
    policy: Policy
    estimator: Estimator = Field(default_factory=NoEstimator)
    objective: ObjectiveSpec
    train: TrainSpec = Field(default_factory=TrainSpec)
    eval: EvalSpec = Field(default_factory=EvalSpec)
    log: LogSpec = Field(default_factory=LogSpec)
    sweep: SweepSpec | None = None

    @field_validator("policy", mode="before")
    @classmethod
    def _policy_tag(cls, v: Any) -> Any:
        return _tag_or_raise(v, "structure", STRUCTURES, "policy structure", None)

    @field_validator("estimator", mode="before")
    @classmethod
    def _estimator_tag(cls, v: Any) -> Any:
        return _tag_or_raise(v, "kind", ESTIMATORS, "estimator kind", "none")

    @field_validator("disturbance", mode="before")
    @classmethod
    def _disturbance_tag(cls, v: Any) -> Any:
        return _tag_or_raise(v, "kind", DISTURBANCES, "disturbance kind", "none")

    @model_validator(mode="after")
    def _cross(self) -> Spec:
        from e2eqp_cli.plants import PLANTS

        cls = PLANTS[self.plant.kind]
        states = list(cls.state_names)
        checks = [(("initial_state", "states", n), n) for n in self.initial_state.states]
        if self.eval.initial_state is not None:
            checks += [(("eval", "initial_state", "states", n), n) for n in self.eval.initial_state.states]
        if self.objective.loss.kind == "quadratic":
            checks += [(("objective", "loss", "wrap"), n) for n in self.objective.loss.wrap]
        for path, n in checks:
            if n not in states:
                raise PathError(path, f"`{self.plant.kind}` has no state `{n}`; states: {', '.join(states)}.{did_you_mean(n, states)}")
        for n in self.eval.randomize or {}:
            if n not in cls.randomizable:
                known = list(cls.randomizable)
                raise PathError(("eval", "randomize", n), f"`{self.plant.kind}` cannot randomize `{n}`; allowed: {', '.join(known) or '(none)'}.{did_you_mean(n, known)}")
        if self.sweep is not None:
            try:
                _resolve_path(self, self.sweep.path)
            except ValueError as exc:
                raise PathError(("sweep", "path"), str(exc)) from None
        return self


def _resolve_path(spec: Spec, path: str) -> Any:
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
