"""Iterative refinement for an ill-conditioned H (float64): one LU-based step on the full KKT system.

Every path solves the final active set's KKT system through a factorization of H (its inverse,
its Cholesky factor, or the reduced Zᵀ H Z of `_eliminate`); their answers are backward stable
but, at cond(H) ≳ 1e5, the error this leaves in z (≈ cond · eps) is larger than what an LU
factorization of the full, symmetric indefinite KKT matrix gives with one correction step
(measured on a trained DeePC, cond(H) 2.1e6: u 1.2e-10…2.8e-10 relative off a 30-digit solve
before, see bench/RESULTS.md "Round 8"). So when a shared H is that ill-conditioned, the solved
members' (z, λ, ν) get one step of iterative refinement

    K_A = [H  C_Aᵀ; C_A  0],   r = [−q; d_A] − K_A [z; y_A],   [z; y_A] += K_A⁻¹ r   (LU),

with C_A = [G_A; E] the final active rows (a member whose correction is not small, i.e. a
singular K_A, keeps its answer). Inactive rows enter as identity rows (y_i = 0), so
all members share one matrix shape; without inequalities K is shared and factored once. The
step is detached: the gradient is the path's implicit one. Well-conditioned problems and float32
are untouched (bit for bit).
"""

from __future__ import annotations

import torch

from e2eqp_cli.qp._checks import QPData, _Memo
from e2eqp_cli.qp.solver import _amax, residuals, stack_constraints

REFINE_COND = 1e5  # cond(H) above which a float64 answer is refined
_MAX_STEP = 1e-6  # relative size of an accepted correction

_COND_MEMO = _Memo(values_only=True)


def _cond(H: torch.Tensor) -> float:
    ev = torch.linalg.eigvalsh(H)
    lo = float(ev[0])
    return float("inf") if lo <= 0 else float(ev[-1]) / lo


def needs_refinement(d: QPData) -> bool:
    """A float64 batch with equality constraints, shared H, G, E and cond(H) above REFINE_COND.

    Only problems with equalities: the error this step removes was measured there (DeePC: the
    equality-eliminated solve), while without equalities (a condensed MPC) the step costs one LU
    of the full KKT system per member for no measured gain (the lander's 1000-vehicle eval went
    from 2.6 s to 27 s with the same results to every printed digit)."""
    if d.E is None or d.q.dtype != torch.float64 or any(x is not None and x.dim() != 2 for x in (d.H, d.G, d.E)):
        return False
    return _COND_MEMO.get(d.H, _cond) > REFINE_COND


def refine(d: QPData, z, lam, nu, active, solved, tol):
    """(z, λ, ν) after one LU refinement step on the members `solved` (others unchanged); a
    member whose refined answer fails the acceptance test (relative KKT residuals ≤ tol) keeps
    its answer."""
    C, dvec = stack_constraints(d)
    M, n, m, p = d.M, d.n, d.m, d.p
    H = d.H.detach()
    if C is None:
        return z, lam, nu
    C, dvec = C.detach(), dvec.detach()
    k = m + p
    y = torch.cat([lam * active, nu], 1)
    mask = torch.cat([active, torch.ones(M, p, dtype=torch.bool, device=z.device)], 1)
    r1 = -d.q.detach() - z @ H - y @ C  # C shared (H shared): batched products
    r2 = torch.where(mask, dvec - z @ C.T, torch.zeros_like(dvec))
    rhs = torch.cat([r1, r2], 1)
    if bool(mask.all()) or m == 0:
        K = torch.zeros(n + k, n + k, dtype=H.dtype, device=H.device)
        K[:n, :n], K[:n, n:], K[n:, :n] = H, C.T, C
        ds, fine = _lu_solve(K.unsqueeze(0), rhs.T.unsqueeze(0))
        ds, fine = ds[0].T, fine.expand(M)
    else:
        fm = mask.to(H.dtype)
        K = torch.zeros(M, n + k, n + k, dtype=H.dtype, device=H.device)
        K[:, :n, :n] = H
        K[:, :n, n:] = C.T * fm.unsqueeze(1)
        K[:, n:, :n] = C * fm.unsqueeze(-1)
        K[:, n:, n:] = torch.diag_embed(1.0 - fm)
        ds, fine = _lu_solve(K, rhs.unsqueeze(-1))
        ds = ds.squeeze(-1)
    # a correction is small; a large one means K_A is singular (e.g. both bounds of a box
    # narrower than the tolerance active, or dependent active rows): that member is left as is
    dz, dy = ds[:, :n], ds[:, n:]
    small = ((dz.abs().amax(-1) <= _MAX_STEP * (1 + z.abs().amax(-1)))
             & (_amax(dy) <= _MAX_STEP * (1 + _amax(y))))
    ok = (solved & fine & torch.isfinite(ds).all(-1) & small).unsqueeze(-1)
    z2, y2 = z + dz, y + dy
    lam2 = torch.where(active, y2[:, :m], lam).clamp(min=0) if m else lam
    nu2 = y2[:, m:] if p else nu
    dd = QPData(H, d.q.detach(), None if d.G is None else d.G.detach(), None if d.h is None else d.h.detach(),
                None if d.E is None else d.E.detach(), None if d.b is None else d.b.detach())
    pres, dres = residuals(dd, z2, lam2, nu2)
    ok = ok & ((pres <= tol) & (dres <= tol)).unsqueeze(-1)
    return torch.where(ok, z2, z), torch.where(ok, lam2, lam), torch.where(ok, nu2, nu)


def _lu_solve(K, rhs):
    """(K⁻¹ rhs, whether each K of the batch factored) for a batch of K (B, N, N), rhs (B, N, c):
    only the members whose LU factor has no zero pivot are solved (NaN elsewhere). torch's solve_ex
    raised on a batch with a singular K at 2 threads ("Pivots given to lu_solve must all be greater
    or equal to 1", after MKL's "Parameter 6 was incorrect on entry to DLASWP": 4 of ~45 PSD cases
    of a fuzz run, not reproduced at 1 thread); a factorization that raises leaves every member
    unrefined."""
    ds = torch.full_like(rhs, float("nan"))
    try:
        LU, piv, info = torch.linalg.lu_factor_ex(K)
        fine = info == 0
        if bool(fine.all()):
            return torch.linalg.lu_solve(LU, piv, rhs), fine
        idx = torch.nonzero(fine).squeeze(1)
        if idx.numel():
            ds[idx] = torch.linalg.lu_solve(LU[idx], piv[idx], rhs[idx])
        return ds, fine
    except RuntimeError:
        return ds, torch.zeros(K.shape[0], dtype=torch.bool, device=K.device)
