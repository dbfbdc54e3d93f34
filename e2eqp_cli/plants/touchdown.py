"""Touchdown of a plant with ground contact (the lander): the event, its metrics, and a loss.

The plant owns the event math (`Lander.contact_height`, `touchdown_fraction`, the frozen rest
state; see `plants/lander.py`). This module reads a trajectory back:

    k_i   = first sample index with z_c(x_k) ≤ 1e-9 m (the touchdown sample: the state AT touchdown),
            T if vehicle i never touched down;
    t_i   = (k_i − 1 + τ_i) dt, τ_i ∈ (0, 1] the event fraction of the step that ended at k_i
            (recomputed from x_{k−1}, u_{k−1}, w_{k−1} and the rollout's plant parameters p);
    x_i^td = x_{k_i} (x_T if it never touched down).

Per-vehicle metrics (`landing_metrics`, eval.metrics: landing): landing_error = |y^td − y_target|
(m; a vehicle still flying at T counts with its distance at T, and `landed` = 0 says so),
touchdown_speed = ‖(ẏ, ż)^td‖ (m/s), its vertical (descent rate, positive down) and horizontal
parts, touchdown_tilt = |φ^td| (rad), touchdown_tilt_rate = |φ̇^td| (rad/s), touchdown_time (s;
NaN if not landed), landed (1/0), peak_tilt over the flight; and `miss_at_T` = |y_T − y_target|,
the fixed-time miss this project reported as "landing_error" before the plant had a ground (it
measures a vehicle at T whatever its altitude; with the ground it differs from landing_error only
for vehicles still flying at T).

The loss (`objective.loss.kind: touchdown`) is the MASKED form of the event: the touchdown index
k_i is piecewise constant in θ (its derivative is zero almost everywhere), so the loss is

    J_i = Σ_{t < k_i} (e_tᵀ Q e_t + Δu_tᵀ R Δu_t)
          + w_pos (y^td − y_target)² + w_vz (ż^td)² + w_vy (ẏ^td)² + w_φ (φ^td)² + w_φ̇ (φ̇^td)²
          + [k_i = T] · w_alt z_c(x_T)²,

with x^td differentiable through the plant's in-step interpolation (its τ carries the implicit
derivative dτ/dθ = −(∂z_c/∂θ)/ż_c). The gradient is exact wherever k_i does not change; the
event's jump between steps is a measure-zero set.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
import torch
from pydantic import Field

from e2eqp_cli.config.types import Matrix, Strict
from e2eqp_cli.errors import SpecError

Tensor = torch.Tensor


def _require_ground(plant, what: str) -> None:
    if not hasattr(plant, "contact_height") or not getattr(plant.params, "ground_contact", False):
        raise SpecError(
            f"{what}: needs a plant with ground contact (kind lander with plant.params.ground_contact: true); "
            f"plant `{plant.name}` has none"
        )


@dataclass
class Touchdown:
    """index (B,) long, landed (B,) bool, state (B, nx) at touchdown (x_T if not landed; carries
    the rollout's graph), time (B,) s (NaN if not landed) or None when not asked for."""

    index: Tensor
    landed: Tensor
    state: Tensor
    time: Tensor | None


def touchdown_events(plant, traj, *, with_time: bool = True) -> Touchdown:
    """The touchdown of every rollout of `traj` (x (T+1, B, nx)) on `plant` (see the module doc)."""
    _require_ground(plant, "touchdown")
    x = traj.x
    T1, B = x.shape[0], x.shape[1]
    on = plant.on_ground(x.detach())  # (T+1, B)
    landed = on.any(0)
    first = torch.argmax(on.to(torch.int8), dim=0)
    index = torch.where(landed, first, torch.full_like(first, T1 - 1))
    ar = torch.arange(B, device=x.device)
    state = x[index, ar]
    time = None
    if with_time:
        time = torch.full((B,), float("nan"), dtype=x.dtype, device=x.device)
        time = torch.where(landed & (index == 0), torch.zeros_like(time), time)
        sel = (landed & (index > 0)).nonzero().squeeze(1)
        if sel.numel():
            k = index[sel] - 1
            p = {n: v[sel] for n, v in (getattr(traj, "p", None) or {}).items()}
            with torch.no_grad():
                x0 = x.detach()[k, sel]
                x1 = plant.free_step(x0, traj.u.detach()[k, sel], traj.w.detach()[k, sel], p)
                tau = plant.touchdown_fraction(x0, x1)
            time = time.index_put((sel,), (k.to(x.dtype) + tau) * plant.dt)
    return Touchdown(index=index, landed=landed, state=state, time=time)


def _target(spec) -> float:
    loss = spec.objective.loss
    if getattr(loss, "kind", None) == "touchdown":
        return float(loss.target)
    ref = getattr(loss, "reference", None)
    return float(ref[0]) if ref else 0.0


def landing_metrics(exp, traj, spec) -> tuple[dict[str, np.ndarray], dict]:
    """Per-vehicle touchdown metrics and the fleet's fractions within each landing radius."""
    plant = exp.plant
    _require_ground(plant, "eval.metrics: landing")
    td = touchdown_events(plant, traj)
    xs = td.state.detach().cpu().numpy()
    xT = traj.x[-1].detach().cpu().numpy()
    y0 = _target(spec)
    names = list(plant.state_names)
    iy, iz, iphi, ivy, ivz, iphid = (names.index(n) for n in ("y", "z", "phi", "y_dot", "z_dot", "phi_dot"))
    landed = td.landed.cpu().numpy()
    err = np.abs(xs[:, iy] - y0)
    phi_all = traj.x.detach()[..., iphi].abs()
    per = {
        "landing_error": err,
        "touchdown_speed": np.hypot(xs[:, ivy], xs[:, ivz]),
        "touchdown_vertical_speed": -xs[:, ivz],
        "touchdown_horizontal_speed": np.abs(xs[:, ivy]),
        "touchdown_tilt": np.abs(xs[:, iphi]),
        "touchdown_tilt_rate": np.abs(xs[:, iphid]),
        "touchdown_time": td.time.cpu().numpy(),
        "landed": landed.astype(np.float64),
        "peak_tilt": phi_all.max(0).values.cpu().numpy(),
        "miss_at_T": np.abs(xT[:, iy] - y0),
        "contact_height_at_T": plant.contact_height(traj.x[-1].detach()).cpu().numpy(),
    }
    out = {f"fraction_within_{r:g}m": float(np.mean(err <= r)) for r in spec.eval.radii}
    out["landed_fraction"] = float(landed.mean())
    out["not_landed"] = [int(i) for i in np.nonzero(~landed)[0]]
    out["worst_vehicle"] = int(np.argmax(err))
    return per, out



class TouchdownLossSpec(Strict):
    """Landing at touchdown (plants with ground contact): running cost while airborne + weighted
    squares of the touchdown state + not_landed · z_c(x_T)² if still flying at T."""

    kind: Literal["touchdown"]
    target: float = Field(0.0, description="horizontal position y of the landing target in m")
    position: Annotated[float, Field(ge=0)] = Field(1.0, description="weight on (y_td − target)², 1/m²")
    vertical_speed: Annotated[float, Field(ge=0)] = Field(1.0, description="weight on ż_td², s²/m²")
    horizontal_speed: Annotated[float, Field(ge=0)] = Field(1.0, description="weight on ẏ_td², s²/m²")
    tilt: Annotated[float, Field(ge=0)] = Field(1.0, description="weight on φ_td², 1/rad²")
    tilt_rate: Annotated[float, Field(ge=0)] = Field(1.0, description="weight on φ̇_td², s²/rad²")
    not_landed: Annotated[float, Field(ge=0)] = Field(1.0, description="weight on the footpad altitude² at T of a vehicle that has not touched down, 1/m²")
    Q: Matrix = Field(0.0, description="running state weight (airborne steps), state error to [target, 0, ...]")
    R: Matrix = Field(0.0, description="running input weight (airborne steps)")
    input_reference: list[float] | Literal["operating_point"] | None = None
    operating_point: str = Field("hover", description="operating point of `input_reference: operating_point`")
    scale: Annotated[float, Field(gt=0)] = 1.0

class TouchdownLoss:
    """J_i of `objective.loss.kind: touchdown` (the module docstring's masked form), (B,)."""

    def __init__(self, cfg, plant, dtype=torch.float64):
        from e2eqp_cli.objective import as_matrix as _mat

        _require_ground(plant, "objective.loss.kind: touchdown")
        self.cfg, self.plant = cfg, plant
        self.Q = _mat(cfg.Q, plant.nx, dtype)
        self.R = _mat(cfg.R, plant.nu, dtype)
        if cfg.input_reference == "operating_point":
            self.uref = torch.as_tensor(plant.operating_point(cfg.operating_point)[1], dtype=dtype)
        elif cfg.input_reference is None:
            self.uref = torch.zeros(plant.nu, dtype=dtype)
        else:
            if len(cfg.input_reference) != plant.nu:
                raise SpecError(f"objective.loss.input_reference: expected {plant.nu} values (inputs of `{plant.name}`), got {len(cfg.input_reference)}")
            self.uref = torch.as_tensor(cfg.input_reference, dtype=dtype)
        names = list(plant.state_names)
        self.iy, self.iphi, self.ivy, self.ivz, self.iphid = (names.index(n) for n in ("y", "phi", "y_dot", "z_dot", "phi_dot"))
        self.ref = torch.zeros(plant.nx, dtype=dtype)
        self.ref[self.iy] = cfg.target

    def __call__(self, traj) -> Tensor:
        c = self.cfg
        x, u = traj.x, traj.u
        T = u.shape[0]
        td = touchdown_events(self.plant, traj, with_time=False)
        flying = (torch.arange(T, device=x.device)[:, None] < td.index[None, :]).to(x.dtype)  # (T, B)
        e = x[:T] - self.ref.to(x)
        du = u - self.uref.to(u)
        run = torch.einsum("tbi,ij,tbj->tb", e, self.Q.to(x), e) + torch.einsum("tbi,ij,tbj->tb", du, self.R.to(x), du)
        J = (flying * run).sum(0)
        s = td.state
        J = J + (c.position * (s[:, self.iy] - c.target) ** 2 + c.vertical_speed * s[:, self.ivz] ** 2
                 + c.horizontal_speed * s[:, self.ivy] ** 2 + c.tilt * s[:, self.iphi] ** 2
                 + c.tilt_rate * s[:, self.iphid] ** 2)
        zc = self.plant.contact_height(x[-1])
        J = J + torch.where(td.landed, torch.zeros_like(zc), c.not_landed * zc**2)
        return c.scale * J


def _register() -> None:
    from e2eqp_cli.objective import register_loss

    register_loss("touchdown", TouchdownLossSpec, TouchdownLoss)


_register()
