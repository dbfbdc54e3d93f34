"""The `cartpole_upright` metric: the pole held upright over the last second."""

from __future__ import annotations

import numpy as np

from e2eqp_cli.metrics import register_metric
from e2eqp_cli.metrics import state_index as _idx


def cartpole_metrics(exp, traj, spec) -> tuple[dict[str, np.ndarray], dict]:
    """Upright over the last second: |θ − π| < 0.1 rad and |θ̇| < 0.5 rad/s at every step."""
    plant = exp.plant
    x = traj.x.detach().cpu().numpy()
    ith, ithd = _idx(plant, "theta"), _idx(plant, "theta_dot")
    n_last = max(1, int(round(1.0 / plant.dt)))
    th = x[-n_last:, :, ith]
    dev = np.abs(np.arctan2(np.sin(th - np.pi), np.cos(th - np.pi)))
    ok = (dev < 0.1).all(0) & (np.abs(x[-n_last:, :, ithd]) < 0.5).all(0)
    per = {"final_angle_error": dev[-1], "upright": ok.astype(float)}
    return per, {"success_rate": float(ok.mean())}


def cartpole_summary(per, spec) -> dict:
    """`cartpole_metrics`' fleet summary from per-vehicle values (a fleet evaluated in shards)."""
    return {"success_rate": float((np.asarray(per["upright"]) > 0.5).mean())}


register_metric("cartpole_upright", cartpole_metrics, summary=cartpole_summary)
