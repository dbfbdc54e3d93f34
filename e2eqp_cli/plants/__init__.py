"""Plant simulators, one module each, registered by kind name in `PLANTS`."""

from __future__ import annotations

from e2eqp_cli.errors import SpecError, did_you_mean
from e2eqp_cli.plants.base import ContinuousPlant, Plant, PlantParams
from e2eqp_cli.plants.cartpole import CartPole
from e2eqp_cli.plants.double_integrator import DoubleIntegrator
from e2eqp_cli.plants.gym_env import GymnasiumPlant
from e2eqp_cli.plants.lander import Lander
from e2eqp_cli.plants.lti import LTI
from e2eqp_cli.plants.mass_spring_damper import MassSpringDamper
from e2eqp_cli.plants.mujoco_model import MujocoPlant
from e2eqp_cli.plants.pendulum import Pendulum
from e2eqp_cli.plants.quadrotor import Quadrotor

PLANTS: dict[str, type[Plant]] = {cls.name: cls for cls in (LTI, DoubleIntegrator, MassSpringDamper, CartPole, Lander, Quadrotor)}
PLANTS.update({cls.name: cls for cls in (Pendulum, GymnasiumPlant, MujocoPlant)})  # black boxes: differentiable = False


def register_plant(cls: type[Plant]) -> type[Plant]:
    """Register a plant class under its `name` (usable as a decorator); the schema's plant kinds,
    "did you mean" and `validate --explain` read `PLANTS`."""
    PLANTS[cls.name] = cls
    from e2eqp_cli.config import registry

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


def make_plant(name: str, params: dict | PlantParams | None = None, base_dir=None) -> Plant:
    """Instantiate the plant registered as `name` with validated `params`; a plant that reads a
    file (mujoco) resolves a relative path against `base_dir` (the spec file's directory)."""
    cls = get_plant_class(name)
    if base_dir is not None and isinstance(params, dict) and hasattr(cls, "resolve_params"):
        params = cls.resolve_params(params, base_dir)
    return cls(params)


__all__ = ["PLANTS", "register_plant", "Plant", "ContinuousPlant", "PlantParams", "get_plant_class", "make_plant"]
