"""Splitting a compiled batch over numba threads: contiguous pieces, claimed one at a time.

Every compiled batch of the qp package (`_bounds_kernel`, `_dual`: forward and adjoint) goes
through `run` (or, where the serial kernel returns its own outputs, `serial` and `launch`: `_fast`), which calls the serial kernel or the parallel one (numba `parallel=True`, one
prange iteration per thread). The parallel kernels cut the batch into `pieces(M, threads)`
contiguous pieces (`piece` gives their bounds) and every thread takes the next unclaimed piece
(`claim`, an atomic counter) until none is left, instead of one fixed half per thread: a thread
whose core is slowed for a while (a short job of another process, the host) holds the call back
by at most the piece it is on. A member is solved by the same code whichever thread claims its
piece, so the bits are the same for every thread count.

numba's OpenMP threading layer binds to the libgomp torch loaded (numba's own libgomp is loaded
too, but its calls resolve to torch's: one runtime, one thread pool for both), and its first
launch calls omp_set_num_threads: a 1-thread session then ran its torch ops on 2 threads after
one `SolverOptions(threads=2)` call. `launch` puts the count back after the first parallel launch.

A serial driver passes its range start as np.int64(0), never a literal 0: numba types a literal
argument as Literal[int](0) and compiled the whole range and member loop a second time beside the
split driver's int64 one (the Goldfarb–Idnani loop: 28.6 s and 14.1 s of a first call;
`tests/qp/test_threads_split.py` reads the rule off the source). The literal had one merit: a
loop from a known 0 indexes without numba's negative-index wraparound. Every member loop now
counts its index as np.uint64 instead (`for m in range(np.uint64(m0), np.uint64(m1))`), which
drops the wraparound for the split drivers too: the Goldfarb–Idnani loop at (n, m) = (2, 4) 471 →
364 ns a member against an int64 index (the literal's speed), the bound loop as fast as with the
literal.

What was measured, and why this is still OpenMP (bench/thread_profile.py, bench/thread_noise.py,
bench/qp_thread_scaling.py, under bench-lock):
- on a quiet machine the time outside the kernels does not grow at 2 threads (no sign of spinning
  OpenMP workers slowing the torch ops in between), and a 2-thread solve is as fast as two
  processes solving half the batch each at the same moment: the 1.0–1.9× swings of the dual
  families come from the machine (two busy vCPUs slowing each other, up to 1.7× for seconds;
  other processes taking a core while a benchmark holds bench-lock);
- Python worker threads over the serial kernels (tried: no fork–join, robust when another process
  holds a core) lost on the double integrator (1.49× against 2.15×): the parallel kernels run a
  member faster than the serial ones, even on one thread (3.42 against 4.10 ms at B = 1024).
"""

from __future__ import annotations

import torch

from e2eqp_cli.qp._kernel import _FAST, HAVE_NUMBA, numba

prange = numba.prange if HAVE_NUMBA else range


def njit(f):
    """A compiled batch driver or helper of the qp kernels (cached, GIL released, `_kernel._FAST`).

    With reference counting: a driver allocates its scratch here, then hands it to a member loop
    compiled by `_kernel._njit` (none): in a counted function every call that passes arrays and
    every row view makes atomic increfs and decrefs, which took 37 % of a member's time at n = 5
    (perf, the bound kernel; the loop split out made that kernel 1.8x faster at n = 5 to 20)."""
    return numba.njit(cache=True, nogil=True, fastmath=_FAST, error_model="numpy")(f) if HAVE_NUMBA else f


def pjit(f):
    """`njit` with parallel=True: a driver whose prange loop `run` launches over the threads."""
    return (numba.njit(cache=True, nogil=True, fastmath=_FAST, error_model="numpy", parallel=True)(f)
            if HAVE_NUMBA else f)

_STARTED = [False]  # whether a parallel kernel has run in this process
# more pieces cost more (measured with the worker threads tried before, DI MPC, B = 1024, forward
# kernel at 2 threads: 2.38 / 2.17 / 2.31 / 2.82 ms with 2 / 8 / 32 / 128 pieces)
PIECES_PER_THREAD = 4
# a dual kernel's member is 10–100× a bound member's, and its cost varies more from member to
# member: more pieces leave less of a tail to one thread (random QP, B = 1024, solve at 2 threads:
# 1.77x with 8 pieces, 1.80x with 32; its adjoint 1.72x, 1.90x; spring chain, soft: 1.91x, 2.10x
# and 1.61x, 1.70x; bench/RESULTS.md, Round 15)
DUAL_PIECES_PER_THREAD = 16


def pieces(M: int, threads: int, per_thread: int = PIECES_PER_THREAD) -> int:
    """How many pieces a batch of M members is cut into for `threads` threads."""
    return max(1, min(M, per_thread * threads))


def launch(parallel, args, threads: int, M: int, per_thread: int = PIECES_PER_THREAD):
    """parallel(*args, threads, pieces(M, threads, per_thread)) (its result), leaving
    torch.get_num_threads() as it was."""
    k = pieces(M, threads, per_thread)
    if _STARTED[0]:
        return parallel(*args, threads, k)
    nt = torch.get_num_threads()
    try:
        out = parallel(*args, threads, k)
        _STARTED[0] = True
    finally:
        torch.set_num_threads(nt)
    return out


def serial(threads: int, M: int) -> bool:
    """Whether a batch of M members on `threads` threads runs the serial kernel (`run`)."""
    return threads <= 1 or M < 2 * threads


def run(one, parallel, args, threads: int, M: int, per_thread: int = PIECES_PER_THREAD) -> None:
    """one(*args), the serial kernel, or parallel(*args, threads, k) when there are `threads` > 1
    threads and at least 2 members per thread in the batch of `M`."""
    if serial(threads, M):
        one(*args)
    else:
        launch(parallel, args, threads, M, per_thread)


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

    piece = _jit(_piece_py)
else:  # pragma: no cover - the parallel kernels are not used without numba
    def claim(counter):
        return _fetch_add_py(counter, 1)

    piece = _piece_py
