"""Spec -> Experiment(plant, policy, estimator, loss): the one place where sections meet."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class Experiment:
    spec: object
    plant: object
    policy: torch.nn.Module
    estimator: torch.nn.Module
    objective: object
    dtype: torch.dtype
    data_report: str | None = None

    @property
    def loss(self):
        """The per-rollout loss J = loss(trajectory) of the objective."""
        return self.objective.loss

    def parameters(self) -> dict[str, torch.nn.Parameter]:
        """θ: the learned parameters of the policy and the estimator, by qualified name."""
        out = {f"policy.{k}": v for k, v in self.policy.learnable().items()}
        out.update({f"estimator.{k}": v for k, v in self.estimator.learnable().items()})
        return out

    def state_dict(self) -> dict:
        return {"policy": self.policy.state_dict(), "estimator": self.estimator.state_dict()}

    def load_state_dict(self, sd: dict) -> None:
        self.policy.load_state_dict(sd["policy"])
        self.estimator.load_state_dict(sd["estimator"])


def _dtype(name: str) -> torch.dtype:
    return {"float64": torch.float64, "float32": torch.float32}[name]


def build_experiment(loaded) -> Experiment:
    """Instantiate everything a spec describes (validated already; raises SpecError on
    inconsistencies that need the plant, e.g. a wrong number of reference values)."""
    from e2eqp_cli.estimators import ESTIMATORS, build_estimator
    from e2eqp_cli.objective import Objective
    from e2eqp_cli.plants import make_plant
    from e2eqp_cli.policies import BuildContext, build_policy

    spec = loaded.spec
    dtype = _dtype(spec.dtype)
    plant = make_plant(spec.plant.kind, spec.plant.params)
    est_spec = spec.estimator
    ctx = BuildContext(
        plant=plant, obs_kind=ESTIMATORS[est_spec.kind].obs_kind, base_dir=loaded.base_dir, dtype=dtype,
        history=getattr(est_spec, "T_ini", None), loss=spec.objective.loss, randomize=dict(spec.plant.randomize),
        generator=torch.Generator().manual_seed(spec.seed),  # initial weights are seeded
    )
    policy = build_policy(spec.policy, ctx)
    est = build_estimator(est_spec, plant, policy, dtype)
    objective = Objective(spec.objective, plant, dtype)
    return Experiment(spec=spec, plant=plant, policy=policy, estimator=est, objective=objective, dtype=dtype,
                      data_report=getattr(policy, "data_report", None))

