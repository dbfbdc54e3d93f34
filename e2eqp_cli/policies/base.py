"""The policy contract: an action u (M, nu) from an observation obs (M, n_obs).

A QP policy solves, for every batch member,

    z*(obs; θ) = argmin_z ½ zᵀ H z + qᵀ z   s.t.  G z ≤ h,  E z = b
    u          = C z* + d

`build` returns the QP data (H, q, G, h, E, b) as torch tensors (a matrix that does not depend
on the observation is unbatched, so the solver can factor it once), `readout` applies C, d, and
`to_cvxpy` states the very same problem as a DPP `cvxpy.Problem` (tests compare the two with
Clarabel; `e2eqp show` prints it).
"""

from __future__ import annotations

import math
import re
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch

from e2eqp_cli.errors import ShapeError, SpecError, did_you_mean

Tensor = torch.Tensor


from e2eqp_cli.policies.context import (  # noqa: E402,F401  (the construction side of the contract)
    BoundsSpec,
    BuildContext,
    PolicySpecBase,
    PredictionModel,
    disturbance_input_matrix,
)
from e2eqp_cli.qp._checks import QPData  # noqa: E402,F401  (one batch of QPs: the solver's own class)


@dataclass
class CvxpyForm:
    """The DPP statement of a policy's QP with the current θ filled in.

    Attributes:
        problem: the DPP `cp.Problem`.
        obs: `cp.Parameter` of shape (n_obs,); set `obs.value` and solve (None when a cvxpy-structure
            problem observes several parameters: then `obs_params` lists them and `solve` splits obs).
        z: the decision `cp.Variable` whose optimum equals the torch QP's z*.
        theta: name -> `cp.Parameter` holding θ (for the PD weights: a square-root factor F with
            weight = FᵀF, since a DPP quadratic form needs the parameter inside the norm).
    """

    problem: Any
    obs: Any
    z: Any
    theta: dict[str, Any] = field(default_factory=dict)
    obs_params: list | None = None  # (cvxpy structure) several observed parameters, filled in order

    def solve(self, obs, **kwargs):
        """z* (numpy) at one observation, solved by Clarabel."""
        import cvxpy as cp
        import numpy as np

        obs = np.asarray(obs, dtype=float).reshape(-1)
        if self.obs_params is None:
            self.obs.value = obs.reshape(self.obs.shape)
        else:
            off = 0
            for p in self.obs_params:
                s = int(np.prod(p.shape)) if p.shape else 1
                p.value = obs[off:off + s].reshape(p.shape) if p.shape else float(obs[off])
                off += s
        self.problem.solve(solver=cp.CLARABEL, **kwargs)
        if self.problem.status not in ("optimal", "optimal_inaccurate"):
            raise RuntimeError(f"cvxpy status {self.problem.status}")
        return np.asarray(self.z.value, dtype=float)


class Policy(torch.nn.Module):
    """Base of every policy: ``forward(obs (M, n_obs)) -> (u (M, nu), QPInfo | None)``."""

    structure: ClassVar[str]
    n_obs: int
    nu: int

    def learnable(self) -> dict[str, torch.nn.Parameter]:
        """The learned θ, name -> Parameter (everything else is a buffer)."""
        return {k: v for k, v in self.named_parameters() if v.requires_grad}

    def prediction_model(self) -> PredictionModel | None:
        """The linear model the policy predicts with, or None (a model-free structure)."""
        return None

    def describe(self) -> str:  # pragma: no cover - overridden
        return f"{self.structure} policy: {self.n_obs} observations -> {self.nu} inputs"

    def check_obs(self, obs: Tensor) -> Tensor:
        if not isinstance(obs, Tensor):
            raise ShapeError(f"obs: expected a torch.Tensor of shape (M, {self.n_obs}), got {type(obs).__name__}")
        if obs.ndim != 2 or obs.shape[1] != self.n_obs:
            raise ShapeError(
                f"obs: expected shape (M, {self.n_obs}) for the {self.structure} policy, got {tuple(obs.shape)}"
            )
        return obs.to(self.dtype)

    @contextmanager
    def rollout_scope(self):
        """θ is fixed during one closed-loop rollout: inside this scope a structure may compute
        its θ-only terms (H, the condensed maps, …) once, with their autograd graph, and reuse
        them at every step (`scoped`). The backward pass then runs through them once instead of
        once per step; the gradient is the same sum. Outside a scope nothing is cached; a scope
        opened inside another one shares it."""
        if getattr(self, "_scope", None) is not None:
            yield
            return
        self._scope = {}
        try:
            yield
        finally:
            self._scope = None

    def scoped(self, key: str, make):
        """`make()` once per rollout scope (and grad mode); every call outside a scope."""
        scope = getattr(self, "_scope", None)
        if scope is None:
            return make()
        k = (key, torch.is_grad_enabled())
        if k not in scope:
            scope[k] = make()
        return scope[k]

    @property
    def dtype(self) -> torch.dtype:
        for t in self.parameters():
            return t.dtype
        for t in self.buffers():
            return t.dtype
        return torch.float64


class QPPolicy(Policy):
    """A policy whose action is read out of the solution of a parametric QP."""

    solver_options: dict
    nz: int  # number of QP variables

    def build(self, obs: Tensor) -> QPData:
        raise NotImplementedError

    def readout(self, z: Tensor) -> Tensor:
        raise NotImplementedError

    def to_cvxpy(self) -> CvxpyForm:
        raise NotImplementedError

    def next_warm_start(self, info) -> Tensor | None:
        """Active-set guess for the next time step (default: this step's active set)."""
        return None if info is None else info.active

    def solve(self, obs: Tensor, warm_start=None):
        """(z*, info) for a batch of observations."""
        from e2eqp_cli.qp import solve_qp

        d = self.build(self.check_obs(obs))
        opts = getattr(self, "solver_options", None) or {}
        return solve_qp(*d.as_args(), warm_start=warm_start, return_info=True, **opts)

    def forward(self, obs: Tensor, warm_start=None):
        z, info = self.solve(obs, warm_start)
        return self.readout(z), info

    def fallback_input(self, M: int) -> Tensor:
        """The action for members whose QP failed: the readout of z = 0 (MPC: the operating input)."""
        with torch.no_grad():
            return self.readout(torch.zeros(M, self.nz, dtype=self.dtype))


# ------------------------------------------------------------------------- shared helpers
def reference_vector(ref, n: int, what: str, dtype=torch.float64) -> Tensor:
    """The spec's set-point (n,) (zeros when not given); a wrong length is a SpecError that says
    what the n values are (`what`)."""
    if ref is None:
        return torch.zeros(n, dtype=dtype)
    if len(ref) != n:
        raise SpecError(f"policy.reference: expected {n} values ({what}), got {len(ref)}")
    return torch.tensor(ref, dtype=dtype)


def as_matrix(v, n: int, what: str, dtype=torch.float64) -> Tensor:
    """A spec matrix (scalar ×I, list = diagonal, list of rows) as an (n, n) tensor."""
    if isinstance(v, (int, float)):
        return float(v) * torch.eye(n, dtype=dtype)
    if isinstance(v, (list, tuple)) and all(isinstance(a, (int, float)) for a in v):
        if len(v) != n:
            raise SpecError(f"{what}: a diagonal of length {len(v)} given, expected {n}")
        return torch.diag(torch.tensor(v, dtype=dtype))
    t = torch.as_tensor(v, dtype=dtype)
    if t.shape != (n, n):
        raise SpecError(f"{what}: expected a {n}×{n} matrix, got shape {tuple(t.shape)}")
    return t


def as_rect(v, rows: int, cols: int, what: str, dtype=torch.float64) -> Tensor:
    """A spec matrix that must be rows × cols (a scalar or a diagonal only when square)."""
    if isinstance(v, (int, float)) or (isinstance(v, (list, tuple)) and all(isinstance(a, (int, float)) for a in v)):
        if rows != cols:
            raise SpecError(f"{what}: expected a {rows}×{cols} matrix (list of rows), got {v!r}")
        return as_matrix(v, rows, what, dtype)
    t = torch.as_tensor(v, dtype=dtype)
    if t.shape != (rows, cols):
        raise SpecError(f"{what}: expected a {rows}×{cols} matrix, got shape {tuple(t.shape)}")
    return t


def state_indices(names: list[str], known: tuple[str, ...] | list[str], what: str) -> list[int]:
    """Indices of `names` in `known`; an unknown name is a SpecError with a suggestion."""
    known = list(known)
    out = []
    for nm in names:
        if nm not in known:
            raise SpecError(
                f"{what}: unknown state `{nm}`; known: {', '.join(known)}.{did_you_mean(nm, known)}"
            )
        out.append(known.index(nm))
    return out


_FEATURE = re.compile(r"^(sin|cos)\((\w+)\)$")


class FeatureMap(torch.nn.Module):
    """obs (M, nx) -> features (M, nf): a state name, or sin(name)/cos(name) for angles."""

    def __init__(self, features: list[str] | None, state_names: tuple[str, ...] | list[str]):
        super().__init__()
        names = list(state_names)
        self.names = list(features) if features else names
        kinds, idx = [], []
        for f in self.names:
            m = _FEATURE.match(f.replace(" ", ""))
            kind, nm = (m.group(1), m.group(2)) if m else ("id", f)
            if nm not in names:
                raise SpecError(
                    f"policy.features: unknown feature `{f}`; allowed: a state name ({', '.join(names)}) "
                    f"or sin(name)/cos(name).{did_you_mean(nm, names)}"
                )
            kinds.append(kind)
            idx.append(names.index(nm))
        self.identity = kinds == ["id"] * len(names) and idx == list(range(len(names)))
        self.register_buffer("idx", torch.tensor(idx, dtype=torch.long), persistent=False)
        self.register_buffer("is_sin", torch.tensor([k == "sin" for k in kinds]), persistent=False)
        self.register_buffer("is_cos", torch.tensor([k == "cos" for k in kinds]), persistent=False)
        self.n_in, self.n_out = len(names), len(self.names)

    def forward(self, x: Tensor) -> Tensor:
        if self.identity:
            return x
        v = x[:, self.idx]
        return torch.where(self.is_sin, torch.sin(v), torch.where(self.is_cos, torch.cos(v), v))

    def cvxpy_ok(self) -> bool:
        """The map is affine (no sin/cos), so a DPP form can take the raw observation."""
        return not bool(self.is_sin.any() or self.is_cos.any())

    def matrix(self, dtype=torch.float64) -> Tensor:
        """S with features = S x (only when `cvxpy_ok`)."""
        S = torch.zeros(self.n_out, self.n_in, dtype=dtype)
        S[torch.arange(self.n_out), self.idx] = 1.0
        return S


def pick_learned(
    learn: list[str] | None, allowed: list[str], default: list[str], structure: str
) -> list[str]:
    """Validate `policy.learn` against a structure's parameter names."""
    if learn is None:
        return list(default)
    for nm in learn:
        if nm not in allowed:
            raise SpecError(
                f"policy.learn: `{nm}` is not a parameter of the {structure} policy; "
                f"allowed: {', '.join(allowed)}.{did_you_mean(nm, allowed)}"
            )
    return list(learn)


class PDWeight(torch.nn.Module):
    """A positive-(semi)definite weight W (n, n).

    Learned: ``log_diag`` (W = diag(exp ℓ)) or ``cholesky`` (W = LLᵀ, L lower triangular with
    diagonal exp(ℓ)), so W is positive definite by construction. Fixed: a buffer (may be PSD).
    """

    def __init__(self, W0: Tensor, learn: bool, parametrization: str, what: str):
        super().__init__()
        n = W0.shape[0]
        self.n, self.learned, self.what = n, learn, what
        W0 = 0.5 * (W0 + W0.T)
        self.parametrization = parametrization if learn else "fixed"
        if not learn:
            self.register_buffer("W0", W0.clone())
            return
        if parametrization == "log_diag":
            off = W0 - torch.diag(torch.diagonal(W0))
            if off.abs().max() > 0:
                raise SpecError(
                    f"{what} is not diagonal, so `parametrization: log_diag` cannot represent it; "
                    "use `parametrization: cholesky`"
                )
            d = torch.diagonal(W0)
            if (d <= 0).any():
                raise SpecError(f"learned {what} must be positive definite, got diagonal {d.tolist()}")
            self.log_diag = torch.nn.Parameter(torch.log(d).clone())
        else:
            try:
                L = torch.linalg.cholesky(W0)
            except RuntimeError:
                raise SpecError(f"learned {what} must be positive definite (its Cholesky factor failed)") from None
            self.log_diag = torch.nn.Parameter(torch.log(torch.diagonal(L)).clone())
            self.lower = torch.nn.Parameter(torch.tril(L, -1).clone())
            self.register_buffer("strict_lower", torch.ones(n, n, dtype=W0.dtype).tril(-1), persistent=False)

    def forward(self) -> Tensor:
        if not self.learned:
            return self.W0
        if self.parametrization == "log_diag":
            return torch.diag(torch.exp(self.log_diag))
        L = self.factor_lower()
        return L @ L.T

    def factor_lower(self) -> Tensor:
        if self.parametrization == "log_diag":
            return torch.diag(torch.exp(0.5 * self.log_diag))
        return self.lower * self.strict_lower + torch.diag(torch.exp(self.log_diag))

    def sqrt_factor(self):
        """F (numpy) with W = FᵀF (for the DPP form)."""
        import numpy as np

        W = self().detach().double().numpy()
        w, V = np.linalg.eigh(0.5 * (W + W.T))
        return (V * np.sqrt(np.clip(w, 0, None))).T


def resolve_input_bounds(spec, plant, what: str, dtype=torch.float64) -> tuple[Tensor, Tensor]:
    """(lo, hi) (nu,) absolute input bounds from a BoundsSpec (±inf where not given)."""
    nu = plant.nu
    lo = torch.full((nu,), -math.inf, dtype=dtype)
    hi = torch.full((nu,), math.inf, dtype=dtype)
    if spec.from_plant:
        pb = plant.input_bounds()
        if pb is None:
            raise SpecError(f"{what}.from_plant: plant `{plant.name}` has no input bounds; give lo/hi")
        lo, hi = pb[0].to(dtype).clone(), pb[1].to(dtype).clone()
    for side, vals in (("lo", spec.lo), ("hi", spec.hi)):
        if vals is None:
            continue
        if len(vals) != nu:
            raise SpecError(f"{what}.{side}: expected {nu} values (one per input), got {len(vals)}")
        t = torch.tensor(vals, dtype=dtype)
        if side == "lo":
            lo = t
        else:
            hi = t
    if (lo > hi).any():
        raise SpecError(f"{what}: lo must be <= hi, got lo={lo.tolist()} hi={hi.tolist()}")
    return lo, hi
