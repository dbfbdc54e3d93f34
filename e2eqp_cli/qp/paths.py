"""The paths of `solve_qp`, one class each, and the choice between them.

Every path has the same explicit interface (static methods, typed state):

    detect(d, opts) -> structure | None      whether the batch `d` (a QPData) takes the path
    forward(d, structure, opts, warm) -> PathResult      z, λ, ν, active set, iterations, status,
                                                         residuals, and the path's own state
    adjoint(state, gz, active, lam) -> Adjoint           [u; v] = K_A⁻¹[gz; 0] on the final set

and a flag `fallback`: members whose status is not SOLVED are handed to `GeneralPath` (the
layer merges them, `QPInfo.fallback` says which). Tried in this order:

| path | module | takes | fallback |
|---|---|---|---|
| `SeparablePath` | `_separable` | diagonal H, bound-only shared G, no E: a clamp | no |
| `BoundKernelPath` | `_bounds_kernel` | bound-only shared G, shared PD H, CPU, kernels on | yes |
| `BoundTorchPath` | `_bounds` | bound-only shared G, PD H (shared or batched), any device | yes |
| `DualKernelPath` | `_dual` | shared PD H, G, E, CPU, kernels on: Goldfarb–Idnani | yes |
| `GeneralPath` | `_general` | anything: PDAS, interior point, polish | — |

The compiled paths' per-member work (forward, verification, adjoint) runs in numba batch drivers
(`_bound_batch`, `_dual_batch`, `_dual_adjoint`), split over `SolverOptions.threads` by
`_threads.run`: numba threads claim contiguous pieces of the batch one at a time (the same bits
for every split), launched so that torch's thread count stays as it was. float32 batches on the dual and general paths are solved in
float64 and rounded.

Before all of this, `_fast.solve` takes a CPU call with a shared positive-definite H and a shared
bound-only G whole (the `BoundKernelPath` kernel, or `SeparablePath`'s clamp compiled, for a
diagonal H), with its own autograd node and none of the machinery above; it hands anything else,
and any batch with a member its kernel does not verify, to this choice unchanged.
`_fast_dual.solve` then does the same for a batch this choice would give `DualKernelPath` (the
route's decisions memoized per value of H, G, E; the same kernel call, the same bits).

Before these, `layer.EliminatedPath` removes a shared full-rank E through untouched variables
and solves the reduced QP through the same choice (its adjoint is autograd through the
reduction, whose inner solve is one of the paths above).
"""

from __future__ import annotations

from e2eqp_cli.qp._bounds import BoundTorchPath
from e2eqp_cli.qp._bounds_kernel import BoundKernelPath
from e2eqp_cli.qp._checks import QPData
from e2eqp_cli.qp._dual import DualKernelPath
from e2eqp_cli.qp._general import GeneralPath
from e2eqp_cli.qp._separable import SeparablePath
from e2eqp_cli.qp.options import SolverOptions

PATHS = (SeparablePath, BoundKernelPath, BoundTorchPath, DualKernelPath, GeneralPath)


def choose(d: QPData, opts: SolverOptions):
    """(path class, its structure) for the batch `d`."""
    sep = SeparablePath.detect(d, opts)
    if sep is not None:
        return SeparablePath, sep
    bs = BoundTorchPath.detect(d, opts)
    if bs is not None:
        return (BoundKernelPath if BoundKernelPath.accepts(d, bs, opts) else BoundTorchPath), bs
    f = DualKernelPath.detect(d, opts)
    if f is not None:
        return DualKernelPath, f
    return GeneralPath, GeneralPath.detect(d, opts)


__all__ = ["PATHS", "choose", "SeparablePath", "BoundKernelPath", "BoundTorchPath", "DualKernelPath", "GeneralPath"]
