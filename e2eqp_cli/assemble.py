"""Spec -> Experiment(plant, policy, estimator, loss): the one place where sections meet."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from e2eqp_cli.errors import SpecError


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
    plant = make_plant(spec.plant.kind, spec.plant.params, base_dir=loaded.base_dir)
    if hasattr(type(plant), "resolve_params"):  # the resolved spec names the file read (mujoco: eval of a run)
        spec.plant.params = type(plant).resolve_params(spec.plant.params, loaded.base_dir)
    est_spec = spec.estimator
    ctx = BuildContext(
        plant=plant, obs_kind=ESTIMATORS[est_spec.kind].obs_kind, base_dir=loaded.base_dir, dtype=dtype,
        history=getattr(est_spec, "T_ini", None), loss=spec.objective.loss, randomize=dict(spec.plant.randomize),
        generator=torch.Generator().manual_seed(spec.seed),  # initial weights are seeded
    )
    try:
        policy = build_policy(spec.policy, ctx)
        est = build_estimator(est_spec, plant, policy, dtype)
        objective = Objective(spec.objective, plant, dtype)
    except SpecError as exc:
        locate = getattr(loaded, "locate", None)
        raise (locate(exc) if locate is not None else exc) from None
    return Experiment(spec=spec, plant=plant, policy=policy, estimator=est, objective=objective, dtype=dtype,
                      data_report=getattr(policy, "data_report", None))



# ------------------------------------------------------------------------ validate = will train
#: bytes per float the autograd graph of a rollout keeps per stored value (the value, its
#: gradient and the saved intermediates of the step that made it): a deliberate overestimate.
_GRAPH_FACTOR = 6


def machine_memory() -> int:
    """Physical memory of this machine in bytes."""
    import os

    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # not on this platform: assume 16 GiB
        return 16 * 2**30


def memory_estimate(spec, plant, *, rollouts: int, T: int, with_grad: bool) -> int:
    """Bytes a batch of `rollouts` rollouts of T steps needs: the trajectory (x, u, w, y, noise
    and the observation per step; with the autograd graph when training) plus the policy's own
    (its spec model's `memory_bytes(plant, rollouts)` when it has one)."""
    itemsize = 8 if spec.dtype == "float64" else 4
    per_step = plant.nx + plant.nu + plant.nw + 2 * plant.ny + plant.nx
    traj = rollouts * (T + 1) * per_step * itemsize * (_GRAPH_FACTOR if with_grad else 1)
    pol = getattr(spec.policy, "memory_bytes", None)
    return traj + (int(pol(plant, rollouts, itemsize)) if pol is not None else 0)


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"


def check_memory(spec, plant, *, fleet: int | None = None) -> None:
    """Refuse (SpecError) a training batch or an evaluation fleet that does not fit this machine."""
    from e2eqp_cli.sampling import rollouts_per_plant

    avail = machine_memory()
    n_train = spec.train.plants * rollouts_per_plant(spec)
    T_train = max([spec.objective.horizon] + (list(spec.train.curriculum.horizons) if spec.train.curriculum else []))
    need = memory_estimate(spec, plant, rollouts=n_train, T=T_train, with_grad=True)
    pol = getattr(spec.policy, "memory_bytes", None)
    pol_need = int(pol(plant, n_train, 8 if spec.dtype == "float64" else 4)) if pol is not None else 0
    if pol_need > avail:
        raise SpecError(
            f"policy: the {spec.policy.structure} policy's QP for a batch of {n_train} needs about {_gib(pol_need)}, "
            f"more than this machine's {_gib(avail)} (lower its horizon or size)"
        )
    if need > avail:
        raise SpecError(
            f"train.rollouts: a training batch of {spec.train.plants}×{rollouts_per_plant(spec)} rollouts of "
            f"{T_train} steps needs about {_gib(need)}, more than this machine's {_gib(avail)} "
            "(lower train.plants, train.rollouts, objective.horizon or the policy's size)"
        )
    n_eval = fleet or spec.eval.fleet
    T_eval = spec.eval.horizon or spec.objective.horizon
    need = memory_estimate(spec, plant, rollouts=n_eval, T=T_eval, with_grad=False)
    if need > avail:
        raise SpecError(
            f"eval.fleet: an evaluation fleet of {n_eval} rollouts of {T_eval} steps needs about {_gib(need)}, "
            f"more than this machine's {_gib(avail)} (lower eval.fleet or eval.horizon)"
        )


def _check_plant_finite(exp, batch, T: int) -> None:
    """The plant alone, from the batch's initial states with the policy's fallback input (the
    operating point's), stays finite over the horizon: a dt so large that the integration
    overflows is a spec error, not a run that trains on NaN."""
    plant = exp.plant
    x = batch.x0
    u = torch.zeros(x.shape[0], plant.nu, dtype=x.dtype)
    fb = getattr(exp.policy, "fallback_input", None)
    if fb is not None:
        with torch.no_grad():
            u = fb(x.shape[0]).to(x)
    with torch.no_grad():
        for t in range(T):
            try:
                x = plant.step(x, u, batch.w[t], batch.p)
            except (OverflowError, FloatingPointError):
                x = torch.full_like(x, math.inf)
            if not bool(torch.isfinite(x).all()):
                raise SpecError(
                    f"plant.params.dt: the plant's state is not finite after {t + 1} steps of dt = {plant.dt:g} s "
                    "from the initial states (held at the operating input): the integration overflows; lower dt"
                )


def _dummy_trajectory(exp, batch, T: int):
    from e2eqp_cli.rollout import Trajectory

    plant, B = exp.plant, batch.size
    z = lambda *s: torch.zeros(*s, dtype=exp.dtype)  # noqa: E731
    return Trajectory(
        x=z(T + 1, B, plant.nx), u=z(T, B, plant.nu), w=batch.w[:T], y=z(T + 1, B, plant.ny),
        qp_iters=torch.zeros(T, B, dtype=torch.int32), qp_status=torch.zeros(T, B, dtype=torch.int32),
        failed=torch.zeros(B, dtype=torch.bool),
    )


def check_buildable(loaded) -> Experiment:
    """Build everything `train` and `eval` build, without a rollout: the memory estimate, the
    plant, policy, estimator and objective, a training batch and an evaluation batch, the plant
    alone over the horizon, the per-rollout loss and every eval metric on a trajectory of zeros.
    Raises SpecError (with the field's file and line) on the first problem."""
    from e2eqp_cli.metrics import get_metric
    from e2eqp_cli.plants import make_plant
    from e2eqp_cli.sampling import rollouts_per_plant, sample_batch

    spec = loaded.spec
    try:
        check_memory(spec, make_plant(spec.plant.kind, spec.plant.params, base_dir=loaded.base_dir))
        try:
            exp = build_experiment(loaded)
        except (OverflowError, FloatingPointError, np.linalg.LinAlgError) as exc:
            raise SpecError(
                f"plant.params: building the policy and loss from the plant's linearization failed numerically ({exc}); "
                f"is dt = {spec.plant.params.get('dt', '(default)')} sensible?"
            ) from None
        gen = torch.Generator().manual_seed(spec.seed)
        n_roll = rollouts_per_plant(spec)
        T = min(spec.objective.horizon, 1000)
        batch = sample_batch(spec, exp.plant, n_plants=min(spec.train.plants, 2), n_rollouts=n_roll, T=T, gen=gen, dtype=exp.dtype)
        black_box = hasattr(exp.plant, "rollout")  # a stateful black box (gymnasium) closes the loop itself
        if not black_box:  # no pure step to run alone, no trajectory of zeros to score
            _check_plant_finite(exp, batch, T)
            J = exp.objective.per_rollout(_dummy_trajectory(exp, batch, T))
            exp.objective.reduce(J, torch.zeros_like(J, dtype=torch.bool), batch.n_plants, batch.n_rollouts)
        ev = spec.eval
        d = ev.disturbance if ev.disturbance is not None else spec.disturbance
        from e2eqp_cli.disturbances import fixed_rollouts

        n_ev = fixed_rollouts(d) or 1
        Te = min(ev.horizon or spec.objective.horizon, 1000)
        eb = sample_batch(spec, exp.plant, n_plants=1, n_rollouts=n_ev, T=Te, gen=gen,
                          randomize=ev.randomize if ev.randomize is not None else spec.plant.randomize,
                          init=ev.initial_state, plant_sampling="random", dtype=exp.dtype, disturbance=ev.disturbance)
        for m in ev.metrics:
            metric = get_metric(m)
            if not black_box:
                metric.fn(exp, _dummy_trajectory(exp, eb, Te), spec)
    except SpecError as exc:
        raise loaded.locate(exc) from None
    return exp


def check_sweep(loaded) -> list[str]:
    """`check_buildable` at every point of the spec's sweep (as `e2eqp sweep` makes them);
    returns the points (`path=value`)."""
    from e2eqp_cli.config import load_spec
    from e2eqp_cli.sweep import sweep_points

    if loaded.spec.sweep is None:
        return []
    points = []
    for point, overrides in sweep_points(loaded):
        try:
            ls = load_spec(loaded.path, overrides, text=None if loaded.path is not None else loaded.text)
            check_buildable(ls)
        except SpecError as exc:
            msg = str(exc).removeprefix(f"{loaded.source}: ")
            raise SpecError(f"{loaded.source}: sweep point {point}: {msg}") from None
        points.append(point)
    return points


def load_checkpoint(path) -> dict:
    """A run's checkpoint as data only (one home: `runs.load_checkpoint`, weights_only=True)."""
    from e2eqp_cli.runs import load_checkpoint as load

    return load(path)


def load_trained(run_dir, overrides: list[str] | None = None, *, loaded=None, require: bool = False):
    """(loaded spec, experiment with the run's trained θ) of a run directory: its own resolved
    spec (or `loaded`, a spec already loaded for it) and the checkpoint's θ when there is one
    (`require`: a run without a checkpoint is a RunError, not the untrained policy)."""
    from pathlib import Path

    from e2eqp_cli.config import load_spec

    run_dir = Path(run_dir)
    ls = loaded if loaded is not None else load_spec(run_dir / "resolved.yaml", list(overrides or []))
    exp = build_experiment(ls)
    ck = run_dir / "checkpoint.pt"
    if ck.exists():
        exp.load_state_dict(load_checkpoint(ck)["model"])
    elif require:
        from e2eqp_cli.errors import RunError

        raise RunError(f"{run_dir}: no checkpoint.pt (the run has not trained)")
    return ls, exp
