"""Launching a numba parallel kernel without changing torch's thread count.

numba's OpenMP threading layer, started by the process's first parallel launch (compiled then,
or loaded from numba's cache), sets the process's OpenMP thread count, and torch's with it: a
1-thread session then ran its torch ops on 2 threads after one `SolverOptions(threads=2)` call.
Every compiled batch of the qp package (`_bounds_kernel`, `_dual`: forward and adjoint) goes
through `run`, which takes the serial kernel or the parallel one (the batch split into contiguous
chunks, at least 2 members each), and `launch` puts the count back after the first parallel launch.
"""

from __future__ import annotations

import torch

_STARTED = [False]  # whether a parallel kernel has run in this process


def launch(parallel, args, threads: int) -> None:
    """parallel(*args, threads), leaving torch.get_num_threads() as it was."""
    if _STARTED[0]:
        parallel(*args, threads)
        return
    nt = torch.get_num_threads()
    try:
        parallel(*args, threads)
        _STARTED[0] = True
    finally:
        torch.set_num_threads(nt)


def run(serial, parallel, args, threads: int, M: int) -> None:
    """serial(*args), or parallel(*args, threads) when there are `threads` > 1 chunks of at least
    2 members in the batch of `M`."""
    if threads <= 1 or M < 2 * threads:
        serial(*args)
    else:
        launch(parallel, args, threads)
