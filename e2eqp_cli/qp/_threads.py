"""Splitting a compiled batch over threads: pieces claimed one at a time, no fork–join.

Every compiled batch of the qp package (`_bounds_kernel`, `_dual`: forward and adjoint) goes
through `run`, which calls the serial kernel, or cuts the batch into `pieces(M, threads)`
contiguous pieces (`piece` gives their bounds) and lets the calling thread and `threads` − 1
worker threads (Python threads, asleep between calls; the kernels release the GIL) each take the
next unclaimed piece (`claim`, an atomic counter) until none is left. The call returns when every
claimed piece is done (`settled`); it never waits for a worker to start. A member is solved by
the same code whichever thread claims its piece, so the bits are the same for every thread count.

Why not numba's `parallel=True` (OpenMP), which the kernels used before (measured on this 2-vCPU
KVM machine, bench/thread_profile.py, bench/thread_noise.py, bench/qp_thread_scaling.py):
- numba's OpenMP layer binds to the libgomp torch loaded (one runtime for both), so its first
  launch set torch's thread count (a 1-thread session ran torch on 2 threads afterwards);
- a fork–join region ends only when every team thread has reached its barrier, and the thread
  that got there first spins on its core: with a third process busy on one core, a 2-thread solve
  of the double integrator at B = 128 took 30 ms instead of 1.5 ms at 1 thread;
- with one fixed half per thread, a core that lost speed for a while (a short job of another
  process, the host) held the whole region back.
Here a worker that is late finds the pieces taken and the caller has done them: on a busy machine
a 2-thread call costs about what a 1-thread call does.
"""

from __future__ import annotations

import os
import queue
import threading

import numpy as np

from e2eqp_cli.qp._kernel import HAVE_NUMBA, numba

# a late or slowed thread holds the call back by at most the piece it is on; more pieces cost
# more (DI MPC, B = 1024, forward kernel at 2 threads: 2.38 / 2.17 / 2.31 / 2.82 ms with 2 / 8 /
# 32 / 128 pieces, serial 3.9 ms; bench-lock, /tmp script in the round-5 note)
PIECES_PER_THREAD = 4


def pieces(M: int, threads: int) -> int:
    """How many pieces a batch of M members is cut into for `threads` threads."""
    return max(1, min(M, PIECES_PER_THREAD * threads))


def run(serial, in_pieces, args, threads: int, M: int) -> None:
    """serial(*args), or in_pieces(*args, counter, done, k) on the calling thread and
    `threads` − 1 workers when there are at least 2 members per thread in the batch of `M`.
    in_pieces claims piece c = claim(counter) while c < k, solves its members and marks it with
    claim(done)."""
    if threads <= 1 or M < 2 * threads:
        serial(*args)
        return
    k = pieces(M, threads)
    counter, done = np.zeros(1, np.int64), np.zeros(1, np.int64)
    job = _Job(in_pieces, (*args, counter, done, k), done, k)
    for _ in range(threads - 1):
        _POOL.submit(job)
    job.work()
    job.wait()


class _Job:
    """One split call: the kernel and its arguments, and the wait for the claimed pieces."""

    def __init__(self, fn, args, done, k):
        self.fn, self.args, self.done, self.k = fn, args, done, k
        self.cv = threading.Condition()
        self.error: BaseException | None = None

    def work(self):
        try:
            self.fn(*self.args)
        except BaseException as e:  # a worker's error is raised by the caller
            self.error = e
        with self.cv:
            self.cv.notify_all()

    def wait(self):
        with self.cv:
            while self.error is None and not settled(self.done, self.k):
                self.cv.wait(1.0)
        if self.error is not None:
            raise self.error


class _Pool:
    """Worker threads started on first use, one job at a time each; none after a fork."""

    def __init__(self):
        self.jobs: queue.SimpleQueue = queue.SimpleQueue()
        self.workers: list[threading.Thread] = []
        self.lock = threading.Lock()
        self.idle = 0

    def submit(self, job: _Job) -> None:
        with self.lock:
            if self.idle == 0:
                t = threading.Thread(target=self._loop, name="e2eqp-qp-worker", daemon=True)
                self.workers.append(t)
                self.idle += 1
                t.start()
            self.idle -= 1
        self.jobs.put(job)

    def _loop(self):
        while True:
            job = self.jobs.get()
            job.work()
            with self.lock:
                self.idle += 1

    def reset(self):
        self.__init__()


_POOL = _Pool()
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_POOL.reset)


def _fetch_add_py(a, v):
    c = int(a[0])
    a[0] = c + v
    return c


def _piece_py(c, M, k):
    """(first, end) members of piece c of the k pieces of a batch of M."""
    return (M * c) // k, (M * (c + 1)) // k


if HAVE_NUMBA:
    from numba.core import types
    from numba.extending import intrinsic

    @intrinsic
    def _fetch_add(typingctx, a, v):
        """a[0] += v as one atomic (sequentially consistent) read-modify-write; the value before."""
        if not (isinstance(a, types.Array) and a.dtype == types.int64 and isinstance(v, types.Integer)):
            return None

        def codegen(context, builder, sig, args):
            ary = context.make_array(sig.args[0])(context, builder, args[0])
            val = context.cast(builder, args[1], sig.args[1], types.int64)
            return builder.atomic_rmw("add", ary.data, val, "seq_cst")

        return types.int64(a, v), codegen

    _jit = numba.njit(cache=True, nogil=True, inline="always")

    @_jit
    def claim(counter):
        """counter[0] += 1, atomically; the value before (the next piece, or ≥ k: none left)."""
        return _fetch_add(counter, 1)

    @numba.njit(cache=True, nogil=True)
    def settled(done, k):
        """Whether all k pieces are marked done (an atomic read)."""
        return _fetch_add(done, 0) >= k

    piece = _jit(_piece_py)
else:  # pragma: no cover - the split kernels are not used without numba
    def claim(counter):
        return _fetch_add_py(counter, 1)

    def settled(done, k):
        return int(done[0]) >= k

    piece = _piece_py
