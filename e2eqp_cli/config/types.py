"""Small value types shared by the spec sections: distributions and matrices (torch-free)."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, PlainSerializer

DIST_KINDS = ("uniform", "normal", "choice", "loguniform")


class PathError(ValueError):
    """A validation error that knows the sub-path (below the validated model) it belongs to."""

    def __init__(self, path: tuple[str | int, ...], msg: str):
        super().__init__(msg)
        self.path = tuple(path)
        self.msg = msg


class Strict(BaseModel):
    """Base of every spec model: unknown keys are errors, never silently dropped, and types are
    strict (a string "5" or `true` is not a number; an integer is a float)."""

    model_config = ConfigDict(extra="forbid", validate_default=True, frozen=False, allow_inf_nan=False, strict=True)


class Distribution(BaseModel):
    """A scalar distribution: a constant, `{uniform: [lo, hi]}`, `{normal: [mean, std]}`,
    `{loguniform: [lo, hi]}` or `{choice: [a, b, ...]}`."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["constant", "uniform", "normal", "choice", "loguniform"]
    args: tuple[float, ...]

    @property
    def support(self) -> tuple[float, float]:
        """Bounds of the values the distribution can take (normal: mean ± 4 std)."""
        a = self.args
        if self.kind == "constant":
            return (a[0], a[0])
        if self.kind in ("uniform", "loguniform"):
            return (a[0], a[1])
        if self.kind == "normal":
            return (a[0] - 4 * a[1], a[0] + 4 * a[1])
        return (min(a), max(a))

    @property
    def center(self) -> float:
        a = self.args
        if self.kind in ("constant", "normal"):
            return a[0]
        if self.kind == "uniform":
            return 0.5 * (a[0] + a[1])
        if self.kind == "loguniform":
            return math.sqrt(a[0] * a[1])
        return a[0]

    def to_yaml(self) -> Any:
        if self.kind == "constant":
            return self.args[0]
        return {self.kind: list(self.args)}


def _parse_distribution(v: Any) -> Any:
    if isinstance(v, Distribution):
        return v
    if isinstance(v, bool):
        raise ValueError(f"expected a number or a distribution, got {v!r}")
    if isinstance(v, (int, float)):
        if not math.isfinite(v):
            raise ValueError(f"expected a finite number, got {v}")
        return Distribution(kind="constant", args=(float(v),))
    if isinstance(v, dict):
        if set(v) == {"kind", "args"}:
            return Distribution(**v)
        if len(v) != 1:
            raise ValueError(
                "a distribution is a number or one of {uniform: [lo, hi]}, {normal: [mean, std]}, "
                f"{{loguniform: [lo, hi]}}, {{choice: [a, b, ...]}}; got {v!r}"
            )
        (kind, args), = v.items()
        if kind not in DIST_KINDS:
            import difflib

            close = difflib.get_close_matches(str(kind), DIST_KINDS, n=1)
            hint = f" Did you mean `{close[0]}`?" if close else ""
            raise ValueError(f"unknown distribution `{kind}`; allowed: {', '.join(DIST_KINDS)}.{hint}")
        if not isinstance(args, (list, tuple)) or not all(
            isinstance(a, (int, float)) and not isinstance(a, bool) for a in args
        ):
            raise ValueError(f"{kind}: expected a list of numbers, got {args!r}")
        args = tuple(float(a) for a in args)
        if not all(math.isfinite(a) for a in args):
            raise ValueError(f"{kind}: values must be finite, got {list(args)}")
        if kind in ("uniform", "loguniform", "normal") and len(args) != 2:
            raise ValueError(f"{kind}: expected 2 numbers, got {len(args)}")
        if kind in ("uniform", "loguniform") and args[0] > args[1]:
            raise ValueError(f"{kind}: lo must be <= hi, got lo={args[0]:g} > hi={args[1]:g}")
        if kind == "loguniform" and args[0] <= 0:
            raise ValueError(f"loguniform: lo must be > 0, got {args[0]:g}")
        if kind == "normal" and args[1] < 0:
            raise ValueError(f"normal: std must be >= 0, got {args[1]:g}")
        if kind == "choice" and len(args) == 0:
            raise ValueError("choice: expected at least one value")
        return Distribution(kind=kind, args=args)
    raise ValueError(f"expected a number or a distribution such as {{uniform: [lo, hi]}}, got {v!r}")


Dist = Annotated[
    Distribution,
    BeforeValidator(_parse_distribution),
    PlainSerializer(lambda d: d.to_yaml(), return_type=Any),
]


def _parse_matrix(v: Any) -> Any:
    """A matrix is a scalar (× identity), a list (the diagonal) or a list of rows."""
    out = _parse_matrix_shape(v)
    flat = [out] if isinstance(out, float) else [a for r in out for a in (r if isinstance(r, list) else [r])]
    if not all(math.isfinite(a) for a in flat):
        raise ValueError("matrix entries must be finite (no nan/inf)")
    return out


def _parse_matrix_shape(v: Any) -> Any:
    if isinstance(v, bool):
        raise ValueError(f"expected a number, a list (diagonal) or a list of rows, got {v!r}")
    if isinstance(v, (int, float)):
        return float(v)
    if isinstance(v, (list, tuple)):
        if all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in v):
            return [float(a) for a in v]
        if all(isinstance(r, (list, tuple)) for r in v):
            widths = {len(r) for r in v}
            if len(widths) != 1:
                raise ValueError(f"rows have different lengths {sorted(widths)}")
            for r in v:
                if not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in r):
                    raise ValueError(f"expected numbers in every row, got {r!r}")
            return [[float(a) for a in r] for r in v]
    raise ValueError(f"expected a number, a list (diagonal) or a list of rows, got {v!r}")


Matrix = Annotated[float | list[float] | list[list[float]], BeforeValidator(_parse_matrix)]

PositiveInt = Annotated[int, Field(gt=0)]
NonNegInt = Annotated[int, Field(ge=0)]
