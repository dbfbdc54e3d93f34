"""Spec -> Experiment(plant, policy, estimator, loss): the one place where sections meet."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from e2eqp_cli.errors import SpecError


@dataclass
class Experiment:
    spec: object
    plant: object
    policy: torch.nn.Module
    estimator: torch.nn.Module
    loss: object
    dtype: torch.dtype
    data_report: str | None = None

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
    from e2eqp_cli import estimators
    from e2eqp_cli.plants import make_plant
    from e2eqp_cli.policies import make_policy
    from e2eqp_cli.rollout import Loss

    spec = loaded.spec
    dtype = _dtype(spec.dtype)
    plant = make_plant(spec.plant.kind, spec.plant.params, base_dir=loaded.base_dir)
    if hasattr(type(plant), "resolve_params"):  # the resolved spec names the file read (mujoco: eval of a run)
        spec.plant.params = type(plant).resolve_params(spec.plant.params, loaded.base_dir)
    est_spec = spec.estimator
    obs_kind = {"none": "state", "luenberger": "estimate", "history": "history"}[est_spec.kind]
    family = None
    if spec.policy.structure == "linear_gain" and spec.policy.K == "lmi":
        family = plant_family_vertices(plant, spec.plant.randomize)
    policy = make_policy(
        spec.policy, plant, obs_kind=obs_kind, base_dir=loaded.base_dir, dtype=dtype,
        history=getattr(est_spec, "T_ini", None), loss=spec.objective.loss, family=family,
        generator=torch.Generator().manual_seed(spec.seed),  # initial weights are seeded
    )
    if est_spec.kind == "none":
        est = estimators.NoEstimator()
    elif est_spec.kind == "luenberger":
        est = _luenberger(est_spec, plant, policy, dtype)
    else:
        T_ini = est_spec.T_ini
        pol_T = getattr(spec.policy, "T_ini", T_ini)
        if pol_T != T_ini:
            raise SpecError(f"estimator.T_ini ({T_ini}) must equal policy.T_ini ({pol_T})")
        u_op = getattr(policy, "u_op", None)
        u0 = torch.zeros(plant.nu, dtype=dtype) if u_op is None else torch.as_tensor(u_op, dtype=dtype)
        est = estimators.HistoryEstimator(est_spec, u0, dtype)
    if spec.objective.loss.kind == "return":  # from the environment's rewards (black-box plants)
        from e2eqp_cli.plants.gym_env import ReturnLoss

        loss = ReturnLoss(spec)
    else:
        loss = Loss(spec, plant, dtype)
    return Experiment(spec=spec, plant=plant, policy=policy, estimator=est, loss=loss, dtype=dtype,
                      data_report=getattr(policy, "data_report", None))


def plant_family_vertices(plant, randomize) -> list:
    """(A_i, B_i) of the plant linearized at its first operating point at every vertex of the
    randomized parameters' supports (the LMI design's family; affine families are certified by
    their vertices)."""
    import itertools

    names = list(randomize)
    if not names:
        raise SpecError("policy.K: lmi needs plant.randomize (the plant family) to design over")
    ops = plant.operating_points() if hasattr(plant, "operating_points") else {}
    x0, u0 = next(iter(ops.values()))() if ops else (torch.zeros(plant.nx), torch.zeros(plant.nu))
    out = []
    for corner in itertools.product(*(randomize[n].support for n in names)):
        A, B, _ = plant.linearize(torch.as_tensor(x0, dtype=torch.float64), torch.as_tensor(u0, dtype=torch.float64),
                                  {n: float(v) for n, v in zip(names, corner)})
        out.append((A.numpy(), B.numpy()))
    return out


def _luenberger(est_spec, plant, policy, dtype):
    from e2eqp_cli import estimators

    need = ("A", "B", "state_idx", "x_op", "u_op")
    if not all(hasattr(policy, k) for k in need):
        raise SpecError(
            f"estimator.kind: luenberger needs a model-based policy (mpc); `{policy.structure}` has no prediction model"
        )
    A = policy.A.detach()
    B = policy.B.detach()
    n = A.shape[0]
    idx = list(policy.state_idx)
    names = [plant.state_names[i] for i in idx]
    C = torch.zeros(plant.ny, n, dtype=dtype)
    for r, out_name in enumerate(plant.output_names):
        if out_name not in names:
            raise SpecError(
                f"estimator.kind: luenberger: the plant output `{out_name}` is not a state of the policy's model ({', '.join(names)})"
            )
        C[r, names.index(out_name)] = 1.0
    nc = n // 2
    E = torch.zeros(n, nc, dtype=dtype)
    E[n - nc:, :] = plant.dt * torch.eye(nc, dtype=dtype)
    x_op = torch.as_tensor(policy.x_op, dtype=dtype)
    y_op = C @ x_op
    return estimators.LuenbergerEstimator(est_spec, A, B, C, E, x_op, policy.u_op, y_op, idx, dtype)
