"""A user's own DPP QP written in cvxpy, as a trainable policy.

The spec names a file and function, `problem: path/to/file.py:function`; the function returns
``(problem, {name: cp.Parameter}, u)`` with `u` the cvxpy Variable whose optimal value is the
action (plant.nu entries). `theta` names the learned parameters (initial values: `init`, else the
parameter's own value) and `observation` the ones filled from the observation, in order (their
sizes add up to n_obs). `qp/compile.py` turns the problem into affine maps π → (H, q, G, h, E, b)
of π = [θ; obs]; the QP's variable z is cvxpy's canonical variable (the user's variables plus the
auxiliary ones cvxpy introduces), and u = C z picks the output variable out of it.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import Field, field_validator

from e2eqp_cli.config.types import Matrix
from e2eqp_cli.errors import SpecError, did_you_mean
from e2eqp_cli.policies.base import CvxpyForm, PolicySpecBase, QPData, QPPolicy


class CvxpySpec(PolicySpecBase):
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

Tensor = torch.Tensor


def load_problem(ref: str, base_dir: Path):
    """Call `path/to/file.py:function` (relative to base_dir) and check what it returns."""
    import cvxpy as cp

    path_s, func = ref.rsplit(":", 1)
    path = Path(path_s)
    if not path.is_absolute():
        path = Path(base_dir) / path
    if not path.is_file():
        raise SpecError(f"policy.problem: file `{path}` not found (paths are relative to the spec file)")
    mod_spec = importlib.util.spec_from_file_location(f"e2eqp_user_problem_{abs(hash(str(path)))}", path)
    mod = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(mod)
    fn = getattr(mod, func, None)
    if not callable(fn):
        known = [k for k, v in vars(mod).items() if callable(v) and not k.startswith("_")]
        raise SpecError(f"policy.problem: `{path.name}` has no function `{func}`.{did_you_mean(func, known)}")
    out = fn()
    if not (isinstance(out, tuple) and len(out) == 3 and isinstance(out[0], cp.Problem)
            and isinstance(out[1], dict) and isinstance(out[2], cp.Variable)):
        raise SpecError(
            f"policy.problem: `{func}` must return (cvxpy.Problem, {{name: cvxpy.Parameter}}, output cvxpy.Variable), "
            f"got {type(out).__name__}"
        )
    return out


class CvxpyQPPolicy(QPPolicy):
    structure = "cvxpy"

    def __init__(self, spec, plant, *, obs_kind: str = "state", dtype=torch.float64, base_dir: Path = Path(".")):
        super().__init__()
        from e2eqp_cli.qp.compile import compile_qp

        if spec.features is not None:
            raise SpecError("policy.features: a cvxpy policy takes the observation as its parameters; features are not supported")
        problem, named, out = load_problem(spec.problem, base_dir)
        known = list(named)
        for field, names in (("theta", spec.theta), ("observation", spec.observation)):
            for nm in names:
                if nm not in named:
                    raise SpecError(
                        f"policy.{field}: `{nm}` is not a parameter the problem returns; known: "
                        f"{', '.join(known)}.{did_you_mean(nm, known)}"
                    )
        both = set(spec.theta) & set(spec.observation)
        if both:
            raise SpecError(f"policy.theta and policy.observation both name {', '.join(sorted(both))}")
        learn = spec.learn if spec.learn is not None else list(spec.theta)
        for nm in learn:
            if nm not in spec.theta:
                raise SpecError(
                    f"policy.learn: `{nm}` is not one of policy.theta ({', '.join(spec.theta)}).{did_you_mean(nm, spec.theta)}"
                )
        for nm in spec.theta:
            if not nm.isidentifier():
                raise SpecError(f"policy.theta: parameter name `{nm}` must be a Python identifier")
        self.problem, self.out_var = problem, out
        self.theta_names, self.obs_names = list(spec.theta), list(spec.observation)
        tparams = [named[k] for k in self.theta_names]
        oparams = [named[k] for k in self.obs_names]
        self.n_obs = sum(int(np.prod(p.shape)) if p.shape else 1 for p in oparams)
        self.nu = int(out.size)
        if self.nu != plant.nu:
            raise SpecError(f"policy.problem: the output variable has {self.nu} entries, the plant has {plant.nu} inputs")
        if obs_kind == "state" and self.n_obs != plant.nx:
            raise SpecError(
                f"policy.observation: the observed parameters have {self.n_obs} entries in all, "
                f"the plant state has {plant.nx}"
            )
        self.theta = torch.nn.ParameterDict()
        for nm, p in zip(self.theta_names, tparams, strict=False):
            if nm in spec.init:
                v = np.asarray(spec.init[nm], dtype=float)
                if v.shape != p.shape and v.size == int(np.prod(p.shape)):
                    v = v.reshape(p.shape)
                if v.ndim == 1 and len(p.shape) == 2 and p.shape[0] == p.shape[1] == v.size:
                    v = np.diag(v)
                if v.shape != p.shape:
                    raise SpecError(f"policy.init.{nm}: expected shape {p.shape}, got {v.shape}")
            elif p.value is not None:
                v = np.asarray(p.value, dtype=float)
            else:
                raise SpecError(f"policy.theta: parameter `{nm}` has no value; set it in the problem file or in policy.init")
            self.theta[nm] = torch.nn.Parameter(torch.as_tensor(v, dtype=dtype).clone(), requires_grad=nm in learn)
        self.learn_names = list(learn)
        self.compiled = compile_qp(problem, tparams + oparams, dtype=dtype)
        c = self.compiled
        self.nz = c.n
        D_t = sum(c.sizes[: len(tparams)])
        self._ct, self._co = slice(0, D_t), slice(D_t, D_t + self.n_obs)
        sl = c.var_slice(out)
        self._out = sl
        self._out_shape = out.shape
        self._tparams, self._oparams = tparams, oparams

    def _theta_vec(self) -> Tensor:
        parts = [self.theta[k].reshape(-1) for k in self.theta_names]
        return torch.cat(parts) if parts else torch.zeros(0, dtype=self.dtype)

    def build(self, obs: Tensor) -> QPData:
        c, th = self.compiled, self._theta_vec()
        # θ and obs are flattened C-order, as the maps were extracted
        ev = lambda A: None if A is None else A(th, self._ct, obs, self._co)  # noqa: E731
        M = obs.shape[0]
        q = ev(c.q)
        if q.dim() == 1:
            q = q.expand(M, -1)
        return QPData(ev(c.H), q, ev(c.G), ev(c.h), ev(c.E), ev(c.b))

    def readout(self, z: Tensor) -> Tensor:
        u = z[:, self._out]
        if len(self._out_shape) == 2:  # column-major in x → row-major (M, r, c) → flatten
            r, cc = self._out_shape
            u = u.reshape(-1, cc, r).transpose(1, 2).reshape(-1, r * cc)
        return u

    def to_cvxpy(self) -> CvxpyForm:
        for nm, p in zip(self.theta_names, self._tparams, strict=False):
            v = self.theta[nm].detach().double().numpy()
            p.value = v if p.shape else float(v)
        if len(self._oparams) == 1 and self._oparams[0].ndim == 1:
            obs = self._oparams[0]
            return CvxpyForm(self.problem, obs, self.out_var, dict(zip(self.theta_names, self._tparams, strict=False)))
        # several observed parameters: `solve` splits the stacked observation over them
        return CvxpyForm(self.problem, None, self.out_var, dict(zip(self.theta_names, self._tparams, strict=False)),
                         obs_params=list(self._oparams))

    def learnable(self) -> dict[str, torch.nn.Parameter]:
        return {k: p for k, p in self.theta.items() if p.requires_grad}

    def describe(self) -> str:
        c = self.compiled
        deps = []
        for nm, A in (("H", c.H), ("q", c.q), ("G", c.G), ("h", c.h), ("E", c.E), ("b", c.b)):
            if A is None:
                continue
            on = [w for w, cols in (("θ", self._ct), ("obs", self._co)) if A.depends(cols)]
            deps.append(f"{nm}: {', '.join(on) or 'constant'}")
        return "\n".join([
            f"cvxpy QP: {c.n} variables (canonical, incl. cvxpy's auxiliary ones), {c.m} inequalities, {c.p} equalities",
            f"  θ: {', '.join(self.theta_names) or '(none)'} (learned: {', '.join(self.learn_names) or 'none'}); "
            f"observation: {', '.join(self.obs_names)} ({self.n_obs} entries)",
            "  depends on: " + "; ".join(deps),
            f"  u = the output variable `{self.out_var.name()}`",
            "  problem: " + str(self.problem).replace("\n", "\n    "),
        ])


def _register() -> None:
    from e2eqp_cli.policies import register_structure

    register_structure("cvxpy", CvxpySpec, lambda spec, ctx: CvxpyQPPolicy(
        spec, ctx.plant, obs_kind=ctx.obs_kind, dtype=ctx.dtype, base_dir=Path(ctx.base_dir)))


_register()
