"""A trained e2eqp policy as a Gymnasium-compatible agent: ``action = agent(obs)``.

    agent = PolicyAgent.from_run("runs/gym_pendulum/<stamp>")   # or a spec: its newest run
    obs, _ = env.reset(seed=0)
    while True:
        obs, r, terminated, truncated, _ = env.step(agent(obs))
        ...

`obs` is one observation (n_obs,) or a batch (B, n_obs) (a vector env's), as numpy or torch;
the action is a numpy array (nu,) or (B, nu) in ``action_dtype`` (float32, Gymnasium's Box
default), clipped to the plant's input bounds (the environment's action space for a gymnasium
plant). The policy is the same module training used: for a QP policy one batched QP solve per
call; a member whose QP fails gets the policy's fallback input, as in a rollout. Only stateless
observation maps are wrapped (estimator `none`): an observer's state belongs to one episode.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from e2eqp_cli.errors import ShapeError, SpecError


class PolicyAgent:
    """``agent(obs) -> action`` for a built experiment's policy (see the module docstring)."""

    def __init__(self, exp, *, action_dtype=np.float32):
        if getattr(exp.estimator, "kind", "none") != "none":
            raise SpecError(
                f"PolicyAgent: the spec's estimator `{exp.estimator.kind}` keeps state across steps; an agent maps "
                "one observation to one action (estimator: none)"
            )
        self.exp = exp
        self.policy = exp.policy
        self.n_obs = self.policy.n_obs
        self.nu = exp.plant.nu
        self.action_dtype = action_dtype
        bounds = exp.plant.input_bounds()
        self.bounds = None if bounds is None else (bounds[0].to(exp.dtype), bounds[1].to(exp.dtype))

    @classmethod
    def from_run(cls, target: str | Path, out_root: str | Path = "runs", **kw) -> PolicyAgent:
        """The trained policy of a run directory (or of a spec's newest run) with its checkpoint."""
        from e2eqp_cli.assemble import build_experiment
        from e2eqp_cli.evaluate import _load_target

        ls, run, _ = _load_target(Path(target), Path(out_root), [], False)
        if run is None or not run.checkpoint.exists():
            raise SpecError(f"{target}: no trained run with a checkpoint.pt (train it first: e2eqp train)")
        exp = build_experiment(ls)
        from e2eqp_cli.runs import load_checkpoint

        exp.load_state_dict(load_checkpoint(run.checkpoint)["model"])  # weights_only: no pickle runs
        return cls(exp, **kw)

    def __call__(self, obs) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs.detach().cpu() if isinstance(obs, torch.Tensor) else obs, dtype=np.float64),
                            dtype=self.exp.dtype)
        single = x.dim() == 1
        if single:
            x = x[None]
        if x.dim() != 2 or x.shape[1] != self.n_obs:
            raise ShapeError(f"obs: expected shape ({self.n_obs},) or (B, {self.n_obs}), got {tuple(x.shape)}")
        from e2eqp_cli.rollout import _fallback_input

        with torch.no_grad():
            u, info = self.policy(x)
            if info is not None and bool((info.status != 0).any()):
                u = torch.where((info.status != 0)[:, None], _fallback_input(self.policy, u), u)
            if self.bounds is not None:
                u = torch.clamp(u, self.bounds[0], self.bounds[1])
        a = u.cpu().numpy().astype(self.action_dtype)
        return a[0] if single else a

    @property
    def action_space(self):
        """The action Box (needs gymnasium)."""
        from e2eqp_cli.plants.gym_env import import_gymnasium

        gym = import_gymnasium()
        lo, hi = self.bounds if self.bounds is not None else (torch.full((self.nu,), -np.inf), torch.full((self.nu,), np.inf))
        return gym.spaces.Box(lo.numpy().astype(self.action_dtype), hi.numpy().astype(self.action_dtype), dtype=self.action_dtype)


__all__ = ["PolicyAgent"]
