"""The torch ops of one `solve_qp` call on SolverOptions.threads threads, forward and backward.

The compiled kernels split a batch over `threads` numba threads (`_threads`), but the torch ops
around them (the elimination of a shared E and the map back, `layer.EliminatedPath`; the layer's
gradient formulas) ran on torch's own intra-op thread count, which a rollout sets to 1 when it
runs one process per core. On the sparse MPC at M = 1024 those ops are about half of the call
(bench/RESULTS.md "Round 11"), so `threads=2` gave 1.3× instead of ~1.9×.

`scoped(k, fn, tensors)` runs `fn(*tensors)` with torch at k threads and restores the count after;
when a gradient is wanted the call is one autograd node (`_Scoped`) whose forward builds fn's
graph on detached leaves and whose backward runs `torch.autograd.grad` through it, again at k
threads; that inner graph is freed by the backward unless the backward retains its graph, as
autograd frees its own (a second backward then raises, as torch's does). The ops are the same
ones, so only the thread count of the torch ops changes: their numbers are the same as with torch
at k threads globally (a matmul's split over threads can change its last bits: a call's numbers
are the same for the same `threads`, not across counts).
"""

from __future__ import annotations

import contextlib

import torch
from torch.autograd.function import once_differentiable


@contextlib.contextmanager
def torch_threads(k: int):
    """torch at k intra-op threads inside the block (unchanged when it already is)."""
    before = torch.get_num_threads()
    if before == k:
        yield
        return
    torch.set_num_threads(k)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def scoped(k: int, fn, tensors: tuple):
    """fn(*tensors) → (z, extra) with torch at k threads, forward and (when a tensor needs a
    gradient) backward; returns (z, extra). extra must not need a gradient (the info)."""
    if torch.is_grad_enabled() and any(isinstance(t, torch.Tensor) and t.requires_grad for t in tensors):
        box = {"fn": fn, "k": k}
        z = _Scoped.apply(box, *tensors)
        return z, box["extra"]
    with torch_threads(k):
        return fn(*tensors)


def _keep_graph() -> bool:
    """Whether the backward running now retains its graph (retain_graph=True, as gradcheck's
    repeated backward does): then the inner graph must survive too. torch's private query; where
    it is missing, the inner graph is kept (freed with the call's output instead)."""
    f = getattr(torch._C._autograd, "_get_current_graph_task_keep_graph", None)
    return True if f is None else bool(f())


class _Scoped(torch.autograd.Function):
    @staticmethod
    def forward(ctx, box, *tensors):
        leaves = tuple(t.detach().requires_grad_(t.requires_grad) if isinstance(t, torch.Tensor) else t
                       for t in tensors)
        with torch.enable_grad(), torch_threads(box["k"]):
            z, box["extra"] = box["fn"](*leaves)
        ctx.k, ctx.z, ctx.leaves = box["k"], z, leaves
        out = z.detach()
        if not z.requires_grad:  # nothing that needs a gradient reaches z (as unscoped: no graph)
            ctx.mark_non_differentiable(out)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, gz):
        if ctx.z is None:
            raise RuntimeError("solve_qp: backward through this call a second time, but its graph was "
                               "freed; pass retain_graph=True to the first backward")
        want = [i for i, t in enumerate(ctx.leaves) if isinstance(t, torch.Tensor) and t.requires_grad]
        out = [None] * len(ctx.leaves)
        if want:
            keep = _keep_graph()
            with torch_threads(ctx.k):
                gs = torch.autograd.grad(ctx.z, [ctx.leaves[i] for i in want], gz, retain_graph=keep,
                                         allow_unused=True)
            for i, g in zip(want, gs):
                out[i] = g
            if not keep:  # the inner graph is freed with the outer one, as autograd frees its own
                ctx.z = ctx.leaves = None
        return (None, *out)
