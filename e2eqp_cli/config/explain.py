"""`e2eqp validate --explain`: every spec field with its type, default and description."""

from __future__ import annotations

import typing

from pydantic import BaseModel
from pydantic_core import PydanticUndefined

from e2eqp_cli.config.schema import current


def _models(ann: typing.Any) -> list[type[BaseModel]]:
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return [ann]
    out: list[type[BaseModel]] = []
    for a in typing.get_args(ann):
        out.extend(m for m in _models(a) if m not in out)
    return out


def _type_name(ann: typing.Any) -> str:
    s = str(ann).replace("typing.", "").replace("e2eqp_cli.config.schema.", "").replace("e2eqp_cli.config.types.", "")
    return s if len(s) < 60 else s[:57] + "..."


def explain_schema() -> str:
    lines: list[str] = []
    seen: set[type] = set()

    def walk(model: type[BaseModel], prefix: str, depth: int) -> None:
        if model in seen and depth > 0:
            return
        seen.add(model)
        doc = (model.__doc__ or "").strip().splitlines()
        if doc and depth > 0:
            lines.append("  " * depth + f"# {doc[0]}")
        for name, f in model.model_fields.items():
            default = "" if f.default is PydanticUndefined else f" = {f.default!r}"
            if f.default_factory is not None:
                default = " = (default)"
            if f.is_required():
                default = " (required)"
            desc = f" — {f.description}" if f.description else ""
            lines.append("  " * depth + f"{prefix}{name}: {_type_name(f.annotation)}{default}{desc}")
            for sub in _models(f.annotation):
                if sub is not model and sub.__name__ not in ("Distribution",):
                    walk(sub, f"{prefix}{name}.", depth + 1)

    walk(current(), "", 0)
    from e2eqp_cli.disturbances import DISTURBANCES
    from e2eqp_cli.estimators import ESTIMATORS
    from e2eqp_cli.metrics import METRICS
    from e2eqp_cli.objective import LOSSES
    from e2eqp_cli.plants import PLANTS
    from e2eqp_cli.policies import STRUCTURES
    from e2eqp_cli.risk import RISKS

    lines.append("")
    lines.append("registered kinds (each from its registry):")
    for what, reg in (("policy.structure", STRUCTURES), ("estimator.kind", ESTIMATORS), ("disturbance.kind", DISTURBANCES),
                      ("objective.loss.kind", LOSSES), ("objective.over_*.kind", RISKS)):
        lines.append(f"  {what}: " + ", ".join(f"{k} ({_first_line(v.spec)})" for k, v in reg.items()))
    lines.append("  eval.metrics: " + ", ".join(f"{k} ({m.description})" for k, m in METRICS.items()))
    lines.append("")
    lines.append("plant kinds and their params:")
    for kind, cls in sorted(PLANTS.items()):
        lines.append(f"  {kind} (randomizable: {', '.join(cls.randomizable) or 'none'})")
        for name, f in cls.Params.model_fields.items():
            lines.append(f"    params.{name} = {f.default!r} — {f.description or ''}")
    lines.append("")
    lines.append("distributions: a number, {uniform: [lo, hi]}, {normal: [mean, std]}, {loguniform: [lo, hi]}, {choice: [...]}")
    return "\n".join(lines)


def _first_line(model: type) -> str:
    return ((model.__doc__ or "").strip().splitlines() or [""])[0].rstrip(".")
