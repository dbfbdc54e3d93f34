"""`SolverOptions`: every switch and limit of `solve_qp`, passed down as one value (no module globals)."""

from __future__ import annotations

import os
from dataclasses import dataclass, fields


def _kernel_default() -> bool:
    # E2EQP_KERNEL=torch switches the compiled kernels off for a whole process (read once per
    # SolverOptions() built without an explicit `kernel`)
    return os.environ.get("E2EQP_KERNEL", "numba").lower() != "torch"


@dataclass(frozen=True)
class SolverOptions:
    """Options of :func:`e2eqp_cli.qp.solve_qp` (defaults: the solver's tuned behaviour).

    Attributes:
        tol: relative tolerance on the KKT residuals every accepted answer satisfies
            (float32 uses at least 1e-5).
        max_iter: iteration limit of the interior-point fallback.
        active_set_iter: iteration limit of the torch primal–dual active-set method (cold start)
            before a member goes to the interior-point method.
        polish_iter: active-set iterations of the polish after the interior-point method.
        kernel: use the compiled CPU kernels (numba) where they apply: the bound-only path and
            the dual active-set path for a shared H (default: on unless E2EQP_KERNEL=torch).
        kernel_steps: the compiled kernels' limit on set solves (bound path) or add/drop steps
            (dual path) per member, after which the member goes to the torch path; None:
            3n + 20 (bound path, after `kernel_pdas_iter` PDAS iterations) and 3(m + p) + 20
            (dual path).
        kernel_pdas_iter: PDAS iterations of the bound kernel before its monotone primal
            active-set method.
        bounds_fast_path: take the bound-only fast path where G holds only variable bounds.
        dual_bound: on the compiled dual path, solve the dual as a bound QP in λ ≥ 0 with the
            bound kernel where it is one (at most n − p rows of full rank, `_dual_bound`); off:
            the Goldfarb–Idnani kernel for every batch.
        eliminate: eliminate a shared, full-rank E through untouched variables (`_eliminate`).
        fista_steps: accelerated projected-gradient steps of the torch bound path's cold start.
        warm_fista: on the torch bound path, a warm start seeds those steps (else it is tried
            as the first active set and FISTA runs from scratch when it fails).
        threads: threads the compiled kernels split the batch over (None: torch's thread count);
            past the fused entries (`_fast`, `_fast_dual`: compiled forward and adjoint, a few
            torch ops at torch's count after them), a count above torch's also runs the call's
            torch ops (the elimination of E, the map back, their backward) at that many threads, torch's own
            count restored after (`_scope`; torch keeps that count per Python thread, and a thread
            started during such a call starts at it).
    """

    tol: float = 1e-9
    max_iter: int = 50
    active_set_iter: int = 25
    polish_iter: int = 8
    kernel: bool | None = None
    kernel_steps: int | None = None
    kernel_pdas_iter: int = 10
    bounds_fast_path: bool = True
    dual_bound: bool = True
    eliminate: bool = True
    fista_steps: int = 20
    warm_fista: bool = True
    threads: int | None = None

    def __post_init__(self):
        if self.kernel is None:
            object.__setattr__(self, "kernel", _kernel_default())
        t = self.tol
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not t > 0:
            raise ValueError(f"tol: expected a positive number, got {t!r}")
        for name in ("max_iter", "active_set_iter", "polish_iter"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected a positive int, got {v!r}")
        for name in ("kernel_pdas_iter", "fista_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name}: expected an int >= 0, got {v!r}")
        for name in ("kernel_steps", "threads"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ValueError(f"{name}: expected a positive int or None, got {v!r}")
        for name in ("kernel", "bounds_fast_path", "dual_bound", "eliminate", "warm_fista"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected true or false, got {getattr(self, name)!r}")

    def replace(self, **kw) -> SolverOptions:
        """A copy with some fields changed (unknown names raise a TypeError listing the known ones)."""
        known = {f.name for f in fields(self)}
        bad = sorted(set(kw) - known)
        if bad:
            raise TypeError(f"SolverOptions: unknown option(s) {', '.join(bad)}; known: {', '.join(sorted(known))}")
        return SolverOptions(**{**{f.name: getattr(self, f.name) for f in fields(self)}, **kw})

    def thread_count(self) -> int:
        import torch

        return self.threads if self.threads is not None else torch.get_num_threads()
