"""Random feasible test QPs with a prescribed number of active constraints."""

from __future__ import annotations

import torch

f64 = torch.float64


def random_qp(M, n, m, p, n_active, seed, shared=False, weakly=0, untouched=0):
    """A batch with strictly complementary solutions: n_active active rows of m (plus `weakly`
    rows with G_j z = h_j and λ_j = 0); the first `untouched` variables appear in no
    inequality row. Returns (H, q, G, h, E, b, z_star)."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=f64)
    Mb = 1 if shared else M
    A = r(Mb, n, n)
    H = A @ A.transpose(1, 2) / n + 0.1 * torch.eye(n, dtype=f64)
    G = r(Mb, m, n)
    G[..., :untouched] = 0.0
    E = r(Mb, p, n) if p else None
    if shared:
        H, G = H[0], G[0]
        E = E[0] if p else None
    z = r(M, n)
    order = torch.argsort(torch.rand(M, m, generator=g), 1)
    act = torch.zeros(M, m, dtype=torch.bool).scatter(1, order[:, :n_active], True)
    weak = torch.zeros(M, m, dtype=torch.bool).scatter(1, order[:, n_active:n_active + weakly], True)
    lam = (torch.rand(M, m, generator=g, dtype=f64) + 0.1) * act
    slack = (torch.rand(M, m, generator=g, dtype=f64) + 0.1) * ~(act | weak)
    Gz = z @ G.T if G.dim() == 2 else torch.einsum("mij,mj->mi", G, z)
    h = Gz + slack
    Hz = z @ H if H.dim() == 2 else torch.einsum("mij,mj->mi", H, z)
    Gl = lam @ G if G.dim() == 2 else torch.einsum("mij,mi->mj", G, lam)
    q = -Hz - Gl
    b = None
    if p:
        nu = r(M, p)
        q = q - (nu @ E if E.dim() == 2 else torch.einsum("mij,mi->mj", E, nu))
        b = z @ E.T if E.dim() == 2 else torch.einsum("mij,mj->mi", E, z)
    return H, q, G, h, E, b, z
