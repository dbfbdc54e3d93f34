"""The `landing` metric: the lander's state at touchdown (the event and its math live with the
plant in `e2eqp_cli/plants/touchdown.py`; `miss_at_T`, the fixed-time miss reported before the
plant had a ground, is kept beside it)."""

from __future__ import annotations

from e2eqp_cli.metrics import register_metric
from e2eqp_cli.plants.touchdown import landing_metrics

register_metric("landing", landing_metrics)
