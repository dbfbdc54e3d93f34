"""Data-enabled predictive control (DeePC; Coulson, Lygeros, Dörfler 2019; paper §III-C).

At construction the plant is excited once with a persistently exciting input (`data.excitation`
prbs / gaussian / uniform of size `data.amplitude`, seeded by `data.seed`) from x = 0 for
`data.length` steps; y gets `data.noise_std` Gaussian noise. With L = T_ini + N, the Hankel
matrices of the recorded pairs (u_k, y_{k+1}) are

    [U_p; U_f] = H_L(u_0 … u_{T-1}),   [Y_p; Y_f] = H_L(y_1 … y_T)      (columns j = 0 … T − L)

which matches the history observation obs_t = [u_{t−T_ini} … u_{t−1}, y_{t−T_ini+1} … y_t]
(the `history` estimator): the future outputs are y_{t+1} … y_{t+N}. The QP, decision z = g:

    min_g  Σ_{k=1}^{N} ‖y_k − r‖²_Q + Σ_{k=0}^{N-1} ‖u_k‖²_R + λ_g‖g‖² + λ_y‖σ_y‖²
    s.t.   U_p g = u_ini,   σ_y = Y_p g − y_ini (eliminated),   u = U_f g,  y = Y_f g,
           lo ≤ u_k ≤ hi

H = 2(Y_fᵀQ̄Y_f + U_fᵀR̄U_f + λ_g I + λ_y Y_pᵀY_p) and G = [U_f; −U_f], E = U_p are unbatched;
q = −2(Y_fᵀQ̄ r̄ + λ_y Y_pᵀ y_ini) and b = u_ini depend on the observation. The action is the first
block of U_f g. No state and no model enter the QP. Inputs are absolute (the data starts at x = 0
with zero-mean excitation; no operating-point offset).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
import torch
from pydantic import Field

from e2eqp_cli.config.types import Matrix, PositiveInt, Strict
from e2eqp_cli.errors import SpecError
from e2eqp_cli.policies.base import (
    BoundsSpec,
    CvxpyForm,
    PDWeight,
    PolicySpecBase,
    QPData,
    QPPolicy,
    as_matrix,
    pick_learned,
    reference_vector,
    resolve_input_bounds,
)


class DeePCDataSpec(Strict):
    length: PositiveInt = Field(200, description="samples of the exciting experiment")
    excitation: Literal["prbs", "gaussian", "uniform"] = "prbs"
    amplitude: Annotated[float, Field(gt=0)] = 1.0
    noise_std: Annotated[float, Field(ge=0)] = 0.0
    seed: int = 0


class DeePCSpec(PolicySpecBase):
    """Data-enabled predictive control from Hankel matrices of generated input-output data."""

    structure: Literal["deepc"]
    T_ini: PositiveInt = 4
    horizon: PositiveInt = 10
    data: DeePCDataSpec = Field(default_factory=DeePCDataSpec)
    Q: Matrix = 1.0
    R: Matrix = 0.1
    lambda_g: Annotated[float, Field(gt=0)] = 1.0
    lambda_y: Annotated[float, Field(gt=0)] = 1e3
    reference: list[float] | None = None
    input_bounds: BoundsSpec | None = None

Tensor = torch.Tensor
PARAMS = ["Q", "R", "lambda_g", "lambda_y"]


def excite(plant, data, dtype=torch.float64) -> tuple[np.ndarray, np.ndarray]:
    """Run the exciting experiment: u (T, nu), y (T, ny) with y[k] = output(x_{k+1})."""
    rng = np.random.default_rng(data.seed)
    T, nu, a = data.length, plant.nu, data.amplitude
    if data.excitation == "prbs":
        u = a * rng.choice([-1.0, 1.0], size=(T, nu))
    elif data.excitation == "gaussian":
        u = a * rng.standard_normal((T, nu))
    else:
        u = a * rng.uniform(-1.0, 1.0, size=(T, nu))
    x = torch.zeros(1, plant.nx, dtype=dtype)
    ys = []
    with torch.no_grad():
        for k in range(T):
            x = plant.step(x, torch.as_tensor(u[k : k + 1], dtype=dtype))
            ys.append(plant.output(x)[0].double().numpy())
    y = np.array(ys)
    if not np.isfinite(y).all():
        raise SpecError(
            "policy.data: the exciting experiment diverged (non-finite outputs); lower policy.data.amplitude "
            "or policy.data.length"
        )
    if data.noise_std > 0:
        y = y + data.noise_std * rng.standard_normal(y.shape)
    return u, y


def hankel(w: np.ndarray, L: int) -> np.ndarray:
    """Block Hankel matrix (L·d, T − L + 1) of a signal w (T, d)."""
    T, d = w.shape
    cols = T - L + 1
    return np.concatenate([w[i : i + cols].T for i in range(L)], axis=0)


class DeePCPolicy(QPPolicy):
    structure = "deepc"

    def __init__(self, spec, plant, *, obs_kind: str = "history", dtype=torch.float64, history: int | None = None):
        super().__init__()
        if obs_kind != "history":
            raise SpecError(
                f"the deepc policy observes the input-output history (estimator.kind: history), not `{obs_kind}`"
            )
        if history is not None and history != spec.T_ini:
            raise SpecError(f"estimator.T_ini ({history}) must equal policy.T_ini ({spec.T_ini})")
        if spec.features is not None:
            raise SpecError("policy.features: deepc observes inputs and outputs; features are not supported")
        Ti, N, nu, ny, nx = spec.T_ini, spec.horizon, plant.nu, plant.ny, plant.nx
        L = Ti + N
        self.T_ini, self.N, self.nu, self.ny = Ti, N, nu, ny
        self.n_obs = Ti * (nu + ny)
        T = spec.data.length
        order = L + nx  # persistency of excitation needed (Willems' fundamental lemma)
        need = order * (nu + 1) - 1
        if T < need:
            raise SpecError(
                f"policy.data.length = {T} is too short: DeePC with T_ini + horizon = {L} on a plant with "
                f"{nx} states and {nu} inputs needs at least {need} samples (persistently exciting input of "
                f"order {order})"
            )
        u, y = excite(plant, spec.data, dtype)
        Hu_pe = hankel(u, order)
        r_pe = int(np.linalg.matrix_rank(Hu_pe))
        if r_pe < order * nu:
            raise SpecError(
                f"policy.data: the input is not persistently exciting of order {order} (Hankel rank {r_pe} < "
                f"{order * nu}); increase policy.data.length (at least {need}) or use excitation: prbs/gaussian"
            )
        Hu, Hy = hankel(u, L), hankel(y[:, :], L)
        D = np.concatenate([Hu, Hy])
        sv = np.linalg.svd(D, compute_uv=False)
        rank = int(np.sum(sv > sv[0] * max(D.shape) * np.finfo(float).eps * 10))
        self.data_report = {
            "length": T,
            "columns": int(D.shape[1]),
            "input_pe_order": order,
            "input_hankel_rank": r_pe,
            "data_rank": rank,
            "lti_rank": L * nu + nx,
            "sv_max": float(sv[0]),
            "sv_min": float(sv[-1]),
            "sv_at_lti_rank": float(sv[min(L * nu + nx, len(sv)) - 1]),
            "excitation": spec.data.excitation,
            "noise_std": spec.data.noise_std,
        }
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)  # noqa: E731
        self.register_buffer("Up", t(Hu[: Ti * nu]))
        self.register_buffer("Uf", t(Hu[Ti * nu :]))
        self.register_buffer("Yp", t(Hy[: Ti * ny]))
        self.register_buffer("Yf", t(Hy[Ti * ny :]))
        self.register_buffer("YpTYp", t(Hy[: Ti * ny].T @ Hy[: Ti * ny]), persistent=False)
        self.nz = D.shape[1]

        learn = pick_learned(spec.learn, PARAMS, PARAMS, "deepc")
        self.learn_names = learn
        self.Qw = PDWeight(as_matrix(spec.Q, ny, "policy.Q", dtype), "Q" in learn, "log_diag", "policy.Q")
        self.Rw = PDWeight(as_matrix(spec.R, nu, "policy.R", dtype), "R" in learn, "log_diag", "policy.R")
        self.log_lambda_g = torch.nn.Parameter(torch.tensor(math.log(spec.lambda_g), dtype=dtype), requires_grad="lambda_g" in learn)
        self.log_lambda_y = torch.nn.Parameter(torch.tensor(math.log(spec.lambda_y), dtype=dtype), requires_grad="lambda_y" in learn)
        self.register_buffer("r", reference_vector(spec.reference, ny, "one per output", dtype))
        self.register_buffer("u_op", torch.zeros(nu, dtype=dtype))

        lo = torch.full((nu,), -math.inf, dtype=dtype)
        hi = torch.full((nu,), math.inf, dtype=dtype)
        if spec.input_bounds is not None:
            lo, hi = resolve_input_bounds(spec.input_bounds, plant, "policy.input_bounds", dtype)
        self.u_lo, self.u_hi = lo, hi
        rows, h = [], []
        Uf3 = self.Uf.reshape(N, nu, -1)
        for sign, b in ((1.0, hi), (-1.0, lo)):
            ii = [i for i in range(nu) if math.isfinite(b[i])]
            if ii:
                rows.append(sign * Uf3[:, ii].reshape(N * len(ii), -1))
                h.append((sign * b[ii]).repeat(N))
        self.m = sum(r_.shape[0] for r_ in rows)
        self.register_buffer("G", torch.cat(rows) if rows else torch.zeros(0, self.nz, dtype=dtype), persistent=False)
        self.register_buffer("h", torch.cat(h) if h else torch.zeros(0, dtype=dtype), persistent=False)

    @property
    def lambda_g(self) -> Tensor:
        return torch.exp(self.log_lambda_g)

    @property
    def lambda_y(self) -> Tensor:
        return torch.exp(self.log_lambda_y)

    def build(self, obs: Tensor) -> QPData:
        N, Ti, nu, ny = self.N, self.T_ini, self.nu, self.ny
        u_ini, y_ini = obs[:, : Ti * nu], obs[:, Ti * nu :]
        Q, R, lg, ly = self.Qw(), self.Rw(), self.lambda_g, self.lambda_y
        QY = torch.matmul(Q, self.Yf.reshape(N, ny, -1)).reshape(N * ny, -1)  # Q̄ Y_f
        RU = torch.matmul(R, self.Uf.reshape(N, nu, -1)).reshape(N * nu, -1)
        H = 2.0 * (
            self.Yf.T @ QY + self.Uf.T @ RU + ly * self.YpTYp + lg * torch.eye(self.nz, dtype=Q.dtype)
        )
        q = -2.0 * (self.r.repeat(N) @ QY + ly * (y_ini @ self.Yp))
        G = self.G if self.m else None
        h = self.h if self.m else None
        return QPData(0.5 * (H + H.T), q, G, h, self.Up, u_ini)

    def readout(self, z: Tensor) -> Tensor:
        return z @ self.Uf[: self.nu].T

    def to_cvxpy(self) -> CvxpyForm:
        import cvxpy as cp

        N, Ti, nu, ny = self.N, self.T_ini, self.nu, self.ny
        npf = lambda t: t.detach().double().numpy()  # noqa: E731
        obs = cp.Parameter(self.n_obs, name="obs")
        theta = {
            "Q": cp.Parameter((ny, ny), name="Q_sqrt", value=self.Qw.sqrt_factor()),
            "R": cp.Parameter((nu, nu), name="R_sqrt", value=self.Rw.sqrt_factor()),
            "lambda_g": cp.Parameter(nonneg=True, name="lambda_g_sqrt", value=float(self.lambda_g.detach().sqrt())),
            "lambda_y": cp.Parameter(nonneg=True, name="lambda_y_sqrt", value=float(self.lambda_y.detach().sqrt())),
        }
        g = cp.Variable(self.nz, name="g")
        sigma = cp.Variable(Ti * ny, name="sigma_y")
        Up, Uf, Yp, Yf, r = npf(self.Up), npf(self.Uf), npf(self.Yp), npf(self.Yf), npf(self.r)
        u, y = Uf @ g, Yf @ g
        cost = sum(cp.sum_squares(theta["Q"] @ (y[k * ny:(k + 1) * ny] - r)) for k in range(N))
        cost += sum(cp.sum_squares(theta["R"] @ u[k * nu:(k + 1) * nu]) for k in range(N))
        cost += cp.sum_squares(theta["lambda_g"] * g) + cp.sum_squares(theta["lambda_y"] * sigma)
        cons = [Up @ g == obs[: Ti * nu], Yp @ g == obs[Ti * nu:] + sigma]
        for i in range(nu):
            if math.isfinite(self.u_hi[i]):
                cons += [u[k * nu + i] <= float(self.u_hi[i]) for k in range(N)]
            if math.isfinite(self.u_lo[i]):
                cons += [u[k * nu + i] >= float(self.u_lo[i]) for k in range(N)]
        return CvxpyForm(cp.Problem(cp.Minimize(cost), cons), obs, g, theta)

    def describe(self) -> str:
        d = self.data_report
        return "\n".join([
            f"deepc: {self.nz} variables (g), {self.m} inequalities, {self.T_ini * self.nu} equalities; "
            f"T_ini = {self.T_ini}, N = {self.N}",
            "  min Σ‖y_k − r‖²_Q + Σ‖u_k‖²_R + λ_g‖g‖² + λ_y‖σ_y‖²  s.t. U_p g = u_ini, σ_y = Y_p g − y_ini, "
            "lo ≤ U_f g ≤ hi",
            "  H, G, E depend on θ only (unbatched); q depends on θ and y_ini, b = u_ini (observation)",
            f"  u = U_f[:nu] g; θ (learned): {', '.join(self.learn_names) or '(none)'}",
            f"  data: {d['length']} samples ({d['excitation']}), {d['columns']} Hankel columns, rank {d['data_rank']} "
            f"(LTI: {d['lti_rank']}), σ_max {d['sv_max']:.3g}, σ_min {d['sv_min']:.3g}",
        ])


def _register() -> None:
    from e2eqp_cli.policies import register_structure

    register_structure("deepc", DeePCSpec, lambda spec, ctx: DeePCPolicy(
        spec, ctx.plant, obs_kind=ctx.obs_kind, dtype=ctx.dtype, history=ctx.history))


_register()
