"""Spec values as report prose: every number or setting a REPORT section states about its setup
is rendered from the resolved spec it ran (never typed into a sentence), so the text cannot
drift from the specs."""

from __future__ import annotations

from collections.abc import Iterable


def num(x: float) -> str:
    """A spec number as written in prose (−1, 0.5, 1e-9, 1e6)."""
    s = f"{x:g}"
    if "e" in s:  # 1e-09 -> 1e-9, 1e+06 -> 1e6
        m, e = s.split("e")
        s = f"{m}e{int(e)}"
    return s.replace("-", "−")


def dist(d, unit: str = "") -> str:
    """A `config.types.Distribution` in words: `5 m/s`, `U[3, 6] m/s`, `N(0, 0.1)`."""
    u = f" {unit}" if unit else ""
    a = d.args
    if d.kind == "constant":
        return f"{num(a[0])}{u}"
    if d.kind == "uniform":
        return f"U[{num(a[0])}, {num(a[1])}]{u}"
    if d.kind == "loguniform":
        return f"logU[{num(a[0])}, {num(a[1])}]{u}"
    if d.kind == "normal":
        return f"N({num(a[0])}, {num(a[1])}²){u}"
    return "one of {" + ", ".join(num(v) for v in a) + "}" + u


def vector(v) -> str:
    """A scalar, a diagonal list or a matrix of a spec, compactly: `1`, `diag(1, 0.1)`."""
    if isinstance(v, (int, float)):
        return num(float(v))
    if v and isinstance(v[0], (list, tuple)):
        return "[" + "; ".join(", ".join(num(float(x)) for x in row) for row in v) + "]"
    return "diag(" + ", ".join(num(float(x)) for x in v) + ")"


def one_or_each(values: dict[str, object], fmt=str) -> str:
    """`10` when every spec has the same value, else `10 (di_h2), 12 (di_hinf)`."""
    vals = list(values.values())
    if all(v == vals[0] for v in vals):
        return fmt(vals[0])
    return ", ".join(f"{fmt(v)} ({k})" for k, v in values.items())


def grid(points: int, axes: int) -> str:
    """`3×3` for a grid of `points` per axis over `axes` randomized parameters."""
    return "×".join([str(points)] * max(axes, 1))


def threads() -> str:
    """The torch intra-op thread count the stages ran with, and where it comes from."""
    import torch

    n = torch.get_num_threads()
    return (f"Training and evaluation ran with {n} torch intra-op thread{'s' if n != 1 else ''} "
            "(the CLI's setting, E2EQP_THREADS or torch's default; no experiment changes it).")


def join(parts: Iterable[str]) -> str:
    return "\n\n".join(p for p in parts if p)
