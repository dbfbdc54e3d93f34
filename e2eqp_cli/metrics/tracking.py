"""The `tracking` metric: position error of a tracking vehicle (quadrotor) to its reference."""

from __future__ import annotations

import numpy as np

from e2eqp_cli.metrics import register_metric


def tracking_metrics(exp, traj, spec) -> tuple[dict[str, np.ndarray], dict]:
    """Position error to the reference: time to reach 10 cm and stay, steady-state (last 2 s), RMS."""
    plant = exp.plant
    ref = np.asarray(spec.objective.loss.reference or [0.0] * plant.nx)
    idx = [i for i, n in enumerate(plant.state_names) if n in ("px", "py", "pz", "x", "y", "z")][:3]
    x = traj.x.detach().cpu().numpy()
    e = np.linalg.norm(x[:, :, idx] - ref[idx], axis=2)  # (T+1, B)
    dt = plant.dt
    inside = e < 0.10
    T1 = e.shape[0]
    settle = np.full(e.shape[1], np.nan)
    for b in range(e.shape[1]):
        outside = np.nonzero(~inside[:, b])[0]
        if outside.size == 0:
            settle[b] = 0.0
        elif outside[-1] < T1 - 1:
            settle[b] = (outside[-1] + 1) * dt
    n_last = max(1, int(round(2.0 / dt)))
    u = traj.u.detach().cpu().numpy()
    per = {
        "time_to_10cm": settle, "steady_state_error": e[-n_last:].mean(0),
        "rms_error": np.sqrt((e ** 2).mean(0)), "control_effort": np.sqrt((np.diff(u, axis=0) ** 2).sum(axis=(0, 2))),
    }
    return per, {"fraction_settled_10cm": float(np.isfinite(settle).mean())}


def tracking_summary(per, spec) -> dict:
    """`tracking_metrics`' fleet summary from per-vehicle values (a fleet evaluated in shards)."""
    return {"fraction_settled_10cm": float(np.isfinite(np.asarray(per["time_to_10cm"])).mean())}


register_metric("tracking", tracking_metrics, summary=tracking_summary)
