"""Spec schema and loading: the models of `schema` (generated from the registries) and `load_spec`."""

from e2eqp_cli.config.loader import LoadedSpec, load_spec, resolved_yaml


def __getattr__(name: str):
    if name == "Spec":  # the model of the registries as they are now
        from e2eqp_cli.config.schema import current

        return current()
    raise AttributeError(name)


__all__ = ["LoadedSpec", "Spec", "load_spec", "resolved_yaml"]
