"""`return`: the episode return of an environment's rewards (black-box plants, plants/gym_env.py)."""

from __future__ import annotations

from e2eqp_cli.metrics import register_metric


def return_metrics(exp, traj, spec):
    """The undiscounted episode return Σ_t r_t per rollout, its spread, and the episode length."""
    from e2eqp_cli.plants.gym_env import return_metrics as f

    return f(exp, traj, spec)


def return_summary(per, spec) -> dict:
    """`return_metrics`' fleet summary from per-vehicle values (a fleet evaluated in shards)."""
    import numpy as np

    ret = np.asarray(per["return"])
    return {"return_min": float(ret.min()), "return_p05": float(np.percentile(ret, 5)), "return_std": float(ret.std()),
            "episodes": int(ret.size)}


register_metric("return", return_metrics, summary=return_summary)
