"""Malformed calls raise ShapeError / ValueError naming the argument and the shapes."""

import pytest
import torch

from e2eqp_cli.errors import ShapeError
from e2eqp_cli.qp import solve_qp

f64 = torch.float64
H = torch.eye(5, dtype=f64)
q = torch.zeros(3, 5, dtype=f64)
G = torch.ones(2, 5, dtype=f64)
h = torch.ones(2, dtype=f64)


@pytest.mark.parametrize(
    "kwargs,exc,match",
    [
        (dict(q=torch.zeros(5, dtype=f64)), ShapeError, r"q: expected \(M, n\), got \(5,\)"),
        (dict(H=torch.eye(4, dtype=f64)), ShapeError, r"H: expected \(M, 5, 5\) or \(5, 5\) with M=3 \(from q\), got \(4, 4\)"),
        (dict(G=torch.ones(3, 4, dtype=f64)), ShapeError, r"G: expected \(M, m, 5\) or \(m, 5\), got \(3, 4\)"),
        (dict(G=torch.ones(4, 2, 5, dtype=f64)), ShapeError, r"G: expected \(M, m, 5\) or \(m, 5\) with M=3 \(from q\), got \(4, 2, 5\)"),
        (dict(h=torch.ones(3, dtype=f64)), ShapeError, r"h: expected \(M, 2\) or \(2,\) with M=3 \(from q\) and 2 rows of G, got \(3,\)"),
        (dict(h=None), ShapeError, r"G and h: give both or neither \(G is \(2, 5\), h is None\)"),
        (dict(E=torch.ones(1, 5, dtype=f64)), ShapeError, r"E and b: give both or neither \(E is \(1, 5\), b is None\)"),
        (dict(E=torch.ones(1, 5, dtype=f64), b=torch.ones(3, 2, dtype=f64)), ShapeError, r"b: expected \(M, 1\) or \(1,\) with M=3 \(from q\) and 1 rows of E, got \(3, 2\)"),
        (dict(E=torch.ones(1, 4, dtype=f64), b=torch.ones(1, dtype=f64)), ShapeError, r"E: expected \(M, p, 5\) or \(p, 5\), got \(1, 4\)"),
        (dict(H=torch.triu(torch.ones(5, 5, dtype=f64))), ValueError, r"H: expected a symmetric matrix, got max \|H - Hᵀ\| = 1"),
        (dict(q=torch.full((3, 5), float("nan"), dtype=f64)), ValueError, r"q: contains NaN or inf \(shape \(3, 5\)\)"),
        (dict(h=torch.tensor([1.0, float("inf")], dtype=f64)), ValueError, r"h: contains NaN or inf"),
        (dict(G=torch.ones(2, 5, dtype=torch.float32)), ShapeError, r"G: dtype torch.float32 does not match q's dtype torch.float64"),
        (dict(H=[[1.0]]), ShapeError, r"H: expected a torch.Tensor, got list"),
        (dict(q=torch.zeros(3, 5, dtype=torch.int64)), ShapeError, r"q: expected a float32 or float64 tensor, got torch.int64"),
        (dict(warm_start=torch.zeros(3, 3, dtype=torch.bool)), ShapeError, r"warm_start: expected \(M, m\) = \(3, 2\), got \(3, 3\)"),
        (dict(warm_start=torch.zeros(3, 2)), ShapeError, r"warm_start: expected a bool tensor of shape \(M, m\) = \(3, 2\)"),
        (dict(tol=0.0), ValueError, r"tol: expected a positive number, got 0.0"),
        (dict(max_iter=0), ValueError, r"max_iter: expected a positive int, got 0"),
    ],
)
def test_malformed_call_raises(kwargs, exc, match):
    args = dict(H=H, q=q, G=G, h=h)
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        solve_qp(args.pop("H"), args.pop("q"), **args)


@pytest.mark.parametrize("name", ["H", "q", "G", "h", "E", "b"])
@pytest.mark.parametrize("bound_rows", [True, False])
def test_a_sparse_input_raises_a_shape_error_naming_it(name, bound_rows):
    # bound rows take the fast bound entry first, general rows the fused dual entry: both decline
    # and the general route's validation names the argument (was: a torch or numpy traceback)
    Gx = torch.cat([torch.eye(5, dtype=f64), -torch.eye(5, dtype=f64)]) if bound_rows else torch.randn(
        4, 5, generator=torch.Generator().manual_seed(0), dtype=f64)
    args = dict(H=2 * H, q=torch.randn(3, 5, generator=torch.Generator().manual_seed(1), dtype=f64), G=Gx,
                h=torch.ones(Gx.shape[0], dtype=f64))
    if name in ("E", "b"):
        args.update(E=torch.ones(1, 5, dtype=f64), b=torch.zeros(1, dtype=f64))
    args[name] = args[name].to_sparse()
    with pytest.raises(ShapeError, match=rf"^{name}: expected a dense tensor, got layout torch.sparse_coo"):
        solve_qp(args.pop("H"), args.pop("q"), **args)


def test_shape_error_is_a_value_error():
    assert issubclass(ShapeError, ValueError)


@pytest.mark.parametrize("dt", [torch.float16, torch.bfloat16])
def test_half_precision_raises_the_documented_shape_error(dt):
    with pytest.raises(ShapeError, match=rf"q: expected a float32 or float64 tensor, got {dt}.*cast to float32"):
        solve_qp(H.to(dt), q.to(dt), G.to(dt), h.to(dt))


@pytest.mark.parametrize("with_e", [False, True])
def test_empty_batch_returns_empty_results(with_e):
    E, b = (torch.ones(1, 5, dtype=f64), torch.ones(0, 1, dtype=f64)) if with_e else (None, None)
    q0 = torch.zeros(0, 5, dtype=f64, requires_grad=True)
    z, info = solve_qp(H, q0, G, torch.ones(0, 2, dtype=f64), E, b, return_info=True)
    assert z.shape == (0, 5) and info.status.shape == (0,) and info.lam.shape == (0, 2)
    assert info.active.shape == (0, 2) and info.nu.shape == (0, 1 if with_e else 0)
    z.sum().backward()
    assert q0.grad.shape == (0, 5)


def test_solver_options_are_validated():
    from e2eqp_cli.qp import SolverOptions

    with pytest.raises(ValueError, match=r"max_iter: expected a positive int, got 0"):
        SolverOptions(max_iter=0)
    with pytest.raises(ValueError, match=r"dual_bound: expected true or false, got 1"):
        SolverOptions(dual_bound=1)
    with pytest.raises(TypeError, match=r"unknown option\(s\) fast; known: .*kernel"):
        SolverOptions().replace(fast=True)
    with pytest.raises(TypeError, match=r"options: expected a SolverOptions, got dict"):
        solve_qp(H, q, G, h, options={"tol": 1e-3})
