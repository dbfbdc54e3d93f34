"""Plant simulators, one module each, registered by kind name in `PLANTS`."""

from __future__ import annotations

from e2eqp_cli.errors import SpecError, did_you_mean
from e2eqp_cli.plants.base import ContinuousPlant, Plant, PlantParams
from e2eqp_cli.plants.cartpole import CartPole
from e2eqp_cli.plants.double_integrator import DoubleIntegrator
from e2eqp_cli.plants.lander import Lander
from e2eqp_cli.plants.lti import LTI
from e2eqp_cli.plants.mass_spring_damper import MassSpringDamper
from e2eqp_cli.plants.quadrotor import Quadrotor

PLANTS: dict[str, type[Plant]] = {cls.name: cls for cls in (LTI, DoubleIntegrator, MassSpringDamper, CartPole, Lander, Quadrotor)}


def register_plant(cls: type[Plant]) -> type[Plant]:
    """Register a plant class under its `name` (usable as a decorator); the schema's plant kinds,
    "did you mean" and `validate --explain` read `PLANTS`."""
    PLANTS[cls.name] = cls
    from e2eqp_cli.spec import registry

    registry.changed()
    return cls


def get_plant_class(name: str) -> type[Plant]:
    """The plant class registered as `name`; unknown names raise SpecError with a suggestion."""
    try:
        return PLANTS[name]
    except (KeyError, TypeError):
        known = sorted(PLANTS)
        raise SpecError(
            f"unknown plant kind `{name}`; known: {', '.join(known)}.{did_you_mean(str(name), known)}"
        ) from None


def make_plant(name: str, params: dict | PlantParams | None = None) -> Plant:
    """Instantiate the plant registered as `name` with validated `params`."""
    return get_plant_class(name)(params)


__all__ = ["PLANTS", "register_plant", "Plant", "ContinuousPlant", "PlantParams", "get_plant_class", "make_plant"]
