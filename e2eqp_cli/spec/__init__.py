"""Spec schema and loading (torch-free at import time)."""

from e2eqp_cli.spec.loader import LoadedSpec, load_spec, resolved_yaml
from e2eqp_cli.spec.schema import Spec

__all__ = ["LoadedSpec", "Spec", "load_spec", "resolved_yaml"]
