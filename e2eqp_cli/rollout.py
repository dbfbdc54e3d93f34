"""The batched closed loop of DESIGN.md and the per-rollout losses J_i.

for t in 0..T-1:  y_t = output(x_t) + σ v_t;  obs_t = estimator(…);  u_t = π_θ(obs_t);
                  x_{t+1} = f_p(x_t, u_t, w_t)
A QP that fails (status ≠ 0) in a rollout applies the policy's fallback input (the readout of
z = 0, i.e. the operating point's input), is counted, and its rollout is flagged: it never
silently becomes a NaN in the loss.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import torch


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
        u, info = policy(obs, warm_start=warm) if warm_start else policy(obs)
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


def _mat(value, n: int, dtype, device=None) -> torch.Tensor:
    """Spec matrix -> (n, n): scalar × I, list -> diag, rows -> matrix."""
    t = torch.as_tensor(value, dtype=dtype, device=device)
    if t.dim() == 0:
        return t * torch.eye(n, dtype=dtype, device=device)
    if t.dim() == 1:
        if t.numel() != n:
            from e2eqp_cli.errors import SpecError

            raise SpecError(f"expected a diagonal of {n} values, got {t.numel()}")
        return torch.diag(t)
    if tuple(t.shape) != (n, n):
        from e2eqp_cli.errors import SpecError

        raise SpecError(f"expected a {n}×{n} matrix, got {tuple(t.shape)}")
    return t


def _sqrtm_psd(M: torch.Tensor) -> torch.Tensor:
    evals, evecs = torch.linalg.eigh(M)
    return evecs @ torch.diag(evals.clamp_min(0).sqrt()) @ evecs.T


class Loss:
    """Per-rollout loss J_i (B,) from a trajectory, as the spec's `objective.loss` says."""

    def __init__(self, spec, plant, dtype=torch.float64):
        self.cfg = spec.objective.loss
        self.kind = self.cfg.kind
        nx, nu = plant.nx, plant.nu
        c = self.cfg
        if self.kind == "touchdown":
            from e2eqp_cli.plants.touchdown import TouchdownLoss

            self.touchdown = TouchdownLoss(c, plant, dtype)
            return
        if self.kind == "gain_ratio":
            self.Qh = _sqrtm_psd(_mat(c.Q_e, nx, dtype))
            self.Rh = _sqrtm_psd(_mat(c.R_e, nu, dtype))
            return
        self.Q = _mat(c.Q, nx, dtype)
        self.R = _mat(c.R, nu, dtype)
        names = list(plant.state_names)
        from e2eqp_cli.errors import SpecError, did_you_mean

        for n in c.wrap:
            if n not in names:
                raise SpecError(f"objective.loss.wrap: `{plant.name}` has no state `{n}`; states: {', '.join(names)}.{did_you_mean(n, names)}")
        self.wrap = torch.tensor([names.index(n) for n in c.wrap], dtype=torch.long)
        ref = torch.zeros(nx, dtype=dtype) if c.reference is None else torch.as_tensor(c.reference, dtype=dtype)
        if ref.numel() != nx:
            raise SpecError(f"objective.loss.reference: expected {nx} values (states of `{plant.name}`), got {ref.numel()}")
        self.ref = ref
        if c.input_reference == "operating_point":
            op = c.terminal_operating_point or "hover"
            self.uref = torch.as_tensor(plant.operating_point(op)[1], dtype=dtype)
        elif c.input_reference is None:
            self.uref = torch.zeros(nu, dtype=dtype)
        else:
            self.uref = torch.as_tensor(c.input_reference, dtype=dtype)
        self.P = None
        if c.terminal == "dare":
            if c.terminal_operating_point is None:
                raise SpecError("objective.loss.terminal: `dare` needs objective.loss.terminal_operating_point")
            import numpy as np
            import scipy.linalg

            x0, u0 = plant.operating_point(c.terminal_operating_point)
            A, Bm, _ = plant.linearize(torch.as_tensor(x0, dtype=torch.float64), torch.as_tensor(u0, dtype=torch.float64))
            Rm = self.R.numpy() if float(self.R.abs().sum()) > 0 else np.eye(nu)
            P = scipy.linalg.solve_discrete_are(A.numpy(), Bm.numpy(), self.Q.numpy(), Rm)
            self.P = torch.as_tensor(P, dtype=dtype)
        elif c.terminal != "none":
            self.P = _mat(c.terminal, nx, dtype)

    def error(self, x: torch.Tensor) -> torch.Tensor:
        e = x - self.ref.to(x)
        if self.wrap.numel():
            ew = e[..., self.wrap]
            e = e.clone()
            e[..., self.wrap] = torch.atan2(torch.sin(ew), torch.cos(ew))
        return e

    def __call__(self, traj) -> torch.Tensor:
        c = self.cfg
        x, u = traj.x, traj.u
        if self.kind == "touchdown":
            return self.touchdown(traj)
        if self.kind == "gain_ratio":
            e = torch.cat([x[:-1] @ self.Qh.to(x).T, u @ self.Rh.to(x).T], dim=-1)
            from e2eqp_cli.risk import gain_ratio

            return gain_ratio(e, traj.w, c.discard)
        T = u.shape[0]
        ex = self.error(x[c.discard:T])
        du = u[c.discard:] - self.uref.to(u)
        J = torch.einsum("tbi,ij,tbj->b", ex, self.Q.to(x), ex) + torch.einsum("tbi,ij,tbj->b", du, self.R.to(x), du)
        if self.P is not None:
            eT = self.error(x[T])
            term = torch.einsum("bi,ij,bj->b", eT, self.P.to(x), eT)
            if c.terminal_gate is not None and self.wrap.numel():
                near = eT[:, self.wrap].abs().amax(dim=1) < c.terminal_gate
                term = torch.where(near, term, torch.zeros_like(term))
            J = J + term
        return c.scale * J


def finite_or_masked(J: torch.Tensor, failed: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Replace the losses of failed (or non-finite) rollouts by the detached worst finite loss, so
    they carry no gradient and no NaN, and say how many there were."""
    bad = failed | ~torch.isfinite(J)
    n_bad = int(bad.sum())
    if n_bad == 0:
        return J, 0
    good = J.detach()[~bad]
    fill = good.max() if good.numel() else torch.tensor(math.inf, dtype=J.dtype)
    return torch.where(bad, fill.to(J), J), n_bad
