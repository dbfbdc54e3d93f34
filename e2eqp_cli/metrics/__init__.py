"""Evaluation metrics an experiment names in `eval.metrics`, registered by name in `METRICS`.

A metric is `fn(exp, traj, spec) -> (per_rollout: {name: array (B,)}, summary: {name: float})`;
its optional `summary(per, spec) -> summary` recomputes the summary from per-vehicle values (the
gathered ones of a fleet evaluated in shards, `evaluate.evaluate_fleet`), so it is exact over a
whole fleet;
one module per metric (the physical event it measures and its thresholds live there, never in
the generic evaluation).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

from e2eqp_cli.errors import SpecError, did_you_mean


@dataclass(frozen=True)
class Metric:
    name: str
    fn: Callable
    description: str = ""
    summary: Callable | None = None  # (per: {name: (n,)}, spec) -> the same summary as fn's


METRICS: dict[str, Metric] = {}

BUILTIN = ("landing", "cartpole", "tracking", "episode_return")


def register_metric(name: str, fn: Callable, description: str = "", summary: Callable | None = None) -> None:
    METRICS[name] = Metric(name, fn, description or (fn.__doc__ or "").strip().splitlines()[0], summary)
    from e2eqp_cli.config import registry

    registry.changed()


def get_metric(name: str) -> Metric:
    if name not in METRICS:
        known = list(METRICS)
        raise SpecError(f"eval.metrics: unknown metric `{name}`; known: {', '.join(known)}.{did_you_mean(name, known)}")
    return METRICS[name]


def state_index(plant, *names) -> int:
    """Index of the first of `names` that is a state of the plant (spellings differ: ydot, y_dot)."""
    states = list(plant.state_names)
    for n in names:
        if n in states:
            return states.index(n)
    raise SpecError(f"eval.metrics: plant `{plant.name}` has no state {' or '.join(f'`{n}`' for n in names)}; states: {', '.join(states)}")


for _m in BUILTIN:
    importlib.import_module(f"e2eqp_cli.metrics.{_m}")
