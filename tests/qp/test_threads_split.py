"""The split of a compiled batch over threads (`qp/_threads`): every piece is claimed exactly once
when threads race for them, and every split gives the serial kernel's bits."""

import threading

import numpy as np
import pytest
import torch

from e2eqp_cli.qp import SolverOptions, _threads, solve_qp
from e2eqp_cli.qp._kernel import HAVE_NUMBA

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the split kernels need numba")
f64 = torch.float64


def _claimer():
    import numba

    @numba.njit(nogil=True)
    def take(counter, owner, hits, n, me):
        c = _threads.claim(counter)
        while c < n:
            owner[c] = me
            hits[c] += 1
            c = _threads.claim(counter)

    return take


def test_racing_threads_claim_every_piece_exactly_once():
    take, n = _claimer(), 2_000_000
    counter, owner, hits = np.zeros(1, np.int64), np.full(n, -1, np.int64), np.zeros(n, np.int64)
    take(counter, owner, hits, 1, 0)  # compile before the race
    counter[0], owner[0], hits[0] = 0, -1, 0
    go = threading.Barrier(2)

    def worker(me):
        go.wait()
        take(counter, owner, hits, n, me)

    ts = [threading.Thread(target=worker, args=(i,)) for i in range(2)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert (hits == 1).all(), f"{int((hits != 1).sum())} pieces claimed twice or never"
    assert counter[0] >= n and set(np.unique(owner)) <= {0, 1}


def _problems(M):
    g = torch.Generator().manual_seed(3)
    n, m = 10, 16
    A = torch.randn(n, n, generator=g, dtype=f64)
    H = A @ A.T + n * torch.eye(n, dtype=f64)
    q = torch.randn(M, n, generator=g, dtype=f64)
    G = torch.randn(m, n, generator=g, dtype=f64)
    h = torch.rand(M, m, generator=g, dtype=f64)
    Gb = torch.cat([torch.eye(n), -torch.eye(n)]).to(f64)
    hb = torch.full((M, 2 * n), 0.2, dtype=f64)
    return {"dual-kernel": (H, q, G, h), "bounds-kernel": (H, q, Gb, hb)}


def _solve(H, q, G, h, threads):
    qx, hx = q.clone().requires_grad_(), h.clone().requires_grad_()
    z, info = solve_qp(H, qx, G, hx, options=SolverOptions(threads=threads), return_info=True)
    w = torch.linspace(-1, 1, z.numel(), dtype=f64).reshape(z.shape)
    (z * w).sum().backward()
    return info.path, (z.detach(), qx.grad, hx.grad, info.lam)


@pytest.mark.parametrize("path", ["dual-kernel", "bounds-kernel"])
def test_every_split_into_claimed_pieces_gives_the_serial_bits(path):
    # M = 97 (prime): 2, 3 and 5 threads cut it into 8, 12 and 20 pieces of uneven sizes; a piece
    # bound off by one leaves members unwritten (np.empty) or solved twice
    problem = _problems(97)[path]
    got_path, serial = _solve(*problem, 1)
    assert got_path == path
    for threads in (2, 3, 5):
        _, res = _solve(*problem, threads)
        assert all(torch.equal(a, b) for a, b in zip(serial, res)), threads



def test_no_member_loop_is_called_with_a_literal_integer():
    # A serial driver that passed its range start as a literal 0 had numba type the range and its
    # member loop with Literal[int](0): a second compile of the whole loop beside the split
    # driver's int64 one (measured: the Goldfarb–Idnani loop compiled twice, 28.6 s and 14.1 s, in
    # a first call). Drivers pass np.int64(0). (numba records a callee's signatures only when it
    # compiles it, not when the caller comes from the disk cache: so the rule is read off the source.)
    import ast
    from pathlib import Path

    import e2eqp_cli.qp

    found = []
    for path in sorted(Path(e2eqp_cli.qp.__file__).parent.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
            if name.endswith(("_range", "_members")) and any(
                    isinstance(a, ast.Constant) and type(a.value) is int for a in node.args):
                found.append(f"{path.name}:{node.lineno} {name}")
    assert not found, found
