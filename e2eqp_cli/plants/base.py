"""The plant contract: a batched, differentiable, discrete-time simulator.

A plant maps ``x_{t+1} = f_p(x_t, u_t, w_t)`` at the control period ``dt`` for a batch of ``M``
rollouts at once. ``p`` holds per-rollout values of the plant's *randomizable* parameters
(domain randomization); a name left out of ``p`` takes its nominal value from ``params``.

Shapes (``M`` the batch size):
    x: (M, nx) state, u: (M, nu) input, w: (M, nw) disturbance (``(M, 0)`` when nw = 0),
    p: dict name -> (M,) tensor (a 0-dim tensor or a float broadcasts to all members).

Every ``step`` is pure (no hidden state), deterministic, and differentiable in torch; its
dtype and device follow ``x``. Plants with continuous dynamics subclass `ContinuousPlant`,
which holds ``u`` and ``w`` constant over the control period (zero-order hold) and integrates
with classical RK4 at ``params.substeps`` sub-steps.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import ClassVar

import torch
from pydantic import BaseModel, ConfigDict, Field

from e2eqp_cli.errors import ShapeError, SpecError, did_you_mean

Tensor = torch.Tensor
ParamValues = dict[str, Tensor]


class PlantParams(BaseModel):
    """Base of every plant's parameter model: strict, immutable, finite floats only."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, validate_default=True)


class ContinuousParams(PlantParams):
    """Adds the RK4 sub-step count shared by every continuous-time plant."""

    substeps: int = Field(4, ge=1, le=1000, description="RK4 sub-steps per control period (count, >= 1)")


class Plant:
    """Batched discrete-time plant x_{t+1} = f_p(x_t, u_t, w_t) at the control period dt."""

    name: ClassVar[str]
    Params: ClassVar[type[PlantParams]]
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    disturbance_names: tuple[str, ...] = ()
    output_names: tuple[str, ...] = ()
    randomizable: ClassVar[tuple[str, ...]] = ()
    #: physical unit of each state, input, disturbance and output by name ("" where unitless or unknown)
    units: ClassVar[dict[str, str]] = {}

    def unit(self, name: str) -> str:
        """The unit of a state, input, disturbance or output named `name` ("" when not declared)."""
        return self.units.get(name, "")

    def __init__(self, params: dict | PlantParams | None = None):
        if params is None:
            self.params = self.Params()
        elif isinstance(params, self.Params):
            self.params = params
        elif isinstance(params, Mapping):
            self.params = self.Params.model_validate(dict(params))  # ValidationError is a ValueError
        else:
            raise SpecError(
                f"params of plant `{self.name}` must be a dict or {self.Params.__name__}, "
                f"got {type(params).__name__}"
            )

    # ---------------------------------------------------------------- sizes
    @property
    def nx(self) -> int:
        return len(self.state_names)

    @property
    def nu(self) -> int:
        return len(self.input_names)

    @property
    def nw(self) -> int:
        return len(self.disturbance_names)

    @property
    def ny(self) -> int:
        return len(self.output_names)

    @property
    def dt(self) -> float:
        """Control period in seconds."""
        return float(self.params.dt)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.params!r})"

    # ---------------------------------------------------------------- dynamics
    def step(self, x: Tensor, u: Tensor, w: Tensor | None = None, p: Mapping | None = None) -> Tensor:
        """One control period: x (M, nx), u (M, nu), w (M, nw) or None (zeros) -> x_next (M, nx)."""
        x, u, w = self._check_xuw(x, u, w)
        return self._step(x, u, w, self._resolve(p, x))

    def _step(self, x: Tensor, u: Tensor, w: Tensor, P: ParamValues) -> Tensor:
        raise NotImplementedError

    def output(self, x: Tensor) -> Tensor:
        """Noise-free measurement y (M, ny) of x (M, nx); the full state unless a plant says otherwise."""
        self._check_x(x)
        return x

    def energy(self, x: Tensor, p: Mapping | None = None) -> Tensor:
        """Total mechanical energy (M,) in J, for conservation tests."""
        raise NotImplementedError(f"plant `{self.name}` defines no energy")

    def input_bounds(self) -> tuple[Tensor, Tensor] | None:
        """Physical actuator limits (lo, hi), each (nu,) float64, or None when unbounded."""
        return None

    # ---------------------------------------------------------------- linearization
    def linearize(
        self, x0: Tensor, u0: Tensor, p: Mapping | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Discrete-time Jacobians of `step` at (x0, u0, w = 0).

        Args:
            x0: (nx,) state, u0: (nu,) input (unbatched).
            p: name -> float (or one-element tensor) overriding nominal parameters.

        Returns:
            A (nx, nx) = ∂f/∂x, B (nx, nu) = ∂f/∂u, Bw (nx, nw) = ∂f/∂w, float64.
        """
        x0 = self._unbatched(x0, self.nx, "x0")
        u0 = self._unbatched(u0, self.nu, "u0")
        w0 = torch.zeros(self.nw, dtype=torch.float64)
        p1 = {}
        for k, v in (p or {}).items():
            v = torch.as_tensor(v, dtype=torch.float64).detach()
            if v.numel() != 1:
                raise ShapeError(f"p[{k!r}] for linearize must be a scalar, got shape {tuple(v.shape)}")
            p1[k] = v.reshape(1)

        def f(x, u, w):
            return self.step(x[None], u[None], w[None], p1)[0]

        A, B, Bw = torch.autograd.functional.jacobian(f, (x0, u0, w0))
        return A, B, Bw

    # ---------------------------------------------------------------- operating points
    def operating_points(self) -> dict[str, Callable[[], tuple[Tensor, Tensor]]]:
        """Named equilibria: name -> function returning (x0 (nx,), u0 (nu,)) float64."""
        return {}

    def operating_point(self, name: str) -> tuple[Tensor, Tensor]:
        """The named equilibrium (x0 (nx,), u0 (nu,)), float64; unknown name -> SpecError."""
        points = self.operating_points()
        if name not in points:
            known = sorted(points)
            raise SpecError(
                f"unknown operating point `{name}` for plant `{self.name}`; known: "
                f"{', '.join(known) or '(none)'}.{did_you_mean(name, known)}"
            )
        return points[name]()

    # ---------------------------------------------------------------- helpers
    def _check_x(self, x: Tensor) -> None:
        if not isinstance(x, Tensor):
            raise ShapeError(f"x must be a torch.Tensor of shape (M, {self.nx}), got {type(x).__name__}")
        if x.ndim != 2 or x.shape[1] != self.nx:
            raise ShapeError(f"x: expected shape (M, {self.nx}) for plant `{self.name}`, got {tuple(x.shape)}")

    def _check_xuw(self, x, u, w) -> tuple[Tensor, Tensor, Tensor]:
        self._check_x(x)
        M = x.shape[0]
        u = torch.as_tensor(u).to(dtype=x.dtype, device=x.device)
        if u.shape != (M, self.nu):
            raise ShapeError(f"u: expected shape ({M}, {self.nu}) for plant `{self.name}`, got {tuple(u.shape)}")
        if w is None:
            w = x.new_zeros(M, self.nw)
        else:
            w = torch.as_tensor(w).to(dtype=x.dtype, device=x.device)
            if w.shape != (M, self.nw):
                raise ShapeError(
                    f"w: expected shape ({M}, {self.nw}) for plant `{self.name}`, got {tuple(w.shape)}"
                )
        return x, u, w

    def _unbatched(self, v, n: int, what: str) -> Tensor:
        v = torch.as_tensor(v, dtype=torch.float64).detach()
        if v.shape != (n,):
            raise ShapeError(f"{what}: expected shape ({n},) for plant `{self.name}`, got {tuple(v.shape)}")
        return v

    def _nominal(self, name: str) -> float:
        return float(getattr(self.params, name))

    def _resolve(self, p: Mapping | None, x: Tensor) -> ParamValues:
        """Every randomizable parameter as an (M,) tensor in x's dtype/device: override or nominal."""
        M = x.shape[0]
        p = dict(p or {})
        unknown = [k for k in p if k not in self.randomizable]
        if unknown:
            k = unknown[0]
            raise SpecError(
                f"`{k}` is not a randomizable parameter of plant `{self.name}`; randomizable: "
                f"{', '.join(self.randomizable) or '(none)'}.{did_you_mean(k, self.randomizable)}"
            )
        out: ParamValues = {}
        for k in self.randomizable:
            if k in p:
                v = p[k]
                v = v.to(dtype=x.dtype, device=x.device) if isinstance(v, Tensor) else x.new_tensor(float(v))
                if v.ndim == 0:
                    v = v.expand(M)
                elif v.shape != (M,):
                    raise ShapeError(f"p[{k!r}]: expected shape ({M},) (one value per rollout), got {tuple(v.shape)}")
                out[k] = v
            else:
                out[k] = x.new_tensor(self._nominal(k)).expand(M)
        return out

    def _resolve_unbatched(self, p: Mapping | None) -> ParamValues:
        return self._resolve(p, torch.zeros(1, self.nx, dtype=torch.float64))


class ContinuousPlant(Plant):
    """A plant given by continuous dynamics ẋ = f(x, u, w; p), discretized with RK4 (ZOH on u, w)."""

    def xdot(self, x: Tensor, u: Tensor, w: Tensor | None = None, p: Mapping | None = None) -> Tensor:
        """Continuous-time state derivative (M, nx) at x (M, nx), u (M, nu), w (M, nw)."""
        x, u, w = self._check_xuw(x, u, w)
        return self._xdot(x, u, w, self._resolve(p, x))

    def _xdot(self, x: Tensor, u: Tensor, w: Tensor, P: ParamValues) -> Tensor:
        raise NotImplementedError

    def _step(self, x: Tensor, u: Tensor, w: Tensor, P: ParamValues) -> Tensor:
        return rk4(lambda z: self._xdot(z, u, w, P), x, self.dt, self.params.substeps)


def rk4(f: Callable[[Tensor], Tensor], x: Tensor, T: float, n: int) -> Tensor:
    """Integrate ẋ = f(x) over T seconds with n classical Runge-Kutta 4 steps."""
    h = T / n
    for _ in range(n):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


__all__ = ["Plant", "ContinuousPlant", "PlantParams", "ContinuousParams", "rk4"]
