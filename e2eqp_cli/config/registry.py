"""The registries' change counter: registering a structure, plant, disturbance, estimator, loss,
risk operator or eval metric bumps it, and the schema (`e2eqp_cli.config.schema.current()`) is
generated again from the registries on its next use."""

from __future__ import annotations

_version = 0


def changed() -> None:
    global _version
    _version += 1


def version() -> int:
    return _version
