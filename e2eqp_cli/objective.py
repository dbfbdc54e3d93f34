"""The objective: `spec.objective` → L, the one home of the training loss.

    J_i = loss(trajectory_i)                      per rollout (a registered loss kind)
    J̃_i = J_i, or the worst finite J when rollout i failed (no gradient, no NaN)
    L   = ρ_p({ρ_w({J̃_ij}_j)}_i)                  the paper's two-knob nesting (eq. two_knob)

`Objective(spec.objective, plant, dtype)(trajectory, batch) -> (L, J, n_failed)` is what training,
evaluation, the experiments and bench/ call. Losses are registered by kind next to their spec
model (`register_loss`), so that the schema's `objective.loss` union, `validate --explain` and the
"did you mean" of an unknown kind all come from `LOSSES`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any, Literal, NamedTuple

import torch
from pydantic import Field

from e2eqp_cli import risk
from e2eqp_cli.config.types import Matrix, NonNegInt, Strict
from e2eqp_cli.errors import SpecError, did_you_mean


@dataclass(frozen=True)
class LossKind:
    """A registered loss: its spec model (the YAML section) and the class that computes J."""

    name: str
    spec: type
    impl: type


LOSSES: dict[str, LossKind] = {}


def register_loss(name: str, spec: type, impl: type) -> None:
    """Register a loss kind: `spec` is the strict pydantic model of `objective.loss` (its `kind`
    field a Literal of `name`), `impl(spec, plant, dtype)` returns J (B,) when called on a
    trajectory."""
    LOSSES[name] = LossKind(name, spec, impl)
    from e2eqp_cli.config import registry

    registry.changed()


# ------------------------------------------------------------------------------------- helpers
def as_matrix(value, n: int, dtype, device=None, *, field: str = "matrix") -> torch.Tensor:
    """Spec matrix -> (n, n): scalar × I, list -> diag, rows -> matrix."""
    t = torch.as_tensor(value, dtype=dtype, device=device)
    if t.dim() == 0:
        return t * torch.eye(n, dtype=dtype, device=device)
    if t.dim() == 1:
        if t.numel() != n:
            raise SpecError(f"{field}: expected a scalar, a diagonal of {n} values or a {n}×{n} matrix, got {t.numel()} values")
        return torch.diag(t)
    if tuple(t.shape) != (n, n):
        raise SpecError(f"{field}: expected a {n}×{n} matrix, got {tuple(t.shape)}")
    return t


def sqrtm_psd(M: torch.Tensor) -> torch.Tensor:
    evals, evecs = torch.linalg.eigh(M)
    return evecs @ torch.diag(evals.clamp_min(0).sqrt()) @ evecs.T


def gain_ratio(e: torch.Tensor, w: torch.Tensor, discard: int = 0) -> torch.Tensor:
    """G = Σ_k ‖e_k‖² / Σ_k ‖w_k‖² per rollout, for e (T, B, ne), w (T, B, nw), after `discard` steps."""
    num = (e[discard:] ** 2).sum(dim=(0, 2))
    den = (w[discard:] ** 2).sum(dim=(0, 2))
    return num / den.clamp_min(torch.finfo(w.dtype).tiny)


def finite_or_masked(J: torch.Tensor, failed: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Replace the losses of failed (or non-finite) rollouts by the detached worst finite loss, so
    they carry no gradient and no NaN, and say how many there were."""
    bad = failed | ~torch.isfinite(J)
    n_bad = int(bad.sum())
    if n_bad == 0:
        return J, 0
    good = J.detach()[~bad]
    fill = good.max() if good.numel() else torch.tensor(math.inf, dtype=J.dtype)
    return torch.where(bad, fill.to(J), J), n_bad


# -------------------------------------------------------------------------------- the losses
class QuadraticLossSpec(Strict):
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


class QuadraticLoss:
    """Per-rollout quadratic tracking cost J_i (B,) of a trajectory."""

    def __init__(self, cfg: QuadraticLossSpec, plant, dtype=torch.float64):
        self.cfg = c = cfg
        self.kind = c.kind
        nx, nu = plant.nx, plant.nu
        self.Q = as_matrix(c.Q, nx, dtype, field="objective.loss.Q")
        self.R = as_matrix(c.R, nu, dtype, field="objective.loss.R")
        names = list(plant.state_names)
        for n in c.wrap:
            if n not in names:
                raise SpecError(f"objective.loss.wrap: `{plant.name}` has no state `{n}`; states: {', '.join(names)}.{did_you_mean(n, names)}")
        self.wrap = torch.tensor([names.index(n) for n in c.wrap], dtype=torch.long)
        ref = torch.zeros(nx, dtype=dtype) if c.reference is None else torch.as_tensor(c.reference, dtype=dtype)
        if ref.numel() != nx:
            raise SpecError(f"objective.loss.reference: expected {nx} values (states of `{plant.name}`), got {ref.numel()}")
        self.ref = ref
        if c.input_reference == "operating_point":
            op = c.terminal_operating_point or _only_operating_point(plant)
            self.uref = torch.as_tensor(_operating_point(plant, op, "objective.loss.terminal_operating_point")[1], dtype=dtype)
        elif c.input_reference is None:
            self.uref = torch.zeros(nu, dtype=dtype)
        else:
            self.uref = torch.as_tensor(c.input_reference, dtype=dtype)
            if self.uref.numel() != nu:
                raise SpecError(f"objective.loss.input_reference: expected {nu} values (inputs of `{plant.name}`), got {self.uref.numel()}")
        self.P = None
        if c.terminal == "dare":
            if c.terminal_operating_point is None:
                raise SpecError("objective.loss.terminal: `dare` needs objective.loss.terminal_operating_point")
            import numpy as np
            import scipy.linalg

            x0, u0 = _operating_point(plant, c.terminal_operating_point, "objective.loss.terminal_operating_point")
            A, Bm, _ = plant.linearize(torch.as_tensor(x0, dtype=torch.float64), torch.as_tensor(u0, dtype=torch.float64))
            Rm = self.R.numpy() if float(self.R.abs().sum()) > 0 else np.eye(nu)
            P = scipy.linalg.solve_discrete_are(A.numpy(), Bm.numpy(), self.Q.numpy(), Rm)
            self.P = torch.as_tensor(P, dtype=dtype)
        elif c.terminal != "none":
            self.P = as_matrix(c.terminal, nx, dtype, field="objective.loss.terminal")

    def error(self, x: torch.Tensor) -> torch.Tensor:
        e = x - self.ref.to(x)
        if self.wrap.numel():
            ew = e[..., self.wrap]
            e = e.clone()
            e[..., self.wrap] = torch.atan2(torch.sin(ew), torch.cos(ew))
        return e

    def __call__(self, traj) -> torch.Tensor:
        c = self.cfg
        x, u = traj.x, traj.u
        T = u.shape[0]
        ex = self.error(x[c.discard:T])
        du = u[c.discard:] - self.uref.to(u)
        J = torch.einsum("tbi,ij,tbj->b", ex, self.Q.to(x), ex) + torch.einsum("tbi,ij,tbj->b", du, self.R.to(x), du)
        if self.P is not None:
            eT = self.error(x[T])
            term = torch.einsum("bi,ij,bj->b", eT, self.P.to(x), eT)
            if c.terminal_gate is not None and self.wrap.numel():
                near = eT[:, self.wrap].abs().amax(dim=1) < c.terminal_gate
                term = torch.where(near, term, torch.zeros_like(term))
            J = J + term
        return c.scale * J


class GainRatioLossSpec(Strict):
    """G = Σ_k ‖e_k‖² / Σ_k ‖w_k‖², e_k = [Q_e^{1/2} x_k; R_e^{1/2} u_k], after `discard` steps."""

    kind: Literal["gain_ratio"]
    Q_e: Matrix = 1.0
    R_e: Matrix = 1.0
    discard: NonNegInt = Field(0, description="transient steps left out of both sums")


class GainRatioLoss:
    """Per-rollout energy gain of the performance output over the disturbance."""

    def __init__(self, cfg: GainRatioLossSpec, plant, dtype=torch.float64):
        self.cfg = cfg
        self.kind = cfg.kind
        self.Qh = sqrtm_psd(as_matrix(cfg.Q_e, plant.nx, dtype, field="objective.loss.Q_e"))
        self.Rh = sqrtm_psd(as_matrix(cfg.R_e, plant.nu, dtype, field="objective.loss.R_e"))

    def __call__(self, traj) -> torch.Tensor:
        x, u = traj.x, traj.u
        e = torch.cat([x[:-1] @ self.Qh.to(x).T, u @ self.Rh.to(x).T], dim=-1)
        return gain_ratio(e, traj.w, self.cfg.discard)


def _only_operating_point(plant) -> str:
    """The plant's operating point when it has exactly one (the input reference needs a name otherwise)."""
    names = list(plant.operating_points())
    if len(names) != 1:
        raise SpecError(
            "objective.loss.input_reference: `operating_point` needs objective.loss.terminal_operating_point "
            f"to say which one; `{plant.name}` has {', '.join(names) or 'none'}"
        )
    return names[0]


def _operating_point(plant, name: str, field: str):
    try:
        return plant.operating_point(name)
    except SpecError as exc:
        raise SpecError(f"{field}: {exc}") from None


register_loss("quadratic", QuadraticLossSpec, QuadraticLoss)
register_loss("gain_ratio", GainRatioLossSpec, GainRatioLoss)


def _env_return_loss(cfg, plant, dtype=torch.float64):
    """J from an environment's rewards (`return`, plants/gym_env.py; imported when used)."""
    from e2eqp_cli.plants.gym_env import ReturnLoss

    return ReturnLoss(cfg, plant, dtype)


def _register_return() -> None:
    from e2eqp_cli.blackbox_spec import ReturnLossSpec

    register_loss("return", ReturnLossSpec, _env_return_loss)


_register_return()


def _register_touchdown() -> None:  # the lander's loss at touchdown, beside its event (plants/touchdown.py)
    import e2eqp_cli.plants.touchdown  # noqa: F401 - registers `touchdown`


_register_touchdown()


def make_loss(cfg, plant, dtype=torch.float64):
    """The per-rollout loss of a spec's `objective.loss` section."""
    try:
        kind = LOSSES[cfg.kind]
    except KeyError:
        known = list(LOSSES)
        raise SpecError(f"objective.loss.kind: unknown `{cfg.kind}`; known: {', '.join(known)}.{did_you_mean(str(cfg.kind), known)}") from None
    return kind.impl(cfg, plant, dtype)


# ---------------------------------------------------------------------------------- objective
class Objective:
    """L = ρ_p(ρ_w(J̃)) of a batch of rollouts, J̃ the per-rollout losses with failures masked.

    Args:
        cfg: the spec's `objective` section (loss, over_disturbances, over_plants, horizon).
        plant: the plant (names and sizes the loss checks against).
    Call: `objective(traj, batch) -> (L, J, n_failed)`: L a scalar, J (B,) the raw per-rollout
    losses (NaN where a rollout diverged), n_failed the rollouts masked out of L's gradient.
    """

    def __init__(self, cfg, plant, dtype=torch.float64):
        self.cfg = cfg
        self.loss = make_loss(cfg.loss, plant, dtype)
        self.over_disturbances = cfg.over_disturbances
        self.over_plants = cfg.over_plants
        discard = getattr(cfg.loss, "discard", 0)
        if discard >= cfg.horizon:
            raise SpecError(f"objective.loss.discard: {discard} must be less than objective.horizon ({cfg.horizon}): nothing would be left to sum")

    def per_rollout(self, traj) -> torch.Tensor:
        """J (B,) of every rollout."""
        return self.loss(traj)

    def reduce(self, J: torch.Tensor, failed: torch.Tensor, n_plants: int, n_rollouts: int) -> tuple[torch.Tensor, int]:
        Jm, n_bad = finite_or_masked(J, failed)
        L = risk.nested(Jm.reshape(n_plants, n_rollouts), self.over_disturbances, self.over_plants)
        return L, n_bad

    def __call__(self, traj, batch) -> tuple[torch.Tensor, torch.Tensor, int]:
        J = self.per_rollout(traj)
        L, n_bad = self.reduce(J, traj.failed, batch.n_plants, batch.n_rollouts)
        return L, J, n_bad


class BatchLoss(NamedTuple):
    """One batch's closed loop, reduced: L (scalar), J (B,) per rollout, the trajectory, and the
    number of failed rollouts (masked out of L)."""

    L: torch.Tensor
    J: torch.Tensor
    traj: Any
    n_failed: int


def batch_loss(exp, batch, T: int) -> BatchLoss:
    """Roll the experiment's closed loop out on `batch` for T steps and reduce:
    (L, J (B,), trajectory, n_failed)."""
    from e2eqp_cli.rollout import rollout

    traj = rollout(exp.plant, exp.policy, exp.estimator, batch, T)
    L, J, n_bad = exp.objective(traj, batch)
    return BatchLoss(L, J, traj, n_bad)


__all__ = [
    "LOSSES", "BatchLoss", "GainRatioLoss", "GainRatioLossSpec", "Objective", "QuadraticLoss", "QuadraticLossSpec",
    "as_matrix", "batch_loss", "finite_or_masked", "gain_ratio", "make_loss", "register_loss",
]
