"""Adding a QP structure, a plant, a risk operator or a disturbance is one new file plus one test
file: each is defined here as a user would write it in its own module, registered, and trained
from a spec with nothing else in the package edited. The registries are restored afterwards."""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

import numpy as np
import pytest
import torch
from pydantic import Field

from e2eqp_cli import disturbances, plants, policies, risk
from e2eqp_cli.config import load_spec, registry
from e2eqp_cli.config.types import Strict
from e2eqp_cli.plants.base import Plant, PlantParams
from e2eqp_cli.policies.base import PolicySpecBase, QPData, QPPolicy
from e2eqp_cli.train import run_training


@pytest.fixture
def restore_registries():
    saved = [(r, dict(r)) for r in (policies.STRUCTURES, plants.PLANTS, risk.RISKS, disturbances.DISTURBANCES)]
    yield
    for r, old in saved:
        r.clear()
        r.update(old)
    registry.changed()


# ---------------------------------------------------------------- a structure (one file)
class SaturatedGainSpec(PolicySpecBase):
    """z* = argmin ½‖z‖² + (K x)ᵀ z s.t. −u_max ≤ z ≤ u_max, u = z* (= clip(−K x, ±u_max))."""

    structure: Literal["saturated_gain"]
    u_max: Annotated[float, Field(gt=0)] = 1.0
    K0: float = 0.1


class SaturatedGainPolicy(QPPolicy):
    structure = "saturated_gain"

    def __init__(self, spec, plant, dtype=torch.float64):
        super().__init__()
        self.nu, self.n_obs, self.nz = plant.nu, plant.nx, plant.nu
        self.u_max = spec.u_max
        self.K = torch.nn.Parameter(torch.full((plant.nu, plant.nx), spec.K0, dtype=dtype))

    def build(self, obs):
        n = self.nz
        eye = torch.eye(n, dtype=obs.dtype)
        return QPData(H=eye, q=obs @ self.K.T, G=torch.cat([eye, -eye]),
                      h=torch.full((2 * n,), self.u_max, dtype=obs.dtype))

    def readout(self, z):
        return z


def _register_structure():
    policies.register_structure("saturated_gain", SaturatedGainSpec, lambda spec, ctx: SaturatedGainPolicy(spec, ctx.plant, ctx.dtype))


# --------------------------------------------------------------------- a plant (one file)
class LeakyIntegratorParams(PlantParams):
    dt: float = Field(0.1, gt=0, description="control period (s)")
    leak: float = Field(0.2, ge=0, description="leak rate a: x⁺ = (1 − a dt) x + dt (u + w)")


class LeakyIntegrator(Plant):
    """x⁺ = (1 − a·dt) x + dt (u + w); y = x."""

    name = "leaky_integrator"
    Params = LeakyIntegratorParams
    state_names = ("x",)
    input_names = ("u",)
    disturbance_names = ("w",)
    output_names = ("x",)
    randomizable: ClassVar[tuple[str, ...]] = ("leak",)

    def _step(self, x, u, w, P):
        return (1.0 - P["leak"] * self.dt)[:, None] * x + self.dt * (u + w)


# ------------------------------------------------------------- a risk operator (one file)
class PowerMeanRiskSpec(Strict):
    """(mean J^p)^(1/p): p = 1 the mean, p → ∞ the max."""

    kind: Literal["power_mean"]
    p: Annotated[float, Field(ge=1)] = 2.0


def _power_mean(J, op, dim):
    return J.pow(op.p).mean(dim).pow(1.0 / op.p)


# ------------------------------------------------------------- a disturbance (one file)
class StepDisturbanceSpec(Strict):
    """w_t = amplitude for t ≥ onset, else 0, on the first channel."""

    kind: Literal["step"]
    amplitude: float = 1.0
    onset: Annotated[int, Field(ge=0)] = 0


def _step(d, plant, B, n_rollouts, T, gen, dtype):
    w = torch.zeros(T, B, plant.nw, dtype=dtype)
    w[d.onset:, :, 0] = d.amplitude
    return w, None


SPEC = """
name: extension
plant: {kind: leaky_integrator, params: {dt: 0.1, leak: 0.2}, randomize: {leak: {uniform: [0.1, 0.3]}}}
initial_state: {states: {x: {uniform: [-2.0, 2.0]}}}
disturbance: {kind: step, amplitude: 0.5, onset: 5}
policy: {structure: saturated_gain, u_max: 1.0, K0: 0.1}
objective:
  horizon: 30
  loss: {kind: quadratic, Q: 1.0, R: 0.01}
  over_disturbances: mean
  over_plants: {kind: power_mean, p: 3.0}
train: {iterations: 25, plants: 3, rollouts: 8, lr: 0.2}
log: {rollouts: 0}
"""


def _register_all():
    _register_structure()
    plants.register_plant(LeakyIntegrator)
    risk.register_risk("power_mean", PowerMeanRiskSpec, _power_mean)
    disturbances.register_disturbance("step", StepDisturbanceSpec, _step)


def test_a_new_structure_plant_risk_and_disturbance_train_from_a_spec(tmp_path, restore_registries):
    with pytest.raises(Exception, match="unknown plant kind `leaky_integrator`"):
        load_spec(None, [], text=SPEC)
    _register_all()
    ls = load_spec(None, [], text=SPEC)
    assert type(ls.spec.policy) is SaturatedGainSpec and type(ls.spec.disturbance) is StepDisturbanceSpec
    assert type(ls.spec.objective.over_plants) is PowerMeanRiskSpec
    from e2eqp_cli.assemble import build_experiment
    from e2eqp_cli.sampling import sample_batch

    exp = build_experiment(ls)
    # the QP's solution is the closed form clip(−K x, ±u_max), on both sides of the bound
    x = torch.linspace(-30, 30, 13, dtype=torch.float64)[:, None]
    u, info = exp.policy(x)
    np.testing.assert_allclose(u.detach().numpy(), np.clip(-0.1 * x.numpy(), -1, 1), atol=1e-9)
    assert bool((info.status == 0).all())
    # the disturbance and the risk operator do what their closed forms say
    b = sample_batch(ls.spec, exp.plant, n_plants=3, n_rollouts=2, T=30, gen=torch.Generator().manual_seed(0))
    assert float(b.w[:5].abs().max()) == 0.0 and bool((b.w[5:, :, 0] == 0.5).all())
    J = torch.tensor([[1.0, 2.0], [3.0, 5.0]], dtype=torch.float64)
    L = risk.nested(J, risk.RISKS["mean"].spec(), PowerMeanRiskSpec(kind="power_mean", p=3.0))
    assert float(L) == pytest.approx(((1.5 ** 3 + 4.0 ** 3) / 2) ** (1 / 3), rel=1e-14)
    # and the whole thing trains
    res = run_training(ls, tmp_path)
    rows = [r for r in map(__import__("json").loads, (res.run_dir / "metrics.jsonl").read_text().splitlines()) if "loss" in r]
    assert rows[-1]["loss"] < 0.7 * rows[0]["loss"], (rows[0]["loss"], rows[-1]["loss"])
    # "did you mean" and --explain know the new names
    with pytest.raises(Exception, match="Did you mean `saturated_gain`"):
        load_spec(None, ["policy.structure=saturated_gian"], text=SPEC)
    from e2eqp_cli.config.explain import explain_schema

    text = explain_schema()
    assert "saturated_gain" in text and "power_mean" in text and "leaky_integrator" in text and "step (" in text


def test_registering_leaves_the_builtin_schema_after_restore(restore_registries):
    _register_all()
    load_spec(None, [], text=SPEC)


def test_the_schema_forgets_unregistered_kinds():
    with pytest.raises(Exception, match="unknown policy structure `saturated_gain`"):
        load_spec(None, [], text=SPEC.replace("leaky_integrator", "double_integrator").replace("leak: 0.2", "damping: 0.0")
                  .replace("{leak: {uniform: [0.1, 0.3]}}", "{}").replace("x: {uniform", "position: {uniform"))
