"""The MPC's inequality constraints: hard input bounds and (soft or hard) state bounds.

With decision z = [U (N·nu); s (ns)] (`policies/mpc.py`) the rows of G z ≤ h are, in order,

    u_k[i] ≤ hi_u[i] − u_op[i],  −u_k[i] ≤ −(lo_u[i] − u_op[i])        (finite sides only; constant)
    Γ_b U − s ≤ hi_x − x_op − Φ_b x_0 − Ψ_b c,  −Γ_b U − s ≤ …         (k = 1..N; h per member)
    −s ≤ 0

One slack per bounded state coordinate, shared over the horizon (ns = nb), so a soft-bounded QP
is always feasible and the slack count does not grow with N; `kind: hard` drops the slacks
(ns = 0). `blocks` records the time-indexed row groups, so a warm start can be shifted a step.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import torch
from pydantic import Field

from e2eqp_cli.config.types import Strict
from e2eqp_cli.errors import SpecError
from e2eqp_cli.policies.base import resolve_input_bounds, state_indices

Tensor = torch.Tensor


class SoftStateBoundsSpec(Strict):
    states: list[str]
    lo: list[float]
    hi: list[float]
    slack_weight: Annotated[float, Field(gt=0)] = 1e3
    kind: Literal["soft", "hard"] = Field(
        "soft", description="soft: lo − s ≤ x_k ≤ hi + s with a penalized slack s ≥ 0 (always feasible); "
        "hard: lo ≤ x_k ≤ hi on every predicted step (a member whose QP is infeasible is flagged)")


class MPCConstraints:
    """The constraint half of `MPCPolicy` (a mixin: it reads N, nu, u_op and writes the bound
    attributes the QP, the warm start, `to_cvxpy` and `describe` use)."""

    def _init_bounds(self, spec, plant, names: list[str], x_op: Tensor, dtype) -> None:
        """Input bounds (deviation coordinates; infinite sides dropped) and the state bounds."""
        nu = self.nu
        lo, hi = (torch.full((nu,), -math.inf, dtype=dtype), torch.full((nu,), math.inf, dtype=dtype))
        if spec.input_bounds is not None:
            lo, hi = resolve_input_bounds(spec.input_bounds, plant, "policy.input_bounds", dtype)
        self.u_lo, self.u_hi = lo, hi
        self.iu_hi = [i for i in range(nu) if math.isfinite(hi[i])]
        self.iu_lo = [i for i in range(nu) if math.isfinite(lo[i])]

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

    def _state_bound_G(self, Gam: Tensor, dtype) -> Tensor:
        """G of the whole QP with state bounds (θ-dependent through Γ, not on the observation)."""
        N, nu, nb, ns = self.N, self.nu, self.nb, self.ns
        Gb = Gam[:, self.bound_idx]  # (N, nb, N·nu)
        eye_s = torch.eye(nb, dtype=dtype)[:, :ns]  # hard bounds: no slack columns
        rows = [self.G_u]
        for sign, ii in ((1.0, self.ix_hi), (-1.0, self.ix_lo)):
            if ii:
                Gx = sign * Gb[:, ii].reshape(N * len(ii), N * nu)
                rows.append(torch.cat([Gx, -eye_s[ii].repeat(N, 1)], dim=1))
        if ns:
            rows.append(torch.cat([torch.zeros(ns, N * nu, dtype=dtype), -torch.eye(ns, dtype=dtype)], dim=1))
        return torch.cat(rows)

    def _state_bound_h(self, t: dict, x0: Tensor, c: Tensor | None, dtype) -> Tensor:
        """h (M, m) with state bounds: the predicted free response of the bounded states moves it."""
        M = x0.shape[0]
        # predicted bounded states: Xb = Phi_b x0 + Gam_b U + Psi_b c, (N, nb) per member
        bi = self.bound_idx
        free = (t["Phi"][:, bi] @ x0.T).permute(2, 0, 1)  # (M, N, nb)
        if c is not None:
            free = free + (t["Psi"][:, bi] @ c.T).permute(2, 0, 1)
        hs = [self.h_u.expand(M, -1)]
        for sign, ii, bound in ((1.0, self.ix_hi, self.x_hi_dev), (-1.0, self.ix_lo, self.x_lo_dev)):
            if ii:
                hs.append((sign * (bound[ii] - free[:, :, ii])).reshape(M, -1))
        hs.append(torch.zeros(M, self.ns, dtype=dtype))
        return torch.cat(hs, dim=1)
