"""Batched Mehrotra predictor–corrector interior-point method (the verified fallback).

Newton system per iteration, reduced by eliminating the slacks s and multipliers λ:
    (H + GᵀDG + ρEᵀE + δI) dz + Eᵀdν = r1,   E dz = -r_e,   D = λ/s,
factored once per iteration (batched Cholesky, then a Cholesky of the p×p Schur complement
E K⁻¹Eᵀ) and reused for the predictor and the corrector.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from e2eqp_cli.qp._checks import QPData
from e2eqp_cli.qp.solver import DUAL_INFEASIBLE, MAX_ITER, PRIMAL_INFEASIBLE, SOLVED, _amax, mv, rmv


def _bound_struct(G):
    """Shared G with one nonzero per row: GᵀDG is diagonal (returns col, coef²) else None."""
    if G is None or G.dim() != 2:
        return None
    nz = G != 0
    if not bool((nz.sum(1) == 1).all()):
        return None
    col = nz.to(torch.int64).argmax(1)
    coef = G.gather(1, col[:, None]).squeeze(1)
    return col, coef * coef


def _max_step(x, dx):
    """Largest α ≤ 1 with x + α dx ≥ 0 (per member)."""
    ratio = torch.where(dx < 0, -x / dx, torch.full_like(x, float("inf")))
    return ratio.amin(-1).clamp(max=1.0) if x.shape[-1] else x.new_ones(x.shape[0])


class IPMResult(NamedTuple):
    z: torch.Tensor  # (M, n)
    lam: torch.Tensor  # (M, m)
    s: torch.Tensor  # (M, m) slacks h − Gz
    nu: torch.Tensor  # (M, p)
    status: torch.Tensor  # (M,) long
    iters: torch.Tensor  # (M,) long


def ipm(d: QPData, tol: float, max_iter: int) -> IPMResult:
    """Solve every member (see `IPMResult`)."""
    M, n, m, p = d.M, d.n, d.m, d.p
    dt, dev = d.q.dtype, d.q.device
    H, q, G, h, E, b = d.H, d.q, d.G, d.h, d.E, d.b
    eye = torch.eye(n, dtype=dt, device=dev)
    Hs = H.abs().amax(dim=(-2, -1)) if H.dim() == 3 else H.abs().amax().expand(M)
    delta = (1e-11 * (1 + Hs))[:, None, None]
    rho = 0.0
    if E is not None:
        En = E.abs().amax()
        rho = float((1 + Hs.max()) / (En * En).clamp(min=1e-30))
    bstruct = _bound_struct(G)
    Hb = H.expand(M, n, n) if H.dim() == 2 else H
    base = Hb + delta * eye
    if E is not None:
        base = base + rho * (E.transpose(-1, -2) @ E).expand(M, n, n)

    def factor(D):
        K = base
        if G is not None:
            if bstruct is not None:
                col, c2 = bstruct
                diag = torch.zeros(M, n, dtype=dt, device=dev).index_add_(1, col, D * c2)
                K = K + torch.diag_embed(diag)
            else:
                K = K + (G.transpose(-1, -2) * D.unsqueeze(-2)) @ G
        L, info = torch.linalg.cholesky_ex(K)
        bad = info != 0
        if bool(bad.any()):
            K = K + (1e-7 * (1 + torch.diagonal(K, dim1=-2, dim2=-1).abs().amax(-1)))[:, None, None] * eye * bad[:, None, None]
            L, info = torch.linalg.cholesky_ex(K)
        LE = KE = None
        if E is not None:
            KE = torch.cholesky_solve(E.transpose(-1, -2).expand(M, n, p), L)
            SE = E @ KE
            SE = SE + (1e3 * torch.finfo(dt).eps * (1 + torch.diagonal(SE, dim1=-2, dim2=-1).abs().amax(-1)))[:, None, None] * torch.eye(p, dtype=dt, device=dev)
            LE, _ = torch.linalg.cholesky_ex(SE)
        return L, KE, LE, info == 0

    def kkt_solve(fac, r1, re):
        L, KE, LE, _ = fac
        if E is not None:
            r1 = r1 - rho * rmv(E, re)
        t = torch.cholesky_solve(r1.unsqueeze(-1), L).squeeze(-1)
        if E is None:
            return t, None
        dnu = torch.cholesky_solve((mv(E, t) + re).unsqueeze(-1), LE).squeeze(-1)
        return t - torch.matmul(KE, dnu.unsqueeze(-1)).squeeze(-1), dnu

    # ---- initial point: the D = I Newton system, then shift s and λ into the interior
    zeros_m = q.new_zeros(M, m)
    re0 = -b if E is not None else None
    if G is not None:
        fac = factor(torch.ones(M, m, dtype=dt, device=dev))
        z, nu = kkt_solve(fac, -q + rmv(G, h), re0 if E is not None else None)
        s = h - mv(G, z)
        lam = -s.clone()
        sh = lambda x: x + (1 + (-x.amin(-1, keepdim=True)).clamp(min=0)) * (x.amin(-1, keepdim=True) < 1e-8)
        s, lam = sh(s), sh(lam)
    else:
        fac = factor(zeros_m)
        z, nu = kkt_solve(fac, -q, re0)
        s, lam = zeros_m, zeros_m
    if nu is None:
        nu = q.new_zeros(M, 0)

    status = torch.full((M,), MAX_ITER, dtype=torch.long, device=dev)
    iters = torch.zeros(M, dtype=torch.long, device=dev)
    active_m = torch.ones(M, dtype=torch.bool, device=dev)
    qn, hn = _amax(q), _amax(h) if G is not None else q.new_zeros(M)
    bn = _amax(b) if E is not None else q.new_zeros(M)
    for _it in range(max_iter):
        Hz = mv(H, z)
        rd = Hz + q
        den_d = torch.maximum(_amax(Hz), qn)
        pres = q.new_zeros(M)
        if G is not None:
            Gz, Gl = mv(G, z), rmv(G, lam)
            rd = rd + Gl
            rp = Gz + s - h
            den_d = torch.maximum(den_d, _amax(Gl))
            pres = _amax(rp) / (1 + torch.maximum(torch.maximum(_amax(Gz), hn), _amax(s)))
            mu = (s * lam).sum(-1) / m
        else:
            rp = zeros_m
            mu = q.new_zeros(M)
        if E is not None:
            Ez, En_ = mv(E, z), rmv(E, nu)
            rd = rd + En_
            re = Ez - b
            den_d = torch.maximum(den_d, _amax(En_))
            pres = torch.maximum(pres, _amax(re) / (1 + torch.maximum(_amax(Ez), bn)))
        else:
            re = None
        dres = _amax(rd) / (1 + den_d)
        obj = 0.5 * (z * Hz).sum(-1) + (q * z).sum(-1)
        gap = (s * lam).sum(-1) / (1 + obj.abs()) if G is not None else q.new_zeros(M)
        conv = (pres <= tol) & (dres <= tol) & (gap <= tol)
        # infeasibility certificates on the current iterates
        if G is not None or E is not None:
            ynorm = torch.maximum(_amax(lam), _amax(nu))
            Cty = (rmv(G, lam) if G is not None else 0) + (rmv(E, nu) if E is not None else 0)
            dty = ((h * lam).sum(-1) if G is not None else 0) + ((b * nu).sum(-1) if E is not None else 0)
            pinf = (ynorm > 1e6 * (1 + qn)) & (_amax(Cty) <= 1e-8 * ynorm * (1 + _amax(Hz) / (1 + _amax(z)))) & (dty < -1e-8 * ynorm)
        else:
            pinf = torch.zeros_like(conv)
        zn = _amax(z)
        dinf = zn > 1e8 * (1 + qn + hn + bn)
        if G is not None:
            dinf = dinf & ((Gz / zn[:, None]).amax(-1) <= 1e-7)
        dinf = dinf & (_amax(Hz) <= 1e-7 * zn * (1 + Hs)) & ((q * z).sum(-1) < 0)
        if E is not None:
            dinf = dinf & (_amax(Ez) <= 1e-7 * zn)
        newly = active_m & (conv | pinf | dinf)
        status = torch.where(newly & conv, SOLVED, status)
        status = torch.where(newly & ~conv & pinf, PRIMAL_INFEASIBLE, status)
        status = torch.where(newly & ~conv & ~pinf & dinf, DUAL_INFEASIBLE, status)
        active_m = active_m & ~newly
        if not bool(active_m.any()):
            break
        iters = iters + active_m.long()
        if G is None:
            # equality-constrained only: one exact Newton step solves it
            fac = factor(zeros_m)
            dz, dnu = kkt_solve(fac, -rd, re)
            keep = active_m[:, None]
            z = z + dz * keep
            nu = nu + dnu * keep
            continue
        D = lam / s
        fac = factor(D)

        def direction(rc):
            r1 = -rd - rmv(G, D * rp - rc / s)
            dz, dnu = kkt_solve(fac, r1, re)
            Gdz = mv(G, dz)
            ds = -rp - Gdz
            dl = D * (Gdz + rp) - rc / s
            return dz, dnu, ds, dl

        dz, dnu, ds, dl = direction(s * lam)
        a_aff = torch.minimum(_max_step(s, ds), _max_step(lam, dl))
        mu_aff = ((s + a_aff[:, None] * ds) * (lam + a_aff[:, None] * dl)).sum(-1) / m
        sigma = (mu_aff / mu.clamp(min=torch.finfo(dt).tiny)).clamp(0, 1) ** 3
        dz, dnu, ds, dl = direction(s * lam + ds * dl - (sigma * mu)[:, None])
        alpha = (0.99 * torch.minimum(_max_step(s, ds), _max_step(lam, dl))).clamp(max=1.0)
        alpha = (alpha * active_m)[:, None]
        z = z + alpha * dz
        s = (s + alpha * ds).clamp(min=torch.finfo(dt).tiny)
        lam = (lam + alpha * dl).clamp(min=torch.finfo(dt).tiny)
        if dnu is not None:
            nu = nu + alpha * dnu
    return IPMResult(z, lam, s, nu, status, iters)
