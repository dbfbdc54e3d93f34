"""The cache of the dual kernel's factor arrays (`qp/_pool.py`): an array is reused only when
nothing else refers to it, the cache stays within its bound, and the dual kernel's answers and
gradients do not depend on what a reused array held before."""

from __future__ import annotations

import gc
import weakref

import numpy as np
import pytest
import torch
from test_dual import _qp

from e2eqp_cli.qp import SolverOptions, _pool, solve_qp

f64 = torch.float64


class _Owner:
    pass


def test_an_array_is_reused_only_when_the_cache_holds_the_sole_reference():
    pool = _pool.ArrayPool(1 << 30, min_bytes=0)
    owner, a = _Owner(), np.empty((3, 4, 4))
    pool.recycle(owner, (a,))
    del owner
    gc.collect()
    assert pool.cached_bytes() == a.nbytes
    b = pool.empty((3, 4, 4))
    assert b is not a  # `a` is still referenced here: never handed out again
    assert pool.cached_bytes() == 0
    owner, c = _Owner(), np.empty((3, 4, 4))
    pool.recycle(owner, (c,))
    cid = id(c)
    del owner, c
    gc.collect()
    d = pool.empty((3, 4, 4))
    assert id(d) == cid and d.shape == (3, 4, 4) and d.dtype == np.float64
    assert pool.empty((3, 4, 4)) is not d  # taken: the cache is empty again
    assert pool.empty((2, 2), np.int64).dtype == np.int64  # no match: a fresh array


def test_the_cache_keeps_at_most_its_bound_newest_first_and_zero_turns_it_off():
    one = np.empty((4, 8, 8)).nbytes
    pool = _pool.ArrayPool(2 * one, min_bytes=0)
    ids = []
    for _ in range(3):
        owner, a = _Owner(), np.empty((4, 8, 8))
        ids.append(id(a))
        pool.recycle(owner, (a,))
        del owner, a
        gc.collect()
    assert pool.cached_bytes() == 2 * one  # the oldest of three was dropped
    off = _pool.ArrayPool(0)
    owner = _Owner()
    off.recycle(owner, (np.empty((4, 8, 8)),))
    del owner
    gc.collect()
    assert off.cached_bytes() == 0


def test_arrays_below_the_minimum_size_are_left_to_numpy():
    pool = _pool.ArrayPool(1 << 30, min_bytes=64 * 1024)
    small, big = np.empty(1024), np.empty(16 * 1024)  # 8 KiB, 128 KiB
    owner = _Owner()
    pool.recycle(owner, (small, big))
    del owner, small, big
    gc.collect()
    assert pool.cached_bytes() == 16 * 1024 * 8  # only the big one
    assert pool.empty((1024,)).shape == (1024,) and pool.cached_bytes() == 16 * 1024 * 8


def _solve_with_grads(H, q, G, h, E, b, w, threads):
    qx, hx, bx = q.clone().requires_grad_(), h.clone().requires_grad_(), b.clone().requires_grad_()
    opts = SolverOptions(kernel=True, threads=threads)
    z, info = solve_qp(H, qx, G, hx, E, bx, return_info=True, options=opts)
    (z * w).sum().backward()
    return info.path, z.detach(), info.lam, qx.grad, hx.grad, bx.grad


@pytest.mark.parametrize("threads", [1, 2])
def test_dual_kernel_answers_do_not_depend_on_what_a_reused_array_held(monkeypatch, threads):
    # every array the cache hands out is first filled with garbage (NaN, huge indices): the
    # kernel must write every entry it reads, as it must for np.empty's memory
    H, q, G, h, E, b = _qp(64, n=40, m=60, p=2, seed=5)  # Qs, Rs 0.7 MB each: cached
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(1), dtype=f64)
    clean = _solve_with_grads(H, q, G, h, E, b, w, threads)
    assert clean[0] == "dual-kernel"
    real = _pool.POOL.empty

    def poisoned(shape, dtype=np.float64):
        a = real(shape, dtype)
        a.fill(np.nan if np.dtype(dtype).kind == "f" else np.iinfo(np.int64).max // 3)
        return a

    monkeypatch.setattr(_pool.POOL, "empty", poisoned)
    for _ in range(2):  # the second call reuses the first one's arrays
        got = _solve_with_grads(H, q, G, h, E, b, w, threads)
        gc.collect()
        assert got[0] == "dual-kernel"
        for x, y in zip(clean[1:], got[1:]):
            assert torch.equal(x, y)


def test_a_dual_solve_returns_its_factors_to_the_cache_once_its_graph_is_freed(monkeypatch):
    handed = []  # weak references to every array the cache hands out, in order (a strong one
    real = _pool.POOL.empty  # here would keep it from being reused)

    def spy(shape, dtype=np.float64):
        a = real(shape, dtype)
        handed.append(weakref.ref(a))
        return a

    monkeypatch.setattr(_pool.POOL, "empty", spy)
    H, q, G, h, E, b = _qp(256, n=40, m=60, p=2, seed=6)  # every factor array ≥ the cache's minimum
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(2), dtype=f64)
    z, info = solve_qp(H, q.clone().requires_grad_(), G, h, E, b, return_info=True,
                       options=SolverOptions(kernel=True))
    first = handed[-3:]  # this call's Qs, Rs, acts (a first call also compiles on a 1-member probe)
    assert info.path == "dual-kernel" and [r().shape[0] for r in first] == [256, 256, 256]
    gc.collect()
    assert not any(_pool.POOL.holds(r()) for r in first)  # the graph holds them: not in the cache
    (z * w).sum().backward()
    del z, info
    gc.collect()
    assert all(r() is not None and _pool.POOL.holds(r()) for r in first)
    ids = [id(r()) for r in first]
    z2 = solve_qp(H, q.clone().requires_grad_(), G, h, E, b, options=SolverOptions(kernel=True))
    assert sorted(id(r()) for r in handed[-3:]) == sorted(ids)  # the next call took them back
    del z2
