"""A trajectory's first rollouts to the MCAP log: which signals the spec's `log.signals` keeps,
with the plant's names for their channels."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _rollout_params(traj, i: int) -> dict[str, float]:
    """Rollout i's plant parameters from the trajectory's per-rollout `p` (a scalar applies to all)."""
    import torch

    out = {}
    for k, v in (getattr(traj, "p", None) or {}).items():
        if torch.is_tensor(v):
            out[k] = float(v.reshape(-1)[i] if v.numel() > 1 else v.reshape(-1)[0])
        elif np.ndim(v) == 0:
            out[k] = float(v)
    return out


def log_rollouts(exp, traj, J, path: Path, metadata: dict, label: str, n: int, log: object | None = None):
    """Append the first n rollouts of a trajectory to the MCAP log at `path` (rewritten atomically);
    returns the log, to be passed back in for the next append."""
    from e2eqp_cli.logs.mcap import RolloutLog

    if log is None:
        log = RolloutLog(path, metadata)
    plant = exp.plant
    sig = exp.spec.log.signals
    n = min(n, traj.x.shape[1])
    for i in range(n):
        s = {}
        if "state" in sig:
            s["state"] = (list(plant.state_names), traj.x[:, i].detach().cpu().numpy())
        if "input" in sig:
            s["input"] = (list(plant.input_names), traj.u[:, i].detach().cpu().numpy())
        if "disturbance" in sig and plant.nw:
            s["disturbance"] = (list(plant.disturbance_names), traj.w[:, i].detach().cpu().numpy())
        if "qp" in sig:
            s["qp"] = (["iterations", "status"], np.stack([traj.qp_iters[:, i].cpu().numpy(), traj.qp_status[:, i].cpu().numpy()], 1))
        pose = None
        if "pose" in sig and hasattr(plant, "pose"):
            pose = plant.pose(traj.x[:, i].detach()).cpu().numpy()
        log.add(i, plant.dt, s, loss=float(J[i]) if "loss" in sig else None, pose=pose, label=label,
                params=_rollout_params(traj, i))
    log.flush()
    return log
