"""Compile a DPP cvxpy QP into affine maps parameters → (H, q, G, h, E, b) as torch tensors.

cvxpy canonicalizes a DPP problem once into a parametrized program whose data is affine in the
parameters. We read that program through the public `Problem.get_problem_data(CLARABEL)` (the
quadratic-objective conic form ``min ½xᵀPx + cᵀx s.t. Ax + s = b, s ∈ {0}^p × R_+^m``): evaluating
it at π = 0 and at every unit vector e_i of the stacked parameter vector π recovers the constant
term and each linear map exactly (then checked at a random π). The canonical variable x holds
the user's variables plus cvxpy's auxiliary ones; `var_slice` locates a user variable in it.

    H(π) = H_0 + Σ_i π_i H_i,  q(π) = q_0 + Σ_i π_i q_i,  G = A_nonneg, h = b_nonneg, E = A_zero, b = b_zero
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from e2eqp_cli.errors import SpecError

Tensor = torch.Tensor


@dataclass
class Affine:
    """An affine map of the parameter vector π (D,) to a tensor of shape `shape`: T_0 + Σ π_i T_i."""

    const: Tensor  # shape
    lin: Tensor  # (D, *shape)

    def depends(self, cols: slice) -> bool:
        return bool(self.lin[cols].abs().max() > 0) if self.lin[cols].numel() else False

    def __call__(self, pi_shared: Tensor, cols_shared: slice, pi_batched: Tensor | None, cols_batched: slice) -> Tensor:
        """Evaluate with the shared part of π (D_s,) and an optional batched part (M, D_b)."""
        out = self.const + torch.tensordot(pi_shared, self.lin[cols_shared], dims=1)
        if pi_batched is not None and self.depends(cols_batched):
            out = out + torch.tensordot(pi_batched, self.lin[cols_batched], dims=1)
        return out


@dataclass
class CompiledQP:
    """A DPP QP as affine maps of π = [shared parameters, batched parameters] (each C-order flattened).

    Attributes:
        params: the cvxpy parameters in π order; sizes their sizes; n, m, p the QP sizes.
        H, q, G, h, E, b: `Affine` maps (G/E None when there are no such constraints).
    """

    params: list
    sizes: list[int]
    n: int
    m: int
    p: int
    H: Affine
    q: Affine
    G: Affine | None
    h: Affine | None
    E: Affine | None
    b: Affine | None
    var_offsets: dict[int, int]

    def var_slice(self, variable) -> slice:
        """Where `variable` (column-major flattened, as cvxpy stores it) sits in the canonical x."""
        if variable.id not in self.var_offsets:
            raise SpecError(f"variable `{variable.name()}` does not appear in the problem")
        o = self.var_offsets[variable.id]
        return slice(o, o + variable.size)


def _vec_value(param, v: np.ndarray):
    param.value = v.reshape(param.shape) if param.shape else float(v.reshape(()))


def _data(problem):
    import cvxpy as cp

    data, _, _ = problem.get_problem_data(cp.CLARABEL)
    dims = data["dims"]
    P = data["P"].toarray() if data.get("P") is not None else None
    return data, dims, P


def compile_qp(problem, params: list, *, check: bool = True, dtype=torch.float64) -> CompiledQP:
    """The affine maps of a DPP QP `problem` in the parameters `params` (every parameter of the problem).

    Raises:
        SpecError: the problem is not DPP, not a QP (second-order, exponential, PSD or power cones),
            or `params` does not list every parameter of the problem.
    """
    import cvxpy as cp

    if not isinstance(problem, cp.Problem):
        raise SpecError(f"expected a cvxpy.Problem, got {type(problem).__name__}")
    if not problem.is_dcp(dpp=True):
        raise SpecError(
            "the cvxpy problem is not DPP (disciplined parametrized programming): e.g. a product of two "
            "parameters or a parameter inside a nonlinear atom; see https://www.cvxpy.org/tutorial/dpp"
        )
    if not problem.is_qp():
        raise SpecError(
            "the cvxpy problem is not a QP: the objective must be quadratic (e.g. sum_squares, quad_form with a "
            "constant matrix) and every constraint affine (no norms, exp/log, SOC or PSD constraints)"
        )
    ids = {p.id for p in params}
    missing = [p.name() for p in problem.parameters() if p.id not in ids]
    if missing:
        raise SpecError(f"the cvxpy problem has parameters that are neither learned nor observed: {', '.join(missing)}")
    if len(ids) != len(params):
        raise SpecError("a cvxpy parameter is listed twice")
    old = [p.value for p in params]
    sizes = [int(np.prod(p.shape)) if p.shape else 1 for p in params]
    D = sum(sizes)

    def at(pi: np.ndarray):
        off = 0
        for p, s in zip(params, sizes):
            _vec_value(p, pi[off:off + s])
            off += s
        data, dims, P = _data(problem)
        if dims.soc or dims.exp or dims.psd or getattr(dims, "p3d", None):
            raise SpecError("the cvxpy problem is not a QP: it canonicalizes to cone constraints beyond linear ones")
        nz = dims.zero
        A = data["A"].toarray()
        bb = np.asarray(data["b"], dtype=float)
        n = A.shape[1]
        P = np.zeros((n, n)) if P is None else P
        for key in ("lower_bounds", "upper_bounds"):
            if data.get(key) is not None and np.isfinite(data[key]).any():
                raise SpecError("variable bounds (Variable(bounds=...)) are not supported: write them as constraints")
        return [P, np.asarray(data["c"], dtype=float), A[nz:], bb[nz:], A[:nz], bb[:nz]], data

    try:
        base, data0 = at(np.zeros(D))
        lin = [np.zeros((D, *t.shape)) for t in base]
        for i in range(D):
            e = np.zeros(D)
            e[i] = 1.0
            vals, _ = at(e)
            for k, t in enumerate(vals):
                lin[k][i] = t - base[k]
        if check:  # the maps are affine by DPP; verify at a random point
            pi = np.random.default_rng(0).uniform(0.5, 1.5, D)
            vals, _ = at(pi)
            for k, t in enumerate(vals):
                pred = base[k] + np.tensordot(pi, lin[k], axes=1)
                if not np.allclose(pred, t, atol=1e-9 * (1 + np.abs(t).max())):
                    raise RuntimeError("extracted QP data is not affine in the parameters (cvxpy canonicalization changed?)")
    finally:
        for p, v in zip(params, old):
            p.value = v
    pp = data0[cp.settings.PARAM_PROB]
    offsets = dict(pp.var_id_to_col)
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)  # noqa: E731
    maps = [Affine(t(c), t(L)) for c, L in zip(base, lin)]
    H, q, G, h, E, b = maps
    # cvxpy's P is symmetric already; keep it exactly symmetric
    H = Affine(0.5 * (H.const + H.const.T), 0.5 * (H.lin + H.lin.transpose(1, 2)))
    n, m, p = base[0].shape[0], base[2].shape[0], base[4].shape[0]
    return CompiledQP(
        params=list(params), sizes=sizes, n=n, m=m, p=p, H=H, q=q,
        G=G if m else None, h=h if m else None, E=E if p else None, b=b if p else None,
        var_offsets=offsets,
    )


__all__ = ["compile_qp", "CompiledQP", "Affine"]
