"""The answer `solve_qp` returns and the forward state its backward reads: a z changed in place
after the call raises torch's in-place error where the backward needs z (the gradients in H, G
and E), and leaves the gradients in q and h exact where it does not; the info's λ, ν and active
set are the caller's own copies, so changing them changes no gradient. On every route: the bound
fast entry (kernel and clamp), the fused dual entry, and the general route's torch paths
(a batched H: bounds and general rows; the latter also at 2 threads, through `_scope`'s node)."""

from __future__ import annotations

import gc

import pytest
import torch
from test_dual import _qp

from e2eqp_cli.qp import SolverOptions, _fast, _fast_dual, _general, layer, solve_qp

f64 = torch.float64
KERNEL = SolverOptions(kernel=True)


def _bounds(M=10, n=6, seed=0, diagonal=False, batched=False):
    """A shared PD H (diagonal: the clamp) with |z| ≤ 0.4 and q large enough that many bounds hold."""
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(n, n, generator=g, dtype=f64)
    H = torch.diag(1 + torch.rand(n, generator=g, dtype=f64)) if diagonal else X @ X.T / n + torch.eye(n, dtype=f64)
    if batched:
        H = H.expand(M, n, n).clone()
    G = torch.cat([torch.eye(n, dtype=f64), -torch.eye(n, dtype=f64)])
    h = 0.4 * torch.ones(M, 2 * n, dtype=f64)
    q = 2 * torch.randn(M, n, generator=g, dtype=f64)
    return H, q, G, h, None, None


CASES = {
    "bounds-kernel": lambda: _bounds(),
    "separable": lambda: _bounds(diagonal=True),
    "dual-kernel": lambda: _qp(8, seed=31),
    "bounds-torch": lambda: _bounds(batched=True),
    "general-torch": lambda: _batched_h(_qp(8, seed=32)),
    "general-torch, 2 threads": lambda: _batched_h(_qp(8, seed=32)),  # through `_scope`'s node
}
OPTIONS = {"general-torch, 2 threads": SolverOptions(kernel=True, threads=2)}
PATH = {"general-torch, 2 threads": "general-torch"}


def _batched_h(data):
    """The same QPs with H given per member: the torch path of the general route."""
    H, *rest = data
    return (H.expand(rest[0].shape[0], *H.shape).clone(), *rest)


def _run(data, want, change_z=None, change_info=None, options=KERNEL):
    """solve_qp on `data` with the arguments named in `want` needing a gradient; z and info
    changed in place before the backward of L = Σ wᵀz; (path, the gradients by name)."""
    names = ("H", "q", "G", "h", "E", "b")
    args = [x.clone().requires_grad_(k in want) if x is not None else None for k, x in zip(names, data)]
    z, info = solve_qp(*args, return_info=True, options=options)
    w = torch.linspace(-1, 1, z.numel(), dtype=f64).reshape(z.shape)
    loss = (z * w).sum()
    if change_z is not None:
        change_z(z)
    if change_info is not None:
        change_info(info)
    loss.backward()
    return info.path, {k: a.grad for k, a in zip(names, args) if a is not None and k in want}


@pytest.mark.parametrize("case", list(CASES))
def test_z_changed_in_place_raises_where_the_backward_reads_it(case):
    data, opts = CASES[case](), OPTIONS.get(case, KERNEL)
    path, _ = _run(data, {"q"}, options=opts)
    assert path == PATH.get(case, case)
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        _run(data, {"H", "q", "G"}, change_z=lambda z: z.mul_(2.0), options=opts)
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):  # through a view
        _run(data, {"G", "h"}, change_z=lambda z: z[:, :2].clamp_(-0.1, 0.1), options=opts)
    if data[4] is not None:  # E's gradient alone reads z too
        with pytest.raises(RuntimeError, match="modified by an inplace operation"):
            _run(data, {"E"}, change_z=lambda z: z.add_(1.0), options=opts)


@pytest.mark.parametrize("case", list(CASES))
def test_the_gradients_in_q_and_h_do_not_read_z(case):
    """q's and h's gradients are the adjoint's alone: a z changed in place leaves them exact.
    Checked against central differences of L through fresh solves."""
    data, opts = CASES[case](), OPTIONS.get(case, KERNEL)
    _, grads = _run(data, {"q", "h"}, change_z=lambda z: z.zero_(), options=opts)
    H, q, G, h, E, b = data
    eps = 1e-6
    for name, x, i, j in (("q", q, 1, 2), ("q", q, 3, 0), ("h", h, 0, 1), ("h", h, 2, 3)):
        def L(dx, x=x, i=i, j=j, name=name):
            y = x.clone()
            y[i, j] += dx
            a = {"q": q, "h": h, name: y}
            z = solve_qp(H, a["q"], G, a["h"], E, b, options=KERNEL)
            w = torch.linspace(-1, 1, z.numel(), dtype=f64).reshape(z.shape)
            return float((z * w).sum())
        fd = (L(eps) - L(-eps)) / (2 * eps)
        assert abs(float(grads[name][i, j]) - fd) <= 1e-6 * (1 + abs(fd)), (name, i, j)


@pytest.mark.parametrize("case", list(CASES))
def test_changing_the_info_changes_no_gradient(case):
    data, opts = CASES[case](), OPTIONS.get(case, KERNEL)
    want = {"H", "q", "G", "h"} | ({"E", "b"} if data[4] is not None else set())
    _, clean = _run(data, want, options=opts)

    def scramble(info):
        info.lam.fill_(7.0)
        info.nu.fill_(-3.0)
        info.active.logical_not_()

    _, changed = _run(data, want, change_info=scramble, options=opts)
    for k in want:
        assert torch.equal(clean[k], changed[k]), k
    assert any(float(clean[k].abs().max()) > 0 for k in ("G", "H"))  # the checks above compare numbers


@pytest.mark.parametrize("case", list(CASES))
def test_an_answer_without_a_graph_takes_an_in_place_change(case):
    """Under no_grad the answer is a plain tensor, not a view made in no_grad mode (which torch
    forbids to change in place once the change needs a gradient)."""
    data, opts = CASES[case](), OPTIONS.get(case, KERNEL)
    with torch.no_grad():
        z = solve_qp(*data, options=opts)
    p = torch.full_like(z, 0.5, requires_grad=True)
    z.mul_(p)
    (z * 2.0).sum().backward()
    with torch.no_grad():
        z0 = solve_qp(*data, options=opts)
    assert torch.equal(p.grad, 2.0 * z0)


def _states():
    return sum(1 for o in gc.get_objects() if isinstance(o, (layer._State, _fast._FastState, _fast_dual._DualState)))


@pytest.mark.parametrize("hook", ["save_on_cpu", "identity"])
@pytest.mark.parametrize("case", list(CASES))
def test_a_saved_tensor_hook_leaks_no_state(case, hook):
    """A saved-tensor hook that packs the saved z as itself (torch's save_on_cpu() on CPU does)
    must not tie the node to itself through z's grad_fn: a cycle gc cannot free, one solver state
    (with its factors) per call. The gradients under the hook are the plain ones."""
    data, opts = CASES[case](), OPTIONS.get(case, KERNEL)
    want = {"H", "q", "G"}

    def hooks():
        if hook == "identity":
            return torch.autograd.graph.saved_tensors_hooks(lambda x: x, lambda x: x)
        return torch.autograd.graph.save_on_cpu()

    _, plain = _run(data, want, options=opts)
    gc.collect()
    before = _states()
    with hooks():
        _, hooked = _run(data, want, options=opts)
        names = ("H", "q", "G", "h", "E", "b")
        args = [x.clone().requires_grad_(k in want) if x is not None else None for k, x in zip(names, data)]
        z = solve_qp(*args, options=opts)  # a graph that is dropped without a backward
    del z, args
    gc.collect()
    assert _states() == before
    for k in want:
        assert torch.equal(plain[k], hooked[k]), k


def test_the_general_route_does_not_write_the_callers_warm_start(monkeypatch):
    """PDAS hands back its first guess itself when every member settles at once; where a member
    then goes to the fallback, the route writes that member's row of the set. The guess must be
    a copy, or the caller's warm_start tensor changes under it. Forced here: member 0 reported
    unverified by a PDAS that returns its guess as the set."""
    H, q, G, h, E, b = _batched_h(_qp(6, seed=33))
    real = _general.pdas
    calls = []

    def settled_at_once(d, a0, *args, **kw):
        r = real(d, a0, *args, **kw)
        if calls:
            return r
        calls.append(1)
        ok = r.ok.clone()
        ok[0] = False
        return r._replace(active=a0, ok=ok)

    monkeypatch.setattr(_general, "pdas", settled_at_once)
    warm = torch.zeros(q.shape[0], G.shape[0], dtype=torch.bool)
    warm[0] = True  # wrong for member 0: the fallback's set differs from it
    before = warm.clone()
    z, info = solve_qp(H, q, G, h, E, b, warm_start=warm, return_info=True, options=KERNEL)
    assert calls and info.path == "general-torch"
    assert not torch.equal(info.active[0], before[0])  # the fallback did write member 0's row
    assert torch.equal(warm, before)
