"""numba's on-disk kernel cache, kept in step with the sources of every kernel module.

numba's cache (``cache=True``) keys a compiled function by the timestamp and size of its *own*
source file only. A batch driver that calls a compiled function of another module (every one
here calls `_kernel`, `_threads` or `_dual_scan`) keeps running the old machine code after only
that other module changed: an edit of `_kernel.forward_member` or of `_threads.claim` was
silently not in effect until the driver's own file changed (seen twice while developing).

`refresh(folder)` hashes the sources of the folder (every .py file: a compiled helper may come
through an alias that names no njit) and, when the hash differs from the stamp it left in
``__pycache__``, deletes that folder's cached kernels (``*.nbi``, ``*.nbc``) so that they recompile on first use, then writes
the new stamp. The qp package runs it once on import (this module is the first it imports) (a few hundred kB hashed, about a
millisecond). A fresh install has no cached kernels, so it changes nothing there; a read-only
install (numba then caches elsewhere, in its user-wide cache) is left alone.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

STAMP = "e2eqp-kernel-sources.sha256"


def sources_hash(folder: Path) -> str:
    """sha256 over the names and bytes of every .py file of the folder. (It took those that name
    njit; a module of helpers compiled through an alias, `_kernel.member`, names none, and an edit
    of `_dual_scan` or `_dual_cert` left the kernels that inline them stale.)"""
    h = hashlib.sha256()
    for p in sorted(folder.glob("*.py")):
        h.update(p.name.encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def refresh(folder: Path) -> bool:
    """Delete the folder's cached numba kernels if its kernel sources changed since the last
    call (or were never stamped); returns whether it deleted (or would have had) anything."""
    cache = folder / "__pycache__"
    try:
        digest = sources_hash(folder)
        stamp = cache / STAMP
        if stamp.exists() and stamp.read_text().strip() == digest:
            return False
        for f in list(cache.glob("*.nbi")) + list(cache.glob("*.nbc")):
            f.unlink(missing_ok=True)
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest + "\n")
        return True
    except OSError:  # a read-only install: numba uses its user-wide cache there
        return False


if __name__ == "e2eqp_cli.qp._numba_cache":  # imported as part of the package (not loaded from its file)
    refresh(Path(__file__).parent)
