"""What the machine gives two threads, measured beside the solver (bench/qp_thread_scaling.py).

Two numba kernels with no e2eqp code, split over numba threads the way the solver's kernels are
(contiguous pieces claimed one at a time, `e2eqp_cli.qp._threads`), each sized to last about as
long as the call they are paired with:

- `compute`: three dependent multiply-add chains per piece, in registers (no memory traffic);
- `member`: a stand-in for a bound member's step: per member of a batch of 1024, projected
  gradient steps z ← clip(z − 0.1 (H z + q_m), lo_m, hi_m) with a shared 20×20 H, reading the
  member's rows of q, lo, hi and writing its rows of z and λ.

Their 1-thread time over their 2-thread time, taken a few ms after the solver's pair, tells how
much of a speed-up below 2 comes from the machine in those seconds and how much from the solver.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from numba import njit, prange

from e2eqp_cli.qp._threads import claim, piece

PIECES = 8  # per call (the bound kernels' 4 per thread at 2 threads)


@njit(nogil=True, fastmath=True, cache=False)
def _chain(x, iters):
    a, b, c = x, 0.5 * x, 0.25 * x
    for _ in range(iters):
        a = a * 0.9999999 + b
        b = b * 0.9999998 + c
        c = c * 0.9999997 + a * 1e-9
    return a + b + c


@njit(nogil=True, fastmath=True, cache=False)
def _members(H, q, lo, hi, z, lam, steps, m0, m1, x, y):
    n = q.shape[1]
    for m in range(m0, m1):
        for j in range(n):
            x[j] = 0.0
        for _ in range(steps):
            for i in range(n):
                s = q[m, i]
                for j in range(n):
                    s += H[i, j] * x[j]
                y[i] = s
            for i in range(n):
                v = x[i] - 0.1 * y[i]
                x[i] = lo[m, i] if v < lo[m, i] else (hi[m, i] if v > hi[m, i] else v)
        for i in range(n):
            z[m, i] = x[i]
            lam[m, i], lam[m, n + i] = max(0.0, y[i]), max(0.0, -y[i])


@njit(parallel=True, nogil=True, fastmath=True, cache=False)
def _run(kind, threads, work, H, q, lo, hi, z, lam, out):
    counter = np.zeros(1, np.int64)
    for _ in prange(threads):
        x, y = np.empty(q.shape[1]), np.empty(q.shape[1])
        c = claim(counter)
        while c < PIECES:
            if kind == 0:
                out[c] = _chain(1.0 + c, work)
            else:
                m0, m1 = piece(c, q.shape[0], PIECES)
                _members(H, q, lo, hi, z, lam, work, m0, m1, x, y)
            c = claim(counter)


class Reference:
    """The two kernels on fixed data; `pair(kind)` gives one 1-thread / 2-thread speed-up."""

    KINDS = ("compute", "member")

    def __init__(self, seconds: float, M: int = 1024, n: int = 20):
        g = np.random.default_rng(0)
        A = g.standard_normal((n, n))
        self.H = A @ A.T / n + np.eye(n)
        self.q = g.standard_normal((M, n))
        self.lo, self.hi = -np.ones((M, n)), np.ones((M, n))
        self.z, self.lam, self.out = np.empty((M, n)), np.empty((M, 2 * n)), np.empty(PIECES)
        self.work, nt = [1000, 1], torch.get_num_threads()
        for k in range(2):  # compile, then size each kernel to about `seconds` at 1 thread
            self._once(k, 2)
            t = min(self._once(k, 1) for _ in range(3))
            self.work[k] = max(1, int(self.work[k] * seconds / t))
        torch.set_num_threads(nt)  # numba's first launch sets OpenMP's count (`_threads.launch`)

    def _once(self, kind, threads):
        t = time.perf_counter()
        _run(kind, threads, self.work[kind], self.H, self.q, self.lo, self.hi, self.z, self.lam, self.out)
        return time.perf_counter() - t

    def pair(self, kind: int) -> float:
        return self._once(kind, 1) / self._once(kind, 2)
