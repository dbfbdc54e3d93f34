"""The `landing` metric: the lander's state at touchdown (the event and its math live with the
plant in `e2eqp_cli/plants/touchdown.py`; `miss_at_T`, the fixed-time miss reported before the
plant had a ground, is kept beside it)."""

from __future__ import annotations

from e2eqp_cli.metrics import register_metric
from e2eqp_cli.plants.touchdown import landing_metrics


def landing_summary(per, spec) -> dict:
    """`landing_metrics`' fleet summary from per-vehicle values (a fleet evaluated in shards)."""
    import numpy as np

    err = np.asarray(per["landing_error"])
    landed = np.asarray(per["landed"]) > 0.5
    out = {f"fraction_within_{r:g}m": float(np.mean(err <= r)) for r in spec.eval.radii}
    out["landed_fraction"] = float(landed.mean())
    out["not_landed"] = [int(i) for i in np.nonzero(~landed)[0]]
    out["worst_vehicle"] = int(np.argmax(err))
    return out


register_metric("landing", landing_metrics, summary=landing_summary)
