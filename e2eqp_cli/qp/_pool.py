"""A bounded cache of large numpy arrays that a call keeps for its backward and then frees.

The dual kernel keeps each member's final QR factors (Qs, Rs: (M, r, r) each, 1.6 MB at
B = 128 and 13 MB at B = 1024 for r = 40) until the autograd graph is freed. glibc hands freed
arrays of that size back to the kernel (mmap above its threshold, trimming at the top of the
heap), so the next call's fresh arrays are faulted in page by page: 700–1800 minor faults per
call on the spring-chain MPCs, ~3 µs each on this box (bench/page_faults.py; bench/RESULTS.md,
Round 16). `POOL.empty` hands back an array freed earlier instead, when one of that shape and
dtype is cached and nothing else refers to it; `POOL.recycle(owner, arrays)` caches the arrays
when `owner` (the state holding them) is collected. Arrays below `MIN_BYTES` (64 KiB) are left
to np.empty. At most `MAX_BYTES` are kept, the most
recently freed first (128 MB: four calls' factors at B = 1024 and n = 40, or 38 steps of a
B = 128 rollout's); E2EQP_ARRAY_POOL_MB sets that bound (0: no cache). What it changed is in
bench/RESULTS.md, Round 16: the faults of those arrays are gone, and the time they cost shows in
a few families and batches only (this box's spread between processes is larger than the rest).

An array is reused only when the cache holds the sole reference to it (sys.getrefcount), so a
view, a torch tensor made from it or a second owner keeps it out of reuse. The arrays come back
uninitialized, as from np.empty: the kernels write every entry they later read.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import weakref

import numpy as np

MAX_BYTES = int(float(os.environ.get("E2EQP_ARRAY_POOL_MB", "128")) * 2**20)
# smaller arrays are neither cached nor looked up: glibc keeps them in its heap (no faults), and a
# small batch's tiny arrays would otherwise fill the cache with hundreds of thousands of entries
MIN_BYTES = 64 * 1024
_SOLE = 3  # getrefcount of an array held only by the cache: the list, the loop name, the argument


class ArrayPool:
    """See the module docstring."""

    def __init__(self, max_bytes: int = MAX_BYTES, min_bytes: int = MIN_BYTES):
        self.max_bytes, self.min_bytes = max_bytes, min_bytes
        self._free: list[np.ndarray] = []  # oldest first
        self._bytes = 0  # their total size
        self._lock = threading.RLock()  # a finalizer may run (gc) while this thread holds it

    def _kept(self, nbytes: int) -> bool:
        return self.min_bytes <= nbytes <= self.max_bytes

    def empty(self, shape, dtype=np.float64) -> np.ndarray:
        """An uninitialized C-contiguous array of `shape` and `dtype`."""
        shape, dtype = tuple(shape), np.dtype(dtype)
        if not self._kept(dtype.itemsize * math.prod(shape)):
            return np.empty(shape, dtype)
        with self._lock:
            for i in range(len(self._free) - 1, -1, -1):
                a = self._free[i]
                if a.shape == shape and a.dtype == dtype:
                    sole = sys.getrefcount(a) == _SOLE
                    del self._free[i]  # taken, or still referenced elsewhere: never reused
                    self._bytes -= a.nbytes
                    if sole:
                        return a
        return np.empty(shape, dtype)

    def recycle(self, owner, arrays) -> None:
        """Cache `arrays` once `owner` has been collected (those of a size the cache keeps)."""
        kept = tuple(a for a in arrays if self._kept(a.nbytes))
        if kept:
            weakref.finalize(owner, self._give, kept).atexit = False  # nothing to cache at exit

    def _give(self, arrays) -> None:
        with self._lock:
            self._free.extend(arrays)
            self._bytes += sum(a.nbytes for a in arrays)
            while self._bytes > self.max_bytes:
                self._bytes -= self._free.pop(0).nbytes

    def holds(self, a: np.ndarray) -> bool:
        """Whether the array `a` itself is in the cache."""
        with self._lock:
            return any(x is a for x in self._free)

    def cached_bytes(self) -> int:
        with self._lock:
            return self._bytes


POOL = ArrayPool()
