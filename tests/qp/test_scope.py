"""SolverOptions.threads on the torch ops of a call (`qp/_scope`): the elimination of a shared E
and its map back run at `threads` torch threads forward and backward, the gradients are those
of finite differences, and torch's own thread count is restored after every call, also one
that raises."""

from __future__ import annotations

import pytest
import torch
from reference import batch_reference

from e2eqp_cli.qp import SolverOptions, _eliminate, solve_qp

f64 = torch.float64


@pytest.fixture
def one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _eq_qp(M, seed=0):
    """z = (u ∈ R⁴, x ∈ R²): |u| ≤ 0.5, x = C u + b (E = [−C I], shared), a random PD H; the
    inequalities never touch x, so the call takes the eliminated path."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(6, 6, generator=g, dtype=f64)
    H = A @ A.T + torch.eye(6, dtype=f64)
    E = torch.cat([-torch.randn(2, 4, generator=g, dtype=f64), torch.eye(2, dtype=f64)], 1)
    G = torch.cat([torch.eye(4, dtype=f64), -torch.eye(4, dtype=f64)])
    G = torch.cat([G, torch.zeros(8, 2, dtype=f64)], 1)
    q = 2 * torch.randn(M, 6, generator=g, dtype=f64)
    h = torch.full((M, 8), 0.5, dtype=f64)
    b = torch.randn(M, 2, generator=g, dtype=f64)
    return H, q, G, h, E, b


def _grads(threads, data):
    H, q, G, h, E, b = data
    qq, hh, bb = (x.clone().requires_grad_() for x in (q, h, b))
    z, info = solve_qp(H, qq, G, hh, E, bb, return_info=True, options=SolverOptions(threads=threads))
    w = torch.linspace(-1, 1, z.numel(), dtype=f64).reshape(z.shape)
    (z * w).sum().backward()
    return info.path, z.detach(), qq.grad, hh.grad, bb.grad


def test_threads_reach_the_torch_ops_forward_and_backward(one_torch_thread, monkeypatch):
    seen = {"reduce": [], "backward": []}
    reduce = _eliminate.reduce

    def spy(*a):
        seen["reduce"].append(torch.get_num_threads())
        red = reduce(*a)
        if red is not None and red.q.requires_grad:
            red.q.register_hook(lambda g: seen["backward"].append(torch.get_num_threads()))
        return red

    monkeypatch.setattr(_eliminate, "reduce", spy)
    path, *_ = _grads(2, _eq_qp(16))
    assert path.startswith("eliminated/")
    assert seen == {"reduce": [2], "backward": [2]}
    assert torch.get_num_threads() == 1
    _grads(1, _eq_qp(16))
    assert seen == {"reduce": [2, 1], "backward": [2, 1]}


def test_two_threads_give_the_one_thread_answer_and_gradients(one_torch_thread):
    data = _eq_qp(33, seed=4)
    one, two = _grads(1, data), _grads(2, data)
    assert one[0] == two[0] and one[0].startswith("eliminated/")
    for a, b in zip(one[1:], two[1:]):
        assert float((a - b).abs().max()) <= 1e-12
    zr, _ = batch_reference(*data)  # the exact active-set reference
    assert float((two[1] - zr).abs().max()) <= 1e-10


def test_two_threads_gradients_against_finite_differences(one_torch_thread):
    H, q, G, h, E, b = _eq_qp(3, seed=7)
    opts = SolverOptions(threads=2)
    qq, hh, bb = (x.clone().requires_grad_() for x in (q, h, b))
    assert torch.autograd.gradcheck(lambda q_, h_, b_: solve_qp(H, q_, G, h_, E, b_, options=opts),
                                    (qq, hh, bb), eps=1e-6, atol=1e-6)
    assert torch.get_num_threads() == 1


def test_the_thread_count_is_restored_when_a_call_raises(one_torch_thread):
    H, q, G, h, E, b = _eq_qp(4)
    q = q.clone()
    q[1, 2] = float("nan")
    with pytest.raises(ValueError, match="q"):
        solve_qp(H, q.requires_grad_(), G, h, E, b, options=SolverOptions(threads=2))
    assert torch.get_num_threads() == 1
    with pytest.raises(ValueError, match="q"), torch.no_grad():
        solve_qp(H, q, G, h, E, b, options=SolverOptions(threads=2))
    assert torch.get_num_threads() == 1


def test_no_grad_call_at_two_threads(one_torch_thread):
    H, q, G, h, E, b = _eq_qp(12, seed=2)
    with torch.no_grad():
        z2 = solve_qp(H, q, G, h, E, b, options=SolverOptions(threads=2))
    assert torch.get_num_threads() == 1
    z1 = solve_qp(H, q, G, h, E, b, options=SolverOptions(threads=1))
    assert float((z1 - z2).abs().max()) <= 1e-12
    # the equality holds: x = C u + b
    assert float((z2 @ E.T - b).abs().max()) <= 1e-12


def test_a_second_backward_needs_retain_graph_as_in_torch(one_torch_thread):
    H, q, G, h, E, b = _eq_qp(5, seed=3)
    opts = SolverOptions(threads=2)
    qq = q.clone().requires_grad_()
    loss = solve_qp(H, qq, G, h, E, b, options=opts).sum()  # sum saves nothing: only our node can refuse
    loss.backward(retain_graph=True)
    g1 = qq.grad.clone()
    loss.backward()  # the graph was retained: the same gradient again, accumulated
    assert float((qq.grad - 2 * g1).abs().max()) <= 1e-12
    with pytest.raises(RuntimeError, match="solve_qp: backward through this call a second time"):
        loss.backward()  # the inner graph was freed by the last one, as torch frees its own


def test_nothing_reaching_z_gives_no_graph_as_unscoped(one_torch_thread):
    H, q, G, h, E, b = _eq_qp(0)  # an empty batch: z = q·0 does not depend on H
    HH = H.clone().requires_grad_()
    for threads in (1, 2):
        z = solve_qp(HH, q, G, h, E, b, options=SolverOptions(threads=threads))
        assert z.shape == (0, 6) and not z.requires_grad
