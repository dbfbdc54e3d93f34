"""The batched closed loop of DESIGN.md (the losses and L live in `e2eqp_cli.objective`).

for t in 0..T-1:  y_t = output(x_t) + σ v_t;  obs_t = estimator(…);  u_t = π_θ(obs_t);
                  x_{t+1} = f_p(x_t, u_t, w_t)
A QP that fails (status ≠ 0) in a rollout applies the policy's fallback input (the readout of
z = 0, i.e. the operating point's input), is counted, and its rollout is flagged: it never
silently becomes a NaN in the loss.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch

_MOVED = {"Loss": "QuadraticLoss", "finite_or_masked": "finite_or_masked"}


def __getattr__(name: str):
    """Old homes of names the objective module owns now (kept importable for code written against
    them), resolved on use: the objective imports the plants, which import this module."""
    if name in _MOVED:
        from e2eqp_cli import objective

        return getattr(objective, _MOVED[name])
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass
class Trajectory:
    """x (T+1, B, nx), u (T, B, nu), w (T, B, nw), y (T+1, B, ny), obs (T, B, n_obs) when kept,
    qp_iters / qp_status (T, B) (−1 where the policy solves no QP), failed (B,) bool."""

    x: torch.Tensor
    u: torch.Tensor
    w: torch.Tensor
    y: torch.Tensor
    qp_iters: torch.Tensor
    qp_status: torch.Tensor
    failed: torch.Tensor
    obs: torch.Tensor | None = None
    p: dict | None = None  # the batch's per-rollout plant parameters (event reconstruction, e.g. touchdown time)

    @property
    def qp_failures(self) -> int:
        return int((self.qp_status > 0).sum())


def rollout(plant, policy, estimator, batch, T: int, *, keep_obs: bool = False, warm_start: bool = True) -> Trajectory:
    if hasattr(plant, "rollout"):  # a stateful black box (gymnasium) closes the loop itself
        return plant.rollout(policy, estimator, batch, T, keep_obs=keep_obs, warm_start=warm_start)
    scope = getattr(policy, "rollout_scope", None)
    with scope() if scope is not None else contextlib.nullcontext():
        return _rollout(plant, policy, estimator, batch, T, keep_obs=keep_obs, warm_start=warm_start)


def _rollout(plant, policy, estimator, batch, T: int, *, keep_obs: bool, warm_start: bool) -> Trajectory:
    x = batch.x0
    B = x.shape[0]
    noise = getattr(estimator, "noise", 0.0)
    y = plant.output(x) + noise * batch.v[0]
    s = estimator.init(x, y)
    xs, us, ys, obs_l, iters, stats = [x], [], [y], [], [], []
    failed = torch.zeros(B, dtype=torch.bool, device=x.device)
    warm = None
    for t in range(T):
        obs = estimator.observe(s, x)
        diverged = ~torch.isfinite(obs.detach()).all(-1)
        if bool(diverged.any()):  # a diverged member: the QP gets a zero observation, the member is failed
            obs = torch.where(diverged[:, None], torch.zeros_like(obs), obs)
            failed = failed | diverged
        u, info = policy(obs, warm_start=warm) if warm_start else policy(obs)
        if bool(diverged.any()):
            u = torch.where(diverged[:, None], _fallback_input(policy, u), u)
        if info is not None:
            bad = info.status != 0
            if bool(bad.any()):
                fallback = _fallback_input(policy, u)
                u = torch.where(bad[:, None], fallback, u)
                failed = failed | bad
            iters.append(info.iterations.to(torch.int32))
            stats.append(info.status.to(torch.int32))
            warm = policy.next_warm_start(info) if warm_start else None
        else:
            iters.append(torch.full((B,), -1, dtype=torch.int32, device=x.device))
            stats.append(torch.full((B,), -1, dtype=torch.int32, device=x.device))
        x_next = plant.step(x, u, batch.w[t], batch.p)
        y_next = plant.output(x_next) + noise * batch.v[min(t + 1, batch.v.shape[0] - 1)]
        s = estimator.update(s, y=y, u=u, y_next=y_next, x_next=x_next)
        if keep_obs:
            obs_l.append(obs.detach())
        us.append(u)
        xs.append(x_next)
        ys.append(y_next)
        x, y = x_next, y_next
    xs_t = torch.stack(xs)
    failed = failed | ~torch.isfinite(xs_t.detach()).all(dim=(0, 2))
    return Trajectory(
        x=xs_t, u=torch.stack(us), w=batch.w[:T], y=torch.stack(ys),
        qp_iters=torch.stack(iters), qp_status=torch.stack(stats), failed=failed,
        obs=torch.stack(obs_l) if keep_obs else None, p=batch.p,
    )


def _fallback_input(policy, u: torch.Tensor) -> torch.Tensor:
    """The input a failed QP applies: the readout of z = 0 (the operating point's input)."""
    if hasattr(policy, "fallback_input"):
        return policy.fallback_input(u.shape[0]).to(u)
    u_op = getattr(policy, "u_op", None)
    if u_op is not None:
        return torch.as_tensor(u_op).to(u).expand_as(u)
    return torch.zeros_like(u)
