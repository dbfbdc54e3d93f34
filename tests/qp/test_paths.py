"""Every path of `solve_qp` (e2eqp_cli.qp.paths) reports itself in `info.path`, hands exactly its
unverified members to the general path (`info.fallback`), and agrees with the exact reference."""

import pytest
import torch
from reference import batch_reference

from e2eqp_cli.qp import PRIMAL_INFEASIBLE, SOLVED, SolverOptions, solve_qp
from e2eqp_cli.qp.paths import PATHS

f64 = torch.float64


def _data(M=6, n=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(n, n, generator=g, dtype=f64)
    H = A @ A.T / n + 0.5 * torch.eye(n, dtype=f64)
    q = 3 * torch.randn(M, n, generator=g, dtype=f64)
    I = torch.eye(n, dtype=f64)
    box = torch.cat([I, -I]), 0.2 + torch.rand(M, 2 * n, generator=g, dtype=f64)
    G = torch.randn(7, n, generator=g, dtype=f64)
    h = 0.3 + torch.rand(M, 7, generator=g, dtype=f64)
    return g, H, q, box, G, h


CASES = {
    "separable": lambda H, q, box, G, h: ((torch.diag(torch.diagonal(H)), q, *box), {}),
    "bounds-kernel": lambda H, q, box, G, h: ((H, q, *box), {}),
    "bounds-torch": lambda H, q, box, G, h: ((H, q, *box), dict(kernel=False)),
    "dual-kernel": lambda H, q, box, G, h: ((H, q, G, h), {}),
    "general-torch": lambda H, q, box, G, h: ((H, q, G, h), dict(kernel=False)),
}


@pytest.mark.parametrize("name", list(CASES))
def test_each_path_reports_itself_and_matches_the_reference(name):
    _, H, q, box, G, h = _data()
    args, kw = CASES[name](H, q, box, G, h)
    z, info = solve_qp(*args, return_info=True, options=SolverOptions(**kw))
    assert info.path == name and (info.status == SOLVED).all()
    fb = next(p for p in PATHS if p.name == name).fallback
    assert (info.fallback is not None) == fb and (not fb or not info.fallback.any())
    zr, _ = batch_reference(*args)
    assert float((z - zr).abs().max()) <= 1e-10 * (1 + float(zr.abs().max()))


@pytest.mark.parametrize("kernel", [True, False])
def test_an_empty_box_is_the_only_member_handed_to_the_general_path(kernel):
    _, H, q, (Gb, hb), _, _ = _data()
    hb = hb.clone()
    hb[2, 0] = -hb[2, 5] - 0.5  # z_0 ≤ h and −z_0 ≤ −h − 0.5: empty
    z, info = solve_qp(H, q, Gb, hb, return_info=True, options=SolverOptions(kernel=kernel))
    assert info.path == ("bounds-kernel" if kernel else "bounds-torch")
    assert info.fallback.tolist() == [i == 2 for i in range(6)]
    assert int(info.status[2]) == PRIMAL_INFEASIBLE and (info.status[[0, 1, 3, 4, 5]] == SOLVED).all()
    keep = [0, 1, 3, 4, 5]
    zr, _ = batch_reference(H, q[keep], Gb, hb[keep])
    assert float((z[keep] - zr).abs().max()) <= 1e-10 * (1 + float(zr.abs().max()))


def test_eliminated_path_names_the_inner_path():
    g, H, q, (Gb, hb), _, _ = _data(n=5)
    n, p = 5, 2
    Hf = torch.block_diag(H, torch.eye(p, dtype=f64) * 2.0)
    E = torch.cat([torch.randn(p, n, generator=g, dtype=f64), torch.eye(p, dtype=f64)], 1)
    Gf = torch.cat([Gb, torch.zeros(2 * n, p, dtype=f64)], 1)
    qf = torch.cat([q, torch.randn(6, p, generator=g, dtype=f64)], 1)
    b = 0.1 * torch.randn(6, p, generator=g, dtype=f64)
    z, info = solve_qp(Hf, qf, Gf, hb, E, b, return_info=True)
    assert info.path == "eliminated/bounds-kernel" and (info.status == SOLVED).all()
    zr, _ = batch_reference(Hf, qf, Gf, hb, E, b)
    assert float((z - zr).abs().max()) <= 1e-10 * (1 + float(zr.abs().max()))
