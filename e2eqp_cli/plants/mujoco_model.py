"""A MuJoCo model (MJCF file) as a batched, non-differentiable plant.

``plant: {kind: mujoco, model: models/cartpole.xml, frame_skip: 2}`` (the path is relative to
the spec file). State x = [qpos; qvel] named by the model's joints (a hinge or slide joint
`j` gives `j` and `j_dot`; a ball or free joint `j_q0…`, `j_v0…`), input u = the actuators'
controls (named by the actuators; bounds from their ctrlrange), no disturbance input. One step
is `frame_skip` calls of mj_step from (qpos, qvel) with zero warm start, so a step is a pure
function of (x, u, p) as the plant contract asks; MuJoCo gives no derivatives through torch, so
training uses a gradient estimator (train.gradient: es or spsa), and `linearize` differentiates
the step by central finite differences (the MPC's prediction model).

Physical parameters named after the model's elements are randomizable through the spec's
``randomize:`` section, and may be set in ``params`` (nominal values):

    <body>_mass          body mass (kg, > 0); the body's inertia is scaled with it (same shape)
    <joint>_damping      joint damping (>= 0)
    <joint>_frictionloss joint dry friction (>= 0)
    <geom>_friction      geom sliding friction (>= 0)

Each batch member gets its own values: the model's fields are set before that member's step
(one MjModel, one MjData; the members are stepped in turn). The `mujoco` package is imported
on first use; without it the error names the extra to install.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
from pydantic import ConfigDict, Field, model_validator

from e2eqp_cli.errors import ShapeError, SpecError, did_you_mean
from e2eqp_cli.plants.base import ParamValues, Plant, PlantParams, Tensor

EXTRA_HINT = "pip install 'e2eqp-cli[mujoco]' (or pip install mujoco)"
SUFFIXES = {"mass": "body", "damping": "joint", "frictionloss": "joint", "friction": "geom"}
_NAME = re.compile(r"^(?P<el>.+)_(?P<kind>mass|damping|frictionloss|friction)$")


def import_mujoco():
    try:
        import mujoco
    except ImportError:
        raise SpecError(f"plant kind `mujoco` needs the mujoco package, which is not installed; {EXTRA_HINT}") from None
    return mujoco


def _parse(name: str):
    m = _NAME.match(name)
    return (m.group("el"), m.group("kind")) if m else None


class MujocoParams(PlantParams):
    """The model file and the step; any other key is a physical parameter `<element>_<kind>`."""

    model_config = ConfigDict(extra="allow", frozen=True, allow_inf_nan=False, validate_default=True)
    model: str = Field(description="path of the MJCF model file (relative to the spec file)")
    frame_skip: int = Field(1, ge=1, le=10000, description="mj_step calls per control period (dt = frame_skip × timestep)")

    @model_validator(mode="after")
    def _physical(self) -> MujocoParams:
        for k, v in (self.model_extra or {}).items():
            parsed = _parse(k)
            if parsed is None:
                raise ValueError(
                    f"unknown parameter `{k}`; allowed: model, frame_skip, or a physical parameter "
                    f"<body>_mass, <joint>_damping, <joint>_frictionloss, <geom>_friction"
                )
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise ValueError(f"`{k}` must be a finite number, got {v!r}")
            kind = parsed[1]
            if kind == "mass" and not v > 0:
                raise ValueError(f"`{k}`: a mass must be > 0, got {v:g}")
            if kind != "mass" and v < 0:
                raise ValueError(f"`{k}`: {kind} must be >= 0, got {v:g}")
        return self


class MujocoPlant(Plant):
    """An MJCF model stepped by MuJoCo; x = [qpos; qvel], u = actuator controls; y = x."""

    name = "mujoco"
    Params = MujocoParams
    differentiable: ClassVar[bool] = False
    names_from_model: ClassVar[bool] = True
    spec_fields: ClassVar[tuple[str, ...]] = ("model", "frame_skip")
    randomizable: ClassVar[tuple[str, ...]] = ()
    randomizable_hint: ClassVar[str] = "<body>_mass, <joint>_damping, <joint>_frictionloss, <geom>_friction (names from the model)"

    @classmethod
    def accepts_randomizable(cls, name: str) -> bool:
        """A name of the form <element>_<mass|damping|frictionloss|friction> (checked against the
        model when the plant is built)."""
        return _parse(name) is not None

    @classmethod
    def resolve_params(cls, params: dict, base_dir) -> dict:
        """The model path relative to the spec file's directory, made absolute (a run's resolved
        spec then finds the file from the run directory)."""
        params = dict(params)
        path = Path(params.get("model", ""))
        if params.get("model") and not path.is_absolute():
            params["model"] = str((Path(base_dir) / path).resolve())
        return params

    def __init__(self, params=None):
        mj = import_mujoco()
        super().__init__(params)
        self._mj = mj
        path = Path(self.params.model)
        if not path.is_file():
            raise SpecError(f"plant.model: no such MJCF file `{path}` (a relative path is relative to the spec file)")
        try:
            self.model = mj.MjModel.from_xml_path(str(path))
        except Exception as exc:  # noqa: BLE001 - MuJoCo's own parse error, one paragraph
            raise SpecError(f"plant.model: MuJoCo could not load `{path}`: {exc}") from None
        self.data = mj.MjData(self.model)
        m = self.model
        if m.na:
            raise SpecError(f"plant.model: `{path}` has actuator activations (na = {m.na}); the state here is [qpos; qvel]")
        self.state_names = tuple(self._joint_names("pos", m.nq) + self._joint_names("vel", m.nv))
        self.output_names = self.state_names
        self.input_names = tuple(mj.mj_id2name(m, mj.mjtObj.mjOBJ_ACTUATOR, i) or f"u{i}" for i in range(m.nu))
        self.disturbance_names = ()
        self._fields = self._physical_fields()
        self.randomizable = tuple(self._fields)
        for k, v in (self.params.model_extra or {}).items():
            if k not in self._fields:
                raise SpecError(
                    f"plant.params.{k}: `{path.name}` has no such parameter; randomizable: "
                    f"{', '.join(self._fields)}.{did_you_mean(k, list(self._fields))}"
                )
            self._set(k, float(v))
        self._nominal_values = {k: self._get(k) for k in self._fields}
        self._nominal_inertia = m.body_inertia.copy()
        self._nominal_mass = m.body_mass.copy()

    # ------------------------------------------------------------------ names and parameters
    def _joint_names(self, which: str, n: int) -> list[str]:
        mj, m = self._mj, self.model
        names = [""] * n
        for j in range(m.njnt):
            jn = mj.mj_id2name(m, mj.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
            adr = m.jnt_qposadr[j] if which == "pos" else m.jnt_dofadr[j]
            width = {0: (7, 6), 1: (4, 3), 2: (1, 1), 3: (1, 1)}[int(m.jnt_type[j])][0 if which == "pos" else 1]
            for i in range(width):
                if width == 1:
                    names[adr] = jn if which == "pos" else f"{jn}_dot"
                else:
                    names[adr + i] = f"{jn}_{'q' if which == 'pos' else 'v'}{i}"
        return names

    def _physical_fields(self) -> dict[str, tuple[str, int]]:
        mj, m = self._mj, self.model
        out: dict[str, tuple[str, int]] = {}
        for b in range(1, m.nbody):
            nm = mj.mj_id2name(m, mj.mjtObj.mjOBJ_BODY, b)
            if nm and m.body_mass[b] > 0:
                out[f"{nm}_mass"] = ("mass", b)
        for j in range(m.njnt):
            nm = mj.mj_id2name(m, mj.mjtObj.mjOBJ_JOINT, j)
            if nm:
                out[f"{nm}_damping"] = ("damping", int(m.jnt_dofadr[j]))
                out[f"{nm}_frictionloss"] = ("frictionloss", int(m.jnt_dofadr[j]))
        for g in range(m.ngeom):
            nm = mj.mj_id2name(m, mj.mjtObj.mjOBJ_GEOM, g)
            if nm:
                out[f"{nm}_friction"] = ("friction", g)
        return out

    def _get(self, name: str) -> float:
        kind, i = self._fields[name]
        m = self.model
        return float({"mass": m.body_mass, "damping": m.dof_damping, "frictionloss": m.dof_frictionloss}[kind][i]) \
            if kind != "friction" else float(m.geom_friction[i, 0])

    def _set(self, name: str, v: float) -> None:
        kind, i = self._fields[name]
        m = self.model
        if kind == "mass":
            nominal = getattr(self, "_nominal_mass", m.body_mass)[i]
            base = getattr(self, "_nominal_inertia", m.body_inertia)[i]
            m.body_inertia[i] = base * (v / nominal)
            m.body_mass[i] = v
        elif kind == "damping":
            m.dof_damping[i] = v
        elif kind == "frictionloss":
            m.dof_frictionloss[i] = v
        else:
            m.geom_friction[i, 0] = v

    def _nominal(self, name: str) -> float:
        return self._nominal_values[name]

    @property
    def dt(self) -> float:
        return float(self.params.frame_skip * self.model.opt.timestep)

    def input_bounds(self):
        m = self.model
        if m.nu == 0 or not bool(np.all(m.actuator_ctrllimited)):
            return None
        r = np.asarray(m.actuator_ctrlrange, dtype=np.float64)
        return torch.as_tensor(r[:, 0].copy()), torch.as_tensor(r[:, 1].copy())

    def operating_points(self):
        """The model's keyframes by name (qpos, qvel, ctrl), and `qpos0` (the reference pose at rest)."""
        mj, m = self._mj, self.model
        out = {"qpos0": (lambda: (torch.as_tensor(np.concatenate([m.qpos0, np.zeros(m.nv)])),
                                  torch.zeros(m.nu, dtype=torch.float64)))}
        for k in range(m.nkey):
            nm = mj.mj_id2name(m, mj.mjtObj.mjOBJ_KEY, k) or f"key{k}"
            x = np.concatenate([m.key_qpos[k], m.key_qvel[k]]).astype(np.float64)
            u = np.asarray(m.key_ctrl[k], dtype=np.float64).copy()
            out[nm] = (lambda x=x, u=u: (torch.as_tensor(x.copy()), torch.as_tensor(u.copy())))
        return out

    # ------------------------------------------------------------------ dynamics
    def _step(self, x: Tensor, u: Tensor, w: Tensor, P: ParamValues) -> Tensor:
        mj, m, d = self._mj, self.model, self.data
        nq = m.nq
        xs = x.detach().cpu().numpy().astype(np.float64)
        us = u.detach().cpu().numpy().astype(np.float64)
        vary = {k: v.detach().cpu().numpy() for k, v in P.items() if not bool((v == self._nominal_values[k]).all())}
        out = np.empty_like(xs)
        try:
            for i in range(xs.shape[0]):
                for k, v in vary.items():
                    self._set(k, float(v[i]))
                d.time = 0.0
                d.qpos[:] = xs[i, :nq]
                d.qvel[:] = xs[i, nq:]
                d.qacc_warmstart[:] = 0.0
                d.ctrl[:] = us[i]
                for _ in range(self.params.frame_skip):
                    mj.mj_step(m, d)
                out[i, :nq] = d.qpos
                out[i, nq:] = d.qvel
        finally:
            for k in vary:
                self._set(k, self._nominal_values[k])
        return torch.as_tensor(out).to(dtype=x.dtype, device=x.device)

    def linearize(self, x0, u0, p=None, eps: float = 1e-6):
        """Central finite differences of `step` at (x0, u0): A (nx, nx), B (nx, nu), Bw (nx, 0)."""
        x0 = self._unbatched(x0, self.nx, "x0")
        u0 = self._unbatched(u0, self.nu, "u0")
        p1 = {}
        for k, v in (p or {}).items():
            v = torch.as_tensor(v, dtype=torch.float64)
            if v.numel() != 1:
                raise ShapeError(f"p[{k!r}] for linearize must be a scalar, got shape {tuple(v.shape)}")
            p1[k] = float(v)
        n, nu = self.nx, self.nu
        X = x0.repeat(2 * (n + nu), 1)
        U = u0.repeat(2 * (n + nu), 1)
        h = eps * torch.clamp(torch.cat([x0, u0]).abs(), min=1.0)
        for j in range(n + nu):
            for s, row in ((1.0, 2 * j), (-1.0, 2 * j + 1)):
                if j < n:
                    X[row, j] += s * h[j]
                else:
                    U[row, j - n] += s * h[j]
        Y = self.step(X, U, None, p1)
        D = (Y[0::2] - Y[1::2]) / (2 * h[:, None])  # (n + nu, nx)
        return D[:n].T.contiguous(), D[n:].T.contiguous(), torch.zeros(n, 0, dtype=torch.float64)


__all__ = ["MujocoPlant", "MujocoParams", "import_mujoco"]
