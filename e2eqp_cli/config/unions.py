"""Union members of the spec schema, for error messages: the member a section's tag names, the
member pydantic validated against (its tag in pydantic's own error location), every member tag."""

from __future__ import annotations

from typing import Any

from e2eqp_cli.config import schema


def model_of(ann: Any, tag: Any = None) -> Any:
    import typing

    models = models_of(ann)
    for m in models:
        for key in ("kind", "structure"):
            f = m.model_fields.get(key)
            if tag is not None and f is not None and tag in typing.get_args(f.annotation):
                return m
    return models[0] if models else None


def loc_tag(given_loc: tuple, loc: tuple, j: int) -> Any:
    """The element pydantic put after the j-th element of the cleaned `loc` in its own location
    (a union member's tag), or None."""
    k = 0
    for i, p in enumerate(given_loc):
        if k < len(loc) and p == loc[k]:
            if k == j:
                nxt = given_loc[i + 1] if i + 1 < len(given_loc) else None
                return nxt if nxt != (loc[j + 1] if j + 1 < len(loc) else None) else None
            k += 1
    return None


def member_tags() -> set:
    """Every `kind`/`structure` value of the schema's union members."""
    import typing

    tags: set = set()
    seen: set = set()

    def visit(model: Any) -> None:
        if id(model) in seen:
            return
        seen.add(id(model))
        for name, f in getattr(model, "model_fields", {}).items():
            if name in ("kind", "structure"):
                tags.update(a for a in typing.get_args(f.annotation) if isinstance(a, str))
            for m in models_of(f.annotation):
                visit(m)

    visit(schema.current())
    return tags


def models_of(ann: Any) -> list:
    import typing

    if isinstance(ann, type) and hasattr(ann, "model_fields"):
        return [ann]
    return [m for a in typing.get_args(ann) for m in models_of(a)]
