"""Trajectory-optimization QP (linear MPC), condensed: the states are eliminated.

Prediction model in deviation coordinates x = x_plant[states] − x_op, u = u_plant − u_op:

    x_{k+1} = A x_k + B u_k + E c,         E = [0; dt·I] (nc = n//2, acts on the last nc states)

c is the disturbance estimate ĉ (offset-free MPC, `disturbance_input: true`): with the paper's
quadrotor x = [p; v], so ĉ is an unknown acceleration. The stacked prediction of x_1..x_N is
X = Φ x_0 + Γ U + Ψ c. The QP, with decision z = [U (N·nu); s (nb)], is

    min  Σ_{k=1}^{N-1} ‖x_k − x_s‖²_Q + ‖x_N − x_s‖²_P + Σ_{k=0}^{N-1} ‖u_k − u_s‖²_R + ρ (1ᵀs + sᵀs)
    s.t. lo_u ≤ u_k + u_op ≤ hi_u                                   (input bounds, hard)
         lo_x − s ≤ x_k[b] + x_op[b] ≤ hi_x + s,   s ≥ 0,  k = 1..N  (state bounds, soft)

i.e. H = 2 blkdiag(ΓᵀQ̄Γ + R̄, ρI) (unbatched), q = [2ΓᵀQ̄(Φx_0 + Ψc − x̄_s) − 2R̄ū_s; ρ1] (batched,
affine in the observation). Without a disturbance input (x_s, u_s) = (r, 0). With one, (x_s, u_s)
is the steady-state target of offset-free MPC (Pannocchia): the model's equilibrium under ĉ whose
first n − nc coordinates (the `position` half, the one E does not drive) equal r's,

    x_s = A x_s + B u_s + E ĉ,   x_s[:n−nc] = r[:n−nc]   (minimum-norm (x_s − r, u_s) if not unique),

so that at a closed-loop steady state the regulated coordinates sit on r exactly; penalizing
‖u‖²_R instead would trade a steady offset against the input that holds off the disturbance. One slack per bounded state coordinate, shared over the horizon, so the QP is
always feasible and the slack count does not grow with N. The action is u = z[:nu] + u_op.

Observation: `state` → the plant state (M, plant.nx) (the model's states are selected and x_op
subtracted); `estimate` → [x̂ (n, model coordinates); ĉ (nc)] from the disturbance observer.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
import torch
from pydantic import Field, model_validator

from e2eqp_cli.config.types import Matrix, PositiveInt, Strict
from e2eqp_cli.errors import SpecError, did_you_mean
from e2eqp_cli.policies.base import (
    BoundsSpec,
    CvxpyForm,
    PDWeight,
    PolicySpecBase,
    PredictionModel,
    QPData,
    QPPolicy,
    as_matrix,
    as_rect,
    disturbance_input_matrix,
    pick_learned,
    reference_vector,
    resolve_input_bounds,
    state_indices,
)


class ModelSpec(Strict):
    """Prediction model of a model-based QP: given matrices, or the plant's linearization at a
    named operating point (optionally a named reduced model of the plant, e.g. the lander's rigid
    body), restricted to a subset of state coordinates."""

    source: Literal["plant", "matrices"] = "plant"
    operating_point: str | None = Field(None, description="named operating point of the plant")
    reduced: str | None = Field(None, description="a reduced model the plant provides (e.g. `rigid`, `hover`)")
    states: list[str] | None = Field(None, description="plant state names kept in the model (default: all)")
    A: Matrix | None = None
    B: Matrix | None = None
    learn: list[Literal["A", "B"]] = Field(default_factory=list, description="model matrices that are learned")

    @model_validator(mode="after")
    def _check(self) -> ModelSpec:
        if self.source == "matrices" and (self.A is None or self.B is None):
            raise ValueError("source: matrices needs A and B")
        return self


class CostSpec(Strict):
    """Initial QP cost weights. Q, R, P: scalar, diagonal list or full matrix; P may be `dare`."""

    Q: Matrix = 1.0
    R: Matrix = 1.0
    P: Matrix | Literal["dare", "Q"] = "dare"
    parametrization: Literal["log_diag", "cholesky"] = Field(
        "log_diag", description="positive-definite parametrization of learned weights"
    )


class SoftStateBoundsSpec(Strict):
    states: list[str]
    lo: list[float]
    hi: list[float]
    slack_weight: Annotated[float, Field(gt=0)] = 1e3
    kind: Literal["soft", "hard"] = Field(
        "soft", description="soft: lo − s ≤ x_k ≤ hi + s with a penalized slack s ≥ 0 (always feasible); "
        "hard: lo ≤ x_k ≤ hi on every predicted step (a member whose QP is infeasible is flagged)")


class MPCSpec(PolicySpecBase):
    """Condensed trajectory-optimization QP over the horizon N on a linear model."""

    structure: Literal["mpc"]
    horizon: PositiveInt = Field(10, description="MPC horizon N (steps)")
    model: ModelSpec = Field(default_factory=ModelSpec)
    cost: CostSpec = Field(default_factory=CostSpec)
    input_bounds: BoundsSpec | None = None
    state_bounds: SoftStateBoundsSpec | None = None
    reference: list[float] | None = Field(None, description="set-point in model coordinates (default 0)")
    disturbance_input: bool = Field(False, description="offset-free: the estimator's disturbance enters the prediction")

    def memory_bytes(self, plant, rollouts: int, itemsize: int = 8) -> int:
        """The condensed QP's matrices (N·nu)², (N·n)×(N·nu), (N·n)×n and a batch of QP
        variables and multipliers (before anything is allocated)."""
        n = len(self.model.states) if self.model.states else plant.nx
        N, nu = self.horizon, plant.nu
        nz = N * nu
        return itemsize * (3 * nz * nz + 2 * N * n * nz + N * n * n + 8 * rollouts * nz)

Tensor = torch.Tensor


def resolve_model(mspec, plant, dtype=torch.float64):
    """(A, B, state_idx, x_op (n,), u_op (nu,), state names) of an MPC's prediction model."""
    nu = plant.nu
    x_full = torch.zeros(plant.nx, dtype=torch.float64)
    u_op = torch.zeros(nu, dtype=torch.float64)
    if mspec.operating_point is not None:
        try:
            op = plant.operating_point(mspec.operating_point)
        except SpecError as exc:
            raise SpecError(f"policy.model.operating_point: {exc}") from None
        x_full, u_op = (t.to(torch.float64) for t in op)
    if mspec.source == "plant":
        src = plant
        if mspec.reduced is not None:
            fn = getattr(plant, "reduced_model", None)
            if fn is None:
                raise SpecError(
                    f"policy.model.reduced: plant `{getattr(plant, 'name', '?')}` provides no reduced models"
                )
            src = fn(mspec.reduced)
        names = list(src.state_names)
        x0 = x_full[state_indices(names, plant.state_names, "policy.model.reduced")] if src is not plant else x_full
        A, B, _ = src.linearize(x0, u_op)
        A, B = torch.as_tensor(A, dtype=torch.float64), torch.as_tensor(B, dtype=torch.float64)
        if mspec.states is not None:
            keep = state_indices(mspec.states, names, "policy.model.states")
            A, B, names = A[keep][:, keep], B[keep], [names[i] for i in keep]
    else:
        n = len(mspec.A) if isinstance(mspec.A, list) and isinstance(mspec.A[0], list) else None
        if n is None:
            raise SpecError("policy.model.A: expected a list of rows (n × n)")
        A = as_rect(mspec.A, n, n, "policy.model.A")
        B = as_rect(mspec.B, n, nu, "policy.model.B") if isinstance(mspec.B[0], list) else None
        if B is None:
            raise SpecError(f"policy.model.B: expected a list of rows ({n} × {nu})")
        if mspec.states is not None:
            names = list(mspec.states)
            if len(names) != n:
                raise SpecError(f"policy.model.states: {len(names)} names given for a model with {n} states")
        elif n == plant.nx:
            names = list(plant.state_names)
        else:
            raise SpecError(
                f"policy.model: the model has {n} states but the plant has {plant.nx}; "
                "name the plant states it uses in policy.model.states"
            )
    idx = state_indices(names, plant.state_names, "policy.model.states")
    return A.to(dtype), B.to(dtype), idx, x_full[idx].to(dtype), u_op.to(dtype), names


def condense(A: Tensor, B: Tensor, E: Tensor, N: int) -> tuple[Tensor, Tensor, Tensor]:
    """Φ (N, n, n), Γ (N, n, N·nu), Ψ (N, n, nc) with x_k = Φ_{k-1} x_0 + Γ_{k-1} U + Ψ_{k-1} c."""
    n, nu = B.shape
    Phi, Psi, cols = [], [], []
    Ak, S = torch.eye(n, dtype=A.dtype), torch.zeros_like(E)
    AkB = []  # A^k B
    for _ in range(N):
        S = S + Ak @ E
        AkB.append(Ak @ B)
        Ak = A @ Ak
        Phi.append(Ak)
        Psi.append(S)
    zero = torch.zeros(n, nu, dtype=A.dtype)
    for k in range(N):  # row block k is x_{k+1}: column j holds A^{k-j} B for j ≤ k
        cols.append(torch.cat([AkB[k - j] if j <= k else zero for j in range(N)], dim=1))
    return torch.stack(Phi), torch.stack(cols), torch.stack(Psi)


def steady_state_target(A: Tensor, B: Tensor, E: Tensor, r: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Offset-free target (x_s, u_s) = (x_r + K_x c, u_r + K_u c), affine in the disturbance c.

    Solves (A − I) x_s + B u_s = −E c with x_s[:n−nc] = r[:n−nc] for the minimum-norm
    (x_s − r, u_s). A (n, n), B (n, nu), E (n, nc), r (n,) -> x_r (n,), K_x (n, nc), u_r (nu,),
    K_u (nu, nc). Differentiable in A and B (a learned model)."""
    n, nu = B.shape
    nc = E.shape[1]
    nt = n - nc
    eye = torch.eye(n, dtype=A.dtype)
    M = torch.cat([torch.cat([A - eye, B], 1), torch.cat([eye[:nt], torch.zeros(nt, nu, dtype=A.dtype)], 1)], 0)
    Mp = torch.linalg.pinv(M)  # (n + nu, n + nt)
    rhs_r = torch.cat([-(A - eye) @ r, torch.zeros(nt, dtype=A.dtype)])
    rhs_c = torch.cat([-E, torch.zeros(nt, nc, dtype=A.dtype)], 0)
    d_r, K = Mp @ rhs_r, Mp @ rhs_c
    return r + d_r[:n], K[:n], d_r[n:], K[n:]


def dare(A: Tensor, B: Tensor, Q: Tensor, R: Tensor) -> Tensor:
    from scipy.linalg import solve_discrete_are

    try:
        P = solve_discrete_are(A.double().numpy(), B.double().numpy(), Q.double().numpy(), R.double().numpy())
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise SpecError(f"policy.cost.P: dare has no stabilizing solution for this model and Q, R ({exc})") from None
    return torch.tensor(0.5 * (P + P.T), dtype=A.dtype)


class MPCPolicy(QPPolicy):
    """Condensed linear MPC (see the module docstring for the QP)."""

    structure = "mpc"

    def __init__(self, spec, plant, *, obs_kind: str = "state", dtype=torch.float64):
        super().__init__()
        if obs_kind == "history":
            raise SpecError("the mpc policy needs the state or a state estimate, not `history` (use deepc)")
        if spec.disturbance_input and obs_kind != "estimate":
            raise SpecError(
                "policy.disturbance_input: true needs a disturbance estimate ĉ: use estimator.kind: luenberger"
            )
        if spec.features is not None:
            raise SpecError("policy.features: the mpc policy takes its model's states, not features (use model.states)")
        A, B, idx, x_op, u_op, names = resolve_model(spec.model, plant, dtype)
        n, nu, N = A.shape[0], B.shape[1], spec.horizon
        nc = n // 2
        self.n, self.nu, self.N, self.nc, self.obs_kind = n, nu, N, nc, obs_kind
        self.state_idx, self.state_names = idx, names
        self.disturbance_input = bool(spec.disturbance_input)
        self.n_obs = plant.nx if obs_kind == "state" else n + nc
        self.register_buffer("x_op", x_op)
        self.register_buffer("u_op", u_op)
        E = disturbance_input_matrix(n, plant.dt, dtype)
        self.register_buffer("E", E)

        model_learn = list(spec.model.learn)
        tied = spec.cost.P == "Q"
        allowed = ["Q", "R", "A", "B"] + ([] if tied else ["P"])
        learn = pick_learned(spec.learn, allowed, ["Q", "R"] + ([] if tied else ["P"]), "mpc")
        learn = learn + [k for k in model_learn if k not in learn]
        self.learn_names = learn
        self.A_param = torch.nn.Parameter(A.clone(), requires_grad="A" in learn)
        self.B_param = torch.nn.Parameter(B.clone(), requires_grad="B" in learn)
        self.model_learned = "A" in learn or "B" in learn

        par = spec.cost.parametrization
        Q0 = as_matrix(spec.cost.Q, n, "policy.cost.Q", dtype)
        R0 = as_matrix(spec.cost.R, nu, "policy.cost.R", dtype)
        self.Qw = PDWeight(Q0, "Q" in learn, par, "policy.cost.Q")
        self.Rw = PDWeight(R0, "R" in learn, par, "policy.cost.R")
        if tied:
            self.Pw = None
        else:
            P0 = dare(A, B, Q0, R0) if spec.cost.P == "dare" else as_matrix(spec.cost.P, n, "policy.cost.P", dtype)
            # a DARE solution is not diagonal: learn it through its Cholesky factor
            ppar = "cholesky" if spec.cost.P == "dare" else par
            self.Pw = PDWeight(P0, "P" in learn, ppar, "policy.cost.P")
        self.P_source = spec.cost.P if isinstance(spec.cost.P, str) else "given"

        self.register_buffer("r", reference_vector(spec.reference, n, f"model states {', '.join(names)}", dtype))
        if self.disturbance_input and not self.model_learned:
            for k, t in zip(("x_r", "K_x", "u_r", "K_u"), steady_state_target(A, B, E, self.r)):
                self.register_buffer(k, t, persistent=False)

        # input bounds (deviation coordinates); infinite sides are dropped
        lo, hi = (torch.full((nu,), -math.inf, dtype=dtype), torch.full((nu,), math.inf, dtype=dtype))
        if spec.input_bounds is not None:
            lo, hi = resolve_input_bounds(spec.input_bounds, plant, "policy.input_bounds", dtype)
        self.u_lo, self.u_hi = lo, hi
        self.iu_hi = [i for i in range(nu) if math.isfinite(hi[i])]
        self.iu_lo = [i for i in range(nu) if math.isfinite(lo[i])]

        # soft state bounds
        self.nb = self.ns = 0  # bounded states; slacks (nb when soft, 0 when hard)
        self.ix_hi, self.ix_lo, self.bound_idx = [], [], []
        sb = spec.state_bounds
        if sb is not None:
            bidx = state_indices(sb.states, names, "policy.state_bounds.states")
            if len(sb.lo) != len(bidx) or len(sb.hi) != len(bidx):
                raise SpecError(
                    f"policy.state_bounds: lo and hi need {len(bidx)} values (one per listed state), "
                    f"got {len(sb.lo)} and {len(sb.hi)}"
                )
            self.bound_idx, self.nb, self.rho = bidx, len(bidx), float(sb.slack_weight)
            self.ns = 0 if sb.kind == "hard" else self.nb
            xlo = torch.tensor(sb.lo, dtype=dtype) - x_op[bidx]
            xhi = torch.tensor(sb.hi, dtype=dtype) - x_op[bidx]
            self.ix_hi = [j for j in range(self.nb) if math.isfinite(xhi[j])]
            self.ix_lo = [j for j in range(self.nb) if math.isfinite(xlo[j])]
            self.x_lo_dev, self.x_hi_dev = xlo, xhi
        self.nz = N * nu + self.ns
        self._build_constant_blocks(dtype)
        if not self.model_learned:
            Phi, Gam, Psi = condense(A, B, E, N)
            self.register_buffer("Phi", Phi, persistent=False)
            self.register_buffer("Gam", Gam, persistent=False)
            self.register_buffer("Psi", Psi, persistent=False)

    # ------------------------------------------------------------------ model access
    @property
    def A(self) -> Tensor:
        return self.A_param

    @property
    def B(self) -> Tensor:
        return self.B_param

    @property
    def Q(self) -> Tensor:
        return self.Qw()

    @property
    def R(self) -> Tensor:
        return self.Rw()

    @property
    def P(self) -> Tensor:
        return self.Qw() if self.Pw is None else self.Pw()

    def _build_constant_blocks(self, dtype):
        """Input-bound rows of G and h (constant), and the block layout used to shift warm starts."""
        N, nu, nz = self.N, self.nu, self.nz
        eye = torch.eye(N * nu, nz, dtype=dtype)
        rows, h, self.blocks = [], [], []  # blocks: (offset, width) of time-indexed groups, N rows each
        off = 0
        for sign, ii, bound in ((1.0, self.iu_hi, self.u_hi), (-1.0, self.iu_lo, self.u_lo)):
            if ii:
                sel = torch.tensor([k * nu + i for k in range(N) for i in ii])
                rows.append(sign * eye[sel])
                h.append((sign * (bound[ii] - self.u_op[ii])).repeat(N))
                self.blocks.append((off, len(ii)))
                off += N * len(ii)
        self.m_input = off
        G_u = torch.cat(rows) if rows else torch.zeros(0, nz, dtype=dtype)
        h_u = torch.cat(h) if h else torch.zeros(0, dtype=dtype)
        self.register_buffer("G_u", G_u, persistent=False)
        self.register_buffer("h_u", h_u, persistent=False)
        if self.nb:
            for ii in (self.ix_hi, self.ix_lo):
                if ii:
                    self.blocks.append((off, len(ii)))
                    off += N * len(ii)
            off += self.ns  # s ≥ 0
        self.m = off

    # ------------------------------------------------------------------ QP
    def _split_obs(self, obs: Tensor) -> tuple[Tensor, Tensor | None]:
        if self.obs_kind == "state":
            return obs[:, self.state_idx] - self.x_op, None
        x0 = obs[:, : self.n]
        return x0, (obs[:, self.n:] if self.disturbance_input else None)

    def _theta_terms(self, with_c: bool) -> dict:
        """Everything in the QP that depends on θ alone (not on the observation)."""
        N, nu, nb = self.N, self.nu, self.nb
        if self.model_learned:
            Phi, Gam, Psi = condense(self.A, self.B, self.E, N)
        else:
            Phi, Gam, Psi = self.Phi, self.Gam, self.Psi
        Q, R, P = self.Q, self.R, self.P
        # Q̄Γ block-wise: Q on x_1..x_{N-1}, P on x_N
        n, Nn = self.n, N * self.n
        QG = torch.cat([torch.matmul(Q, Gam[:-1]), (P @ Gam[-1])[None]], dim=0).reshape(Nn, -1)  # Q̄Γ
        Huu = 2.0 * (Gam.reshape(Nn, -1).T @ QG) + 2.0 * torch.kron(torch.eye(N, dtype=R.dtype), R)
        t = {"Phi": Phi, "Psi": Psi, "Fx": 2.0 * (QG.T @ Phi.reshape(Nn, n))}  # q_u = Fx x0 + Fc c + f0
        if not with_c:
            t["f0"] = -2.0 * (self.r.repeat(N) @ QG)
        else:  # x_s = x_r + K_x c, u_s = u_r + K_u c (the offset-free target)
            x_r, K_x, u_r, K_u = self._target()
            t["f0"] = -2.0 * (x_r.repeat(N) @ QG) - 2.0 * (R @ u_r).repeat(N)
            t["Fc"] = 2.0 * (QG.T @ (Psi - K_x).reshape(Nn, -1)) - 2.0 * (R @ K_u).repeat(N, 1)
        if nb == 0:
            t["H"] = 0.5 * (Huu + Huu.T)
            return t
        ns = self.ns
        t["H"] = torch.block_diag(0.5 * (Huu + Huu.T), 2.0 * self.rho * torch.eye(ns, dtype=Huu.dtype))
        Gb = Gam[:, self.bound_idx]  # (N, nb, N·nu)
        eye_s = torch.eye(nb, dtype=Huu.dtype)[:, :ns]  # hard bounds: no slack columns
        rows = [self.G_u]
        for sign, ii in ((1.0, self.ix_hi), (-1.0, self.ix_lo)):
            if ii:
                Gx = sign * Gb[:, ii].reshape(N * len(ii), N * nu)
                rows.append(torch.cat([Gx, -eye_s[ii].repeat(N, 1)], dim=1))
        if ns:
            rows.append(torch.cat([torch.zeros(ns, N * nu, dtype=Huu.dtype), -torch.eye(ns, dtype=Huu.dtype)], dim=1))
        t["G"] = torch.cat(rows)
        return t

    def build(self, obs: Tensor) -> QPData:
        nb = self.nb
        x0, c = self._split_obs(obs)
        M = obs.shape[0]
        t = self.scoped("mpc" if c is None else "mpc_c", lambda: self._theta_terms(c is not None))
        q_u = x0 @ t["Fx"].T + t["f0"]
        if c is not None:
            q_u = q_u + c @ t["Fc"].T
        if nb == 0:
            G = self.G_u if self.m else None
            h = self.h_u if self.m else None
            return QPData(t["H"], q_u, G, h)
        H = t["H"]
        q = torch.cat([q_u, torch.full((M, self.ns), self.rho, dtype=q_u.dtype)], dim=1)
        # predicted bounded states: Xb = Phi_b x0 + Gam_b U + Psi_b c, (N, nb) per member
        bi = self.bound_idx
        free = (t["Phi"][:, bi] @ x0.T).permute(2, 0, 1)  # (M, N, nb)
        if c is not None:
            free = free + (t["Psi"][:, bi] @ c.T).permute(2, 0, 1)
        hs = [self.h_u.expand(M, -1)]
        for sign, ii, bound in ((1.0, self.ix_hi, self.x_hi_dev), (-1.0, self.ix_lo, self.x_lo_dev)):
            if ii:
                hs.append((sign * (bound[ii] - free[:, :, ii])).reshape(M, -1))
        hs.append(torch.zeros(M, self.ns, dtype=H.dtype))
        return QPData(H, q, t["G"], torch.cat(hs, dim=1))

    def _target(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        if self.model_learned:
            return steady_state_target(self.A, self.B, self.E, self.r)
        return self.x_r, self.K_x, self.u_r, self.K_u

    def readout(self, z: Tensor) -> Tensor:
        # The QP holds the input bounds to its relative KKT tolerance, which with inputs of mixed
        # units (N and rad) can leave a bound exceeded by ~tol·max|G z|; the applied input is
        # projected onto the box, a change no larger than that (identity inside the bounds).
        u = z[:, : self.nu] + self.u_op
        if self.iu_lo or self.iu_hi:
            u = torch.clamp(u, min=self.u_lo.to(u), max=self.u_hi.to(u))
        return u

    def next_warm_start(self, info):
        """The active set shifted one step along the horizon (the last step repeated)."""
        if info is None or info.active is None or self.m == 0:
            return None
        a = info.active.clone()
        N = self.N
        for off, w in self.blocks:
            blk = info.active[:, off: off + N * w].reshape(-1, N, w)
            a[:, off: off + N * w] = torch.cat([blk[:, 1:], blk[:, -1:]], dim=1).reshape(-1, N * w)
        return a

    # ------------------------------------------------------------------ cvxpy statement
    def to_cvxpy(self) -> CvxpyForm:
        import cvxpy as cp

        N, n, nu, nb, nc = self.N, self.n, self.nu, self.nb, self.nc
        npf = lambda t: t.detach().double().numpy()  # noqa: E731
        obs = cp.Parameter(self.n_obs, name="obs")
        theta = {
            "Q": cp.Parameter((n, n), name="Q_sqrt", value=self.Qw.sqrt_factor()),
            "R": cp.Parameter((nu, nu), name="R_sqrt", value=self.Rw.sqrt_factor()),
        }
        theta["P"] = theta["Q"] if self.Pw is None else cp.Parameter((n, n), name="P_sqrt", value=self.Pw.sqrt_factor())
        A = cp.Parameter((n, n), name="A", value=npf(self.A)) if self.A.requires_grad else npf(self.A)
        B = cp.Parameter((n, nu), name="B", value=npf(self.B)) if self.B.requires_grad else npf(self.B)
        for k, v in (("A", A), ("B", B)):
            if isinstance(v, cp.Parameter):
                theta[k] = v
        z = cp.Variable(self.nz, name="z")
        X = [cp.Variable(n, name=f"x{k}") for k in range(N + 1)]
        U = [z[k * nu:(k + 1) * nu] for k in range(N)]
        r, x_op = npf(self.r), npf(self.x_op)
        if self.obs_kind == "state":
            S = np.zeros((n, self.n_obs))
            S[np.arange(n), self.state_idx] = 1.0
            cons = [X[0] == S @ obs - x_op]
        else:
            cons = [X[0] == obs[:n]]
        Ec = npf(self.E) @ obs[n:n + nc] if self.disturbance_input else 0.0
        for k in range(N):
            cons.append(X[k + 1] == A @ X[k] + B @ U[k] + Ec)
        xs, us = r, np.zeros(nu)
        if self.disturbance_input:  # target variables keep θ·(affine in obs) DPP
            x_r, K_x, u_r, K_u = (npf(t) for t in steady_state_target(self.A, self.B, self.E, self.r))
            xs, us = cp.Variable(n, name="x_s"), cp.Variable(nu, name="u_s")
            cons += [xs == x_r + K_x @ obs[n:n + nc], us == u_r + K_u @ obs[n:n + nc]]
        cost = sum(cp.sum_squares(theta["Q"] @ (X[k] - xs)) for k in range(1, N))
        cost += cp.sum_squares(theta["P"] @ (X[N] - xs))
        cost += sum(cp.sum_squares(theta["R"] @ (U[k] - us)) for k in range(N))
        for i in self.iu_hi:
            cons += [U[k][i] <= float(self.u_hi[i] - self.u_op[i]) for k in range(N)]
        for i in self.iu_lo:
            cons += [U[k][i] >= float(self.u_lo[i] - self.u_op[i]) for k in range(N)]
        if nb:
            bi = self.bound_idx
            if self.ns:
                s = z[N * nu:]
                cost += self.rho * (cp.sum(s) + cp.sum_squares(s))
                cons.append(s >= 0)
            sl = (lambda j: s[j]) if self.ns else (lambda j: 0.0)
            for j in self.ix_hi:
                cons += [X[k][bi[j]] <= float(self.x_hi_dev[j]) + sl(j) for k in range(1, N + 1)]
            for j in self.ix_lo:
                cons += [X[k][bi[j]] >= float(self.x_lo_dev[j]) - sl(j) for k in range(1, N + 1)]
        return CvxpyForm(cp.Problem(cp.Minimize(cost), cons), obs, z, theta)

    def prediction_model(self) -> PredictionModel:
        return PredictionModel(A=self.A.detach(), B=self.B.detach(), E=self.E, x_op=self.x_op, u_op=self.u_op,
                               state_idx=list(self.state_idx))

    def describe(self) -> str:
        N, n, nu, nb = self.N, self.n, self.nu, self.nb
        learned = ", ".join(self.learn_names) or "(none)"
        dep_H = "θ (" + ", ".join(k for k in ("Q", "R", "P", "A", "B") if k in self.learn_names) + ")"
        lines = [
            f"mpc (condensed): {self.nz} variables (N·nu = {N}·{nu} inputs + {self.ns} slacks), "
            f"{self.m} inequalities, 0 equalities; horizon N = {N}",
            f"  model: {n} states [{', '.join(self.state_names)}], {nu} inputs, "
            f"x_op = {self.x_op.tolist()}, u_op = {self.u_op.tolist()}"
            + (", offset-free: x⁺ = A x + B u + E ĉ, E = [0; dt·I], target (x_s, u_s)(ĉ) with "
               f"x_s[{', '.join(self.state_names[: n - self.nc])}] = r" if self.disturbance_input else ""),
            ("  min Σ_{k=1}^{N-1} ‖x_k − x_s‖²_Q + ‖x_N − x_s‖²_P + Σ_{k=0}^{N-1} ‖u_k − u_s‖²_R"
             if self.disturbance_input else "  min Σ_{k=1}^{N-1} ‖x_k − r‖²_Q + ‖x_N − r‖²_P + Σ_{k=0}^{N-1} ‖u_k‖²_R")
            + (" + ρ(1ᵀs + sᵀs)" if self.ns else "")
            + f"   (P: {self.P_source})",
            f"  s.t. input bounds lo ≤ u_k + u_op ≤ hi ({len(self.iu_lo) + len(self.iu_hi)} per step)"
            + (f"; soft state bounds on [{', '.join(self.state_names[i] for i in self.bound_idx)}] with slack s ≥ 0, ρ = {self.rho:g}" if self.ns else "")
            + (f"; hard state bounds on [{', '.join(self.state_names[i] for i in self.bound_idx)}] on every predicted step" if nb and not self.ns else ""),
            f"  H = 2(ΓᵀQ̄Γ + R̄) depends on {dep_H if dep_H != 'θ ()' else 'nothing learned'}, not on the observation (unbatched)",
            "  q = 2ΓᵀQ̄(Φx₀ + Ψĉ − x̄_s) − 2R̄ū_s depends on θ and the observation; G "
            + ("and h depend on the observation (predicted bounded states)" if nb else "and h are constant"),
            f"  u = z[:nu] + u_op;  θ (learned): {learned} ({self.Qw.parametrization} weights)",
        ]
        return "\n".join(lines)


def _register() -> None:
    from e2eqp_cli.policies import register_structure

    register_structure("mpc", MPCSpec, lambda spec, ctx: MPCPolicy(spec, ctx.plant, obs_kind=ctx.obs_kind, dtype=ctx.dtype))


_register()

__all__ = ["MPCPolicy", "MPCSpec", "condense", "dare", "resolve_model", "steady_state_target", "did_you_mean"]
