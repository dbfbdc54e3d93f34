"""The `landing` metric: the lander's touchdown state at the final time."""

from __future__ import annotations

import numpy as np

from e2eqp_cli.metrics import register_metric
from e2eqp_cli.metrics import state_index as _idx


def landing_metrics(exp, traj, spec) -> tuple[dict[str, np.ndarray], dict]:
    """Touchdown at the final time: horizontal miss distance, speed, tilt, constraint checks."""
    plant = exp.plant
    x = traj.x.detach().cpu().numpy()
    xT = x[-1]
    ref = np.asarray(spec.objective.loss.reference or [0.0] * plant.nx)
    iy, iz, iphi = _idx(plant, "y"), _idx(plant, "z"), _idx(plant, "phi")
    ivy, ivz = _idx(plant, "ydot", "y_dot"), _idx(plant, "zdot", "z_dot")
    err = np.abs(xT[:, iy] - ref[iy])
    speed = np.hypot(xT[:, ivy], xT[:, ivz])
    tilt = np.abs(xT[:, iphi])
    per = {"landing_error": err, "touchdown_speed": speed, "tilt": tilt, "final_altitude": xT[:, iz]}
    exp_out = {f"fraction_within_{r:g}m": float(np.mean(err <= r)) for r in spec.eval.radii}
    return per, exp_out


register_metric("landing", landing_metrics)
