"""Any registered Gymnasium environment with a continuous (Box) action space as a black-box plant.

``plant: {kind: gymnasium, id: Pendulum-v1}`` (``id`` and the other fields below may also sit in
``params``). The environment is stateful and gives no derivatives, so it does not offer the pure
``step(x, u, w, p)`` of `Plant`: it closes the loop itself (`rollout`) on a Gymnasium vector
environment of one sub-environment per rollout, and draws its batches itself (`sample_batch`:
one reset seed per rollout; the initial-state distribution is the environment's own).

What comes from the environment: the observation (the policy's input; named by
``observation_names`` or obs0, obs1, ...), the action bounds (``input_bounds``: the Box; every
action is clipped to it before it is sent), the reward (`EnvTrajectory.reward`; the spec's
``objective.loss: {kind: return}`` turns it into J = −Σ γ^t r_t, or ``kind: quadratic`` weights
the observations), and the end of an episode (terminated or truncated: later steps count zero
and the observation is held at the episode's last one).

Gymnasium is imported on first use; without it the error names the extra to install.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
import torch
from pydantic import Field, field_validator

from e2eqp_cli.errors import SpecError, did_you_mean
from e2eqp_cli.plants.base import Plant, PlantParams
from e2eqp_cli.rollout import Trajectory
from e2eqp_cli.sampling import Batch

Tensor = torch.Tensor
EXTRA_HINT = "pip install 'e2eqp-cli[gym]' (or pip install gymnasium)"


def import_gymnasium():
    try:
        import gymnasium
    except ImportError:
        raise SpecError(f"plant kind `gymnasium` needs the gymnasium package, which is not installed; {EXTRA_HINT}") from None
    return gymnasium


class GymnasiumParams(PlantParams):
    id: str = Field(description="registered Gymnasium environment id, e.g. Pendulum-v1")
    kwargs: dict[str, Any] = Field(default_factory=dict, description="keyword arguments of gymnasium.make (e.g. g: 9.81)")
    observation_names: list[str] | None = Field(None, description="names of the observation entries (default obs0, obs1, ...)")
    action_names: list[str] | None = Field(None, description="names of the action entries (default act0, act1, ...)")
    max_episode_steps: int | None = Field(None, ge=1, description="episode step limit (default: the registered one)")
    vectorization: Literal["sync", "async"] = Field("sync", description="gymnasium vector env: sync (one process) or async (subprocesses)")
    dt: float | None = Field(None, gt=0, description="seconds per step for logs (default: the environment's dt, else 1)")

    @field_validator("id")
    @classmethod
    def _registered(cls, v: str) -> str:
        gym = import_gymnasium()
        known = list(gym.envs.registry)
        if v not in known:
            raise ValueError(f"`{v}` is not a registered Gymnasium environment.{did_you_mean(v, known)}")
        return v


@dataclass
class EnvBatch(Batch):
    """A batch for an environment: `seeds` (B,) int64, the reset seed of each rollout. x0 is a
    placeholder (the environment draws the initial state from the seed)."""

    seeds: Tensor | None = None


@dataclass
class EnvTrajectory(Trajectory):
    """A `Trajectory` whose x and y are the observations, plus reward (T, B) (zero after the
    episode ended) and alive (T, B) bool (the step belongs to the episode)."""

    reward: Tensor | None = None
    alive: Tensor | None = None


class GymnasiumPlant(Plant):
    """A Gymnasium environment, one sub-environment per rollout; no derivatives, no pure step."""

    name = "gymnasium"
    Params = GymnasiumParams
    differentiable: ClassVar[bool] = False
    has_rewards: ClassVar[bool] = True
    names_from_model: ClassVar[bool] = True
    spec_fields: ClassVar[tuple[str, ...]] = tuple(GymnasiumParams.model_fields)

    def __init__(self, params=None):
        gym = import_gymnasium()  # first: a missing package is this error, not a params one
        super().__init__(params)
        p = self.params
        env = self._make_one()
        try:
            act, obs = env.action_space, env.observation_space
            if not isinstance(act, gym.spaces.Box):
                raise SpecError(
                    f"plant.id: `{p.id}` has a {type(act).__name__} action space; a QP policy needs a continuous "
                    "(Box) action space"
                )
            if not isinstance(obs, gym.spaces.Box) or len(obs.shape) != 1:
                raise SpecError(f"plant.id: `{p.id}` needs a flat Box observation space, got {obs}")
            self.act_lo = torch.as_tensor(np.asarray(act.low, dtype=np.float64).reshape(-1))
            self.act_hi = torch.as_tensor(np.asarray(act.high, dtype=np.float64).reshape(-1))
            nobs, nact = obs.shape[0], self.act_lo.numel()
            self._dt = p.dt or float(getattr(env.unwrapped, "dt", 0.0) or 0.0) or 1.0
            self.max_episode_steps = p.max_episode_steps or (env.spec.max_episode_steps if env.spec else None)
        finally:
            env.close()
        self.state_names = tuple(self._names(p.observation_names, nobs, "obs", "observation_names"))
        self.output_names = self.state_names
        self.input_names = tuple(self._names(p.action_names, nact, "act", "action_names"))
        self.disturbance_names = ()
        self._vec = None

    def _names(self, given, n: int, prefix: str, field: str) -> list[str]:
        if given is None:
            return [f"{prefix}{i}" for i in range(n)]
        if len(given) != n:
            raise SpecError(f"plant.{field}: `{self.params.id}` has {n} entries, got {len(given)} names")
        return list(given)

    def _make_one(self):
        gym = import_gymnasium()
        kw = dict(self.params.kwargs)
        if self.params.max_episode_steps is not None:
            kw["max_episode_steps"] = self.params.max_episode_steps
        try:
            return gym.make(self.params.id, **kw)
        except Exception as exc:  # noqa: BLE001 - a missing simulator or a wrong keyword: one clear message
            raise SpecError(f"plant: gymnasium.make({self.params.id!r}, **{kw}) failed: {type(exc).__name__}: {exc}") from None

    def vector_env(self, B: int):
        """A vector env of B sub-environments (kept between rollouts of the same size)."""
        if self._vec is not None and self._vec.num_envs == B:
            return self._vec
        if self._vec is not None:
            self._vec.close()
        gym = import_gymnasium()
        kw = dict(self.params.kwargs)
        if self.params.max_episode_steps is not None:
            kw["max_episode_steps"] = self.params.max_episode_steps
        self._vec = gym.make_vec(
            self.params.id, num_envs=B, vectorization_mode=self.params.vectorization,
            vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}, **kw,
        )
        return self._vec

    def close(self) -> None:
        if self._vec is not None:
            self._vec.close()
            self._vec = None

    @property
    def dt(self) -> float:
        return self._dt

    def input_bounds(self):
        return self.act_lo.clone(), self.act_hi.clone()

    # ------------------------------------------------------------- what a black box cannot do
    def step(self, x, u, w=None, p=None):
        raise SpecError(
            f"plant `gymnasium` ({self.params.id}) is a stateful black box: it has no pure step(x, u); "
            "it closes the loop itself (rollout) and gives no derivatives (train.gradient: es or spsa)"
        )

    def linearize(self, x0, u0, p=None):
        raise SpecError(
            f"plant `gymnasium` ({self.params.id}) has no model to linearize; a model-based policy (mpc) needs "
            "model.source: matrices, or use a projection/mlp policy"
        )

    # ------------------------------------------------------------- batches and rollouts
    def sample_batch(self, spec, *, n_plants: int, n_rollouts: int, T: int, gen: torch.Generator, randomize=None,
                     init=None, dtype=torch.float64, device=None, **kw: Any) -> EnvBatch:
        """One reset seed per rollout from `gen`; the environment has no randomizable parameters and
        draws its own initial states."""
        randomize = spec.plant.randomize if randomize is None else randomize
        if randomize:
            raise SpecError(f"plant.randomize: `gymnasium` ({self.params.id}) has no randomizable parameters")
        dist = kw.get("disturbance") or spec.disturbance
        if dist.kind != "none" or (spec.eval.disturbance is not None and spec.eval.disturbance.kind != "none"):
            raise SpecError(
                f"disturbance: `gymnasium` ({self.params.id}) has no disturbance input (any noise is the "
                "environment's own); set disturbance.kind: none"
            )
        init = spec.initial_state if init is None else init
        if init.states or init.operating_point:
            raise SpecError(
                f"initial_state: `gymnasium` ({self.params.id}) draws its initial states itself (reset with a seed); "
                "leave initial_state empty"
            )
        B = n_plants * n_rollouts
        seeds = torch.randint(0, 2**31 - 1, (B,), generator=gen, dtype=torch.int64)
        return EnvBatch(
            x0=torch.zeros(B, self.nx, dtype=dtype), p={}, w=torch.zeros(T, B, 0, dtype=dtype),
            v=torch.zeros(T, B, self.ny, dtype=dtype), n_plants=n_plants, n_rollouts=n_rollouts, seeds=seeds,
        )

    def rollout(self, policy, estimator, batch, T: int, *, keep_obs: bool = False, warm_start: bool = True) -> EnvTrajectory:
        """The closed loop through the environment: obs_0 = reset(seed_b); u_t = clip(π(obs_t));
        obs_{t+1}, r_t = env.step(u_t); steps after an episode ended count zero."""
        from e2eqp_cli.rollout import _fallback_input

        if getattr(batch, "seeds", None) is None:
            raise SpecError("plant `gymnasium` needs a batch with reset seeds (drawn by the plant's sample_batch)")
        B = batch.seeds.numel()
        dtype = batch.x0.dtype
        env = self.vector_env(B)
        obs_np, _ = env.reset(seed=[int(s) for s in batch.seeds])
        x = torch.as_tensor(np.asarray(obs_np, dtype=np.float64), dtype=dtype)
        s = estimator.init(x, x)
        xs, us, rs, alive_l, iters, stats, obs_l = [x], [], [], [], [], [], []
        alive = torch.ones(B, dtype=torch.bool)
        failed = torch.zeros(B, dtype=torch.bool)
        warm = None
        lo, hi = self.act_lo.to(dtype), self.act_hi.to(dtype)
        for _t in range(T):
            obs = estimator.observe(s, x)
            u, info = policy(obs, warm_start=warm) if warm_start else policy(obs)
            if info is not None:
                bad = info.status != 0
                if bool(bad.any()):
                    u = torch.where(bad[:, None], _fallback_input(policy, u), u)
                    failed = failed | (bad & alive)
                iters.append(info.iterations.to(torch.int32))
                stats.append(info.status.to(torch.int32))
                warm = policy.next_warm_start(info) if warm_start else None
            else:
                iters.append(torch.full((B,), -1, dtype=torch.int32))
                stats.append(torch.full((B,), -1, dtype=torch.int32))
            u = torch.clamp(u.detach(), lo, hi)
            nan_u = ~torch.isfinite(u).all(1)
            failed = failed | (nan_u & alive)
            u_env = torch.where(nan_u[:, None], torch.zeros_like(u), u)
            obs_np, r, term, trunc, infos = env.step(u_env.numpy().astype(env.single_action_space.dtype))
            done = torch.as_tensor(np.logical_or(term, trunc))
            if bool(done.any()) and "final_obs" in infos:  # SAME_STEP autoreset: obs_np already restarted
                obs_np = np.array(obs_np, dtype=np.float64)
                for i in np.nonzero(np.asarray(done))[0]:
                    obs_np[i] = np.asarray(infos["final_obs"][i], dtype=np.float64)
            x_next = torch.as_tensor(np.asarray(obs_np, dtype=np.float64), dtype=dtype)
            x_next = torch.where(alive[:, None], x_next, x)  # held after the episode ended
            rs.append(torch.where(alive, torch.as_tensor(np.asarray(r, dtype=np.float64), dtype=dtype), torch.zeros((), dtype=dtype)))
            alive_l.append(alive.clone())
            s = estimator.update(s, y=x, u=u, y_next=x_next, x_next=x_next)
            if keep_obs:
                obs_l.append(obs.detach())
            us.append(u)
            xs.append(x_next)
            x = x_next
            alive = alive & ~done
        xs_t = torch.stack(xs)
        failed = failed | ~torch.isfinite(xs_t).all(dim=(0, 2))
        return EnvTrajectory(
            x=xs_t, u=torch.stack(us), w=torch.zeros(T, B, 0, dtype=dtype), y=xs_t, qp_iters=torch.stack(iters),
            qp_status=torch.stack(stats), failed=failed, obs=torch.stack(obs_l) if keep_obs else None,
            reward=torch.stack(rs), alive=torch.stack(alive_l),
        )


def lift_spec_fields(cls, v: Any) -> Any:
    """``plant: {kind: gymnasium, id: X}``: fields of the plant's parameters given next to `kind`
    move into `params`."""
    if not isinstance(v, dict):
        return v
    fields = getattr(cls, "spec_fields", ())
    lifted = {k: v[k] for k in v if k in fields}
    if not lifted:
        return v
    out = {k: x for k, x in v.items() if k not in lifted}
    out["params"] = {**lifted, **(out.get("params") or {})}
    return out


# ------------------------------------------------------------------------------ loss and metric
class ReturnLoss:
    """J_i = −scale · Σ_t γ^t r_t (B,) from an `EnvTrajectory` (steps after the episode ended are zero)."""

    def __init__(self, cfg, plant=None, dtype=None):
        self.cfg = cfg  # the spec's objective.loss section

    def __call__(self, traj) -> Tensor:
        r = getattr(traj, "reward", None)
        if r is None:
            raise SpecError("objective.loss: `return` needs a trajectory with rewards (a gymnasium plant)")
        g = self.cfg.discount ** torch.arange(r.shape[0], dtype=r.dtype)
        return -self.cfg.scale * (g[:, None] * r).sum(0)


def return_metrics(exp, traj, spec) -> tuple[dict[str, np.ndarray], dict]:
    """The undiscounted episode return Σ_t r_t per rollout, its spread, and the episode length."""
    r = getattr(traj, "reward", None)
    if r is None:
        raise SpecError(f"eval.metrics: `return` needs an environment's rewards; plant `{exp.plant.name}` reports none")
    ret = r.sum(0).cpu().numpy()
    length = traj.alive.sum(0).cpu().numpy().astype(float)
    return {"return": ret, "episode_length": length}, {
        "return_min": float(ret.min()), "return_p05": float(np.percentile(ret, 5)), "return_std": float(ret.std()),
        "episodes": int(ret.size),
    }


__all__ = ["GymnasiumPlant", "GymnasiumParams", "EnvBatch", "EnvTrajectory", "ReturnLoss", "return_metrics", "lift_spec_fields"]
