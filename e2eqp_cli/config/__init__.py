"""Spec schema and loading: the models of `schema` (generated from the registries) and `load_spec`.

The names are resolved on first use, so that a module the schema imports (`blackbox_spec`) can
itself import `config.types` without a cycle through the loader."""

from __future__ import annotations

_LOADER = ("LoadedSpec", "load_spec", "resolved_yaml")


def __getattr__(name: str):
    if name == "Spec":  # the model of the registries as they are now
        from e2eqp_cli.config.schema import current

        return current()
    if name in _LOADER:
        from e2eqp_cli.config import loader

        return getattr(loader, name)
    raise AttributeError(name)


__all__ = ["LoadedSpec", "Spec", "load_spec", "resolved_yaml"]
