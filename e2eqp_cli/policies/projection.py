"""The projection QP (paper §III-A): a one-hidden-layer ReLU network written as a QP.

    z*(x) = argmin_{z ≥ 0} ½‖z − (W1 φ(x) + b1)‖²        (H = I, q = −(W1 φ + b1), G = −I, h = 0)
    u     = s · (W2 z* + b2)                              (clipped to the input bounds, if any)

φ is the feature map (state names, sin(name), cos(name)); s is `output_scale`. The QP is solved
by the general solver, not by `relu`, so that this is the QP policy the paper describes; its
solution is relu(W1 φ + b1), hence the `mlp` structure (same parameter layout) is equivalent.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import torch
from pydantic import Field

from e2eqp_cli.config.types import PositiveInt
from e2eqp_cli.errors import SpecError
from e2eqp_cli.policies.base import (
    BoundsSpec,
    CvxpyForm,
    FeatureMap,
    PolicySpecBase,
    QPData,
    QPPolicy,
    pick_learned,
    resolve_input_bounds,
)


class ProjectionSpec(PolicySpecBase):
    """z* = argmin_{z≥0} ½‖z − (W1 x + b1)‖², u = W2 z* + b2 (≡ one-hidden-layer ReLU)."""

    structure: Literal["projection"]
    hidden: PositiveInt = 64
    init_scale: Annotated[float, Field(gt=0)] = 1.0
    output_scale: Annotated[float, Field(gt=0)] = Field(1.0, description="u = output_scale·(W2 z + b2)")
    input_bounds: BoundsSpec | None = Field(None, description="clip the action to these bounds (saturation)")

Tensor = torch.Tensor
LAYER_PARAMS = ["W1", "b1", "W2", "b2"]


class OneHiddenLayer(torch.nn.Module):
    """The parameter layout shared by `projection` and `mlp`: W1 (h, nf), b1 (h,), W2 (nu, h), b2 (nu,).

    Unlearned entries stay `Parameter`s with requires_grad False, so the state dicts of the two
    structures are interchangeable.
    """

    def _init_layer(self, spec, plant, obs_kind: str, dtype, generator=None):
        if obs_kind == "history":
            raise SpecError(f"the {spec.structure} policy takes the state (obs_kind `state` or `estimate`), not `history`")
        self.features = FeatureMap(spec.features, plant.state_names)
        self.n_obs, self.nu, self.hidden = plant.nx, plant.nu, spec.hidden
        nf, h = self.features.n_out, spec.hidden
        g = generator
        s = spec.init_scale
        W1 = s * torch.randn(h, nf, generator=g, dtype=dtype) / math.sqrt(nf)
        b1 = s * torch.randn(h, generator=g, dtype=dtype) * 0.5
        W2 = s * torch.randn(self.nu, h, generator=g, dtype=dtype) / math.sqrt(h)
        b2 = torch.zeros(self.nu, dtype=dtype)
        learned = pick_learned(spec.learn, LAYER_PARAMS, LAYER_PARAMS, spec.structure)
        for nm, v in zip(LAYER_PARAMS, (W1, b1, W2, b2), strict=False):
            setattr(self, nm, torch.nn.Parameter(v, requires_grad=nm in learned))
        self.output_scale = float(spec.output_scale)
        self.bounds = None
        if spec.input_bounds is not None:
            lo, hi = resolve_input_bounds(spec.input_bounds, plant, "policy.input_bounds")
            self.register_buffer("u_lo", lo.to(dtype))
            self.register_buffer("u_hi", hi.to(dtype))
            self.bounds = True

    def pre_activation(self, obs: Tensor) -> Tensor:
        """W1 φ(obs) + b1, (M, h)."""
        return self.features(obs) @ self.W1.T + self.b1

    def output(self, z: Tensor) -> Tensor:
        u = self.output_scale * (z @ self.W2.T + self.b2)
        if self.bounds:
            u = torch.maximum(torch.minimum(u, self.u_hi), self.u_lo)
        return u

    def _layout_text(self) -> str:
        feats = ", ".join(self.features.names)
        clip = f"; u clipped to [{self.u_lo.tolist()}, {self.u_hi.tolist()}]" if self.bounds else ""
        learned = [k for k in LAYER_PARAMS if getattr(self, k).requires_grad]
        return (
            f"features φ = [{feats}] ({self.features.n_out}); hidden width {self.hidden}; "
            f"u = {self.output_scale:g}·(W2 z + b2){clip}\n"
            f"θ (learned): {', '.join(learned) or '(none)'}"
        )


class ProjectionPolicy(OneHiddenLayer, QPPolicy):
    """z* = argmin_{z≥0} ½‖z − (W1 φ(x) + b1)‖², u = s(W2 z* + b2)."""

    structure = "projection"

    def __init__(self, spec, plant, *, obs_kind: str = "state", dtype=torch.float64, generator=None):
        super().__init__()
        self._init_layer(spec, plant, obs_kind, dtype, generator)
        h = self.nz = self.hidden
        self.register_buffer("H", torch.eye(h, dtype=dtype), persistent=False)
        self.register_buffer("G", -torch.eye(h, dtype=dtype), persistent=False)
        self.register_buffer("h", torch.zeros(h, dtype=dtype), persistent=False)

    def build(self, obs: Tensor) -> QPData:
        return QPData(H=self.H, q=-self.pre_activation(obs), G=self.G, h=self.h)

    def readout(self, z: Tensor) -> Tensor:
        return self.output(z)

    def to_cvxpy(self) -> CvxpyForm:
        import cvxpy as cp

        if not self.features.cvxpy_ok():
            raise SpecError("to_cvxpy: sin/cos features are not affine in the observation, so there is no DPP form")
        h, nf = self.hidden, self.features.n_out
        obs = cp.Parameter(self.n_obs, name="obs")
        W1 = cp.Parameter((h, nf), name="W1", value=self.W1.detach().double().numpy())
        b1 = cp.Parameter(h, name="b1", value=self.b1.detach().double().numpy())
        z = cp.Variable(h, name="z")
        # φ is a variable tied to the observation: W1 @ obs would multiply two parameters (not DPP).
        phi = cp.Variable(nf, name="phi")
        S = self.features.matrix().numpy()
        prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(z - (W1 @ phi + b1))), [z >= 0, phi == S @ obs])
        return CvxpyForm(prob, obs, z, {"W1": W1, "b1": b1})

    def describe(self) -> str:
        h = self.hidden
        return (
            f"projection QP: {h} variables, {h} inequalities (z ≥ 0), 0 equalities\n"
            f"  z* = argmin_{{z≥0}} ½‖z − (W1 φ(x) + b1)‖²   (H = I, G = −I, h = 0: constant)\n"
            f"  q = −(W1 φ(x) + b1) depends on θ (W1, b1) and on the observation\n"
            f"  u = C z* + d with C = s·W2, d = s·b2 (θ)\n  " + self._layout_text()
        )


def _register() -> None:
    from e2eqp_cli.policies import register_structure

    register_structure("projection", ProjectionSpec, lambda spec, ctx: ProjectionPolicy(
        spec, ctx.plant, obs_kind=ctx.obs_kind, dtype=ctx.dtype, generator=ctx.generator))


_register()
