"""Bit-identity check of every `solve_qp` path: `--save F` solves a fixed set of QPs through each
path (separable, bound-only torch and compiled, general torch, compiled dual, eliminated, and
the fallbacks from the fast paths to the torch path) and stores z, the statuses, the active sets
and the gradients of a fixed weighted sum with respect to every input; `--compare F` solves them
again and reports, per case, whether every tensor is bitwise equal (torch.equal of
the bit patterns, so that NaN entries compare).

    python bench/qp_paths_check.py --save /tmp/before.pt     # before a refactor
    python bench/qp_paths_check.py --compare /tmp/before.pt  # after it: exit 1 on any difference
"""

from __future__ import annotations

import argparse
import sys

import torch

from e2eqp_cli.qp import SolverOptions, solve_qp


def _spd(n, g, cond=10.0, dt=torch.float64):
    A = torch.randn(n, n, generator=g, dtype=torch.float64)
    Q, _ = torch.linalg.qr(A)
    ev = torch.logspace(0, torch.log10(torch.tensor(cond)).item(), n, dtype=torch.float64)
    return ((Q * ev) @ Q.T).to(dt)


def _box(n, M, g, dt, width=1.0):
    G = torch.cat([torch.eye(n), -torch.eye(n)]).to(dt)
    h = (width * (0.2 + torch.rand(M, 2 * n, generator=g, dtype=torch.float64))).to(dt)
    return G, h


def cases():
    g = torch.Generator().manual_seed(1234)
    out = {}
    for dt in (torch.float64, torch.float32):
        tag = "f64" if dt == torch.float64 else "f32"
        M, n = 24, 8
        # separable: diagonal H, boxes
        H = torch.diag(1 + torch.rand(n, generator=g, dtype=torch.float64)).to(dt)
        q = (3 * torch.randn(M, n, generator=g, dtype=torch.float64)).to(dt)
        G, h = _box(n, M, g, dt)
        out[f"separable_{tag}"] = dict(H=H, q=q, G=G, h=h, opts={})
        # bound-only, dense H: torch and compiled, with and without a warm start
        H = _spd(n, g, 50.0, dt)
        q = (3 * torch.randn(M, n, generator=g, dtype=torch.float64)).to(dt)
        G, h = _box(n, M, g, dt)
        h2 = h.clone()
        h2[3, 0] = -h2[3, n] - 0.5  # an empty box: this member takes the general path
        for kern in (False, True):
            k = "kernel" if kern else "torch"
            out[f"bound_{k}_{tag}"] = dict(H=H, q=q, G=G, h=h, opts=dict(kernel=kern))
            out[f"bound_{k}_fallback_{tag}"] = dict(H=H, q=q, G=G, h=h2, opts=dict(kernel=kern))
            out[f"bound_{k}_warm_{tag}"] = dict(H=H, q=q, G=G, h=h, opts=dict(kernel=kern), warm="prev")
        # bound-only with a batched H (torch bound path)
        Hb = torch.stack([_spd(n, g, 20.0, dt) for _ in range(M)])
        out[f"bound_batchedH_{tag}"] = dict(H=Hb, q=q, G=G, h=h, opts={})
        # general: dense G and E, shared H (dual kernel / torch), batched H (torch)
        m, p = 14, 2
        Gg = torch.randn(m, n, generator=g, dtype=torch.float64).to(dt)
        hg = (0.3 + torch.rand(M, m, generator=g, dtype=torch.float64)).to(dt)
        Eg = torch.randn(p, n, generator=g, dtype=torch.float64).to(dt)
        bg = (0.1 * torch.randn(M, p, generator=g, dtype=torch.float64)).to(dt)
        hg2 = hg.clone()
        Gg2 = torch.cat([Gg, -Gg[:1]])
        hg2 = torch.cat([hg, -hg[:, :1] - 1.0], 1)  # member rows 0 and m contradict: infeasible
        hg2[1:, m] = 5.0
        for kern in (False, True):
            k = "kernel" if kern else "torch"
            kw = dict(eliminate=False, kernel=kern)
            out[f"general_{k}_{tag}"] = dict(H=H, q=q, G=Gg, h=hg, E=Eg, b=bg, opts=kw)
            out[f"general_{k}_ineq_{tag}"] = dict(H=H, q=q, G=Gg, h=hg, opts=kw)
            out[f"general_{k}_warm_{tag}"] = dict(H=H, q=q, G=Gg, h=hg, E=Eg, b=bg, opts=kw, warm="prev")
            out[f"general_{k}_infeasible_{tag}"] = dict(H=H, q=q, G=Gg2, h=hg2, E=Eg, b=bg, opts=kw)
        out[f"general_batchedH_{tag}"] = dict(H=Hb, q=q, G=Gg, h=hg, E=Eg, b=bg, opts=dict(eliminate=False))
        # semidefinite H (rho > 0 in the torch path)
        Hs = H.clone()
        Hs[:, 0] = 0
        Hs[0, :] = 0
        out[f"general_psd_{tag}"] = dict(H=Hs, q=q, G=torch.cat([Gg, torch.eye(n, dtype=dt), -torch.eye(n, dtype=dt)]),
                                         h=torch.cat([hg, torch.ones(M, 2 * n, dtype=dt)], 1), opts=dict(eliminate=False))
        # eliminated: E on variables no inequality touches (sparse MPC-like)
        Ee = torch.cat([torch.randn(p, n, generator=g, dtype=torch.float64).to(dt), torch.eye(p, dtype=dt)], 1)
        He = _spd(n + p, g, 30.0, dt)
        Ge = torch.cat([torch.cat([torch.eye(n), -torch.eye(n)]).to(dt), torch.zeros(2 * n, p, dtype=dt)], 1)
        qe = (3 * torch.randn(M, n + p, generator=g, dtype=torch.float64)).to(dt)
        for kern in (False, True):
            k = "kernel" if kern else "torch"
            out[f"eliminated_{k}_{tag}"] = dict(H=He, q=qe, G=Ge, h=h, E=Ee, b=bg, opts=dict(kernel=kern))
        # no constraints / equality only
        out[f"unconstrained_{tag}"] = dict(H=H, q=q, opts={})
        out[f"equality_{tag}"] = dict(H=H, q=q, E=Eg, b=bg, opts=dict(eliminate=False))
    return out


NAMES = ("H", "q", "G", "h", "E", "b")


def _bits(x):
    """The tensor's bit pattern (so that NaN entries of failed members compare too)."""
    if x.is_floating_point():
        return x.contiguous().view(torch.int64 if x.dtype == torch.float64 else torch.int32)
    return x


def run_case(c):
    g = torch.Generator().manual_seed(7)
    ts = {k: c[k].clone().requires_grad_(True) for k in NAMES if c.get(k) is not None}
    opts = SolverOptions(**c["opts"])
    warm = None
    if c.get("warm") == "prev":
        with torch.no_grad():
            _, i0 = solve_qp(*(c.get(k) for k in NAMES), return_info=True, options=opts)
        warm = i0.active
    z, info = solve_qp(*(ts.get(k) for k in NAMES), warm_start=warm, return_info=True, options=opts)
    w = torch.randn(z.shape, generator=g, dtype=torch.float64).to(z.dtype)
    (w * torch.nan_to_num(z)).sum().backward()
    res = {"z": z.detach(), "status": info.status, "iters": info.iterations, "active": info.active,
           "lam": info.lam, "nu": info.nu, "pres": info.primal_residual, "dres": info.dual_residual}
    for k, t in ts.items():
        res["grad_" + k] = t.grad
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--save")
    g.add_argument("--compare")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    results = {name: run_case(c) for name, c in cases().items()}
    if a.save:
        torch.save(results, a.save)
        print(f"saved {len(results)} cases to {a.save}")
        return 0
    ref = torch.load(a.compare)
    bad = 0
    for name, r in results.items():
        diff = [k for k in ref[name] if not (k in r and (ref[name][k] is None) == (r[k] is None)
                                          and (ref[name][k] is None or torch.equal(_bits(ref[name][k]), _bits(r[k]))))]
        print(f"{name:32s} {'bitwise equal' if not diff else 'DIFFERS: ' + ', '.join(diff)}")
        bad += bool(diff)
    print(f"{len(results) - bad}/{len(results)} cases bitwise equal")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
