"""External correctness set: the small Maros–Mészáros problems against the published optima."""

import pytest
import torch
from maros_meszaros import DATA, load, reference_objectives

from e2eqp_cli.qp import SOLVED, solve_qp

REF = reference_objectives()


def test_all_problems_listed():
    assert len(REF) == 34
    assert all((DATA / f"{k}.mat").exists() for k in REF)


@pytest.mark.parametrize("name", sorted(REF))
def test_objective_matches_published_optimum(name):
    H, q, G, h, E, b, r = load(name)
    G, h = (G, h) if G.shape[0] else (None, None)
    E, b = (E, b) if E.shape[0] else (None, None)
    z, info = solve_qp(H, q, G, h, E, b, max_iter=100, return_info=True)
    assert int(info.status) == SOLVED
    assert float(info.primal_residual) <= 1e-9 and float(info.dual_residual) <= 1e-9
    x = z[0]
    obj = float(0.5 * x @ H @ x + q[0] @ x) + r
    ref = REF[name]
    if name in ("HS268", "S268"):
        # The published 5.73e-7 is BPMPD's inexact value; the optimum is 0, attained at
        # x = (1, 2, -1, 3, -4) (the objective is a sum of squares plus r = 14463).
        xs = torch.tensor([1.0, 2.0, -1.0, 3.0, -4.0], dtype=torch.float64)
        known = float(0.5 * xs @ H @ xs + q[0] @ xs) + r
        assert abs(known) <= 1e-8
        assert abs(obj - known) <= 1e-7
        assert abs(obj - ref) <= 1e-6
    elif abs(ref) < 1e-6:
        assert abs(obj - ref) <= 1e-7
    else:
        assert abs(obj - ref) <= 1e-6 * abs(ref)
