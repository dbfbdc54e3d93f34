"""For the fused entries' tests (`qp/_fast.py`, `qp/_fast_dual.py`): make the general route raise,
take it instead of an entry, or ask whether an entry takes a call."""

from __future__ import annotations

from e2eqp_cli.qp import layer, solve_qp


def no_route(*a, **k):
    """A stand-in for `layer.validate`: the general route was taken."""
    raise AssertionError("the general route was taken")


def without(entry, *args, **kw):
    """solve_qp(*args, **kw) with the fused entry `entry` (a module with `solve`) declining."""
    orig = entry.solve
    entry.solve = lambda *a, **k: None
    try:
        return solve_qp(*args, **kw)
    finally:
        entry.solve = orig


def taken(*args, **kw) -> bool:
    """Whether a fused entry takes this call (the general route raises inside)."""
    orig = layer.validate
    layer.validate = no_route
    try:
        solve_qp(*args, **kw)
        return True
    except AssertionError:
        return False
    finally:
        layer.validate = orig
