"""Validation and broadcasting of `solve_qp` arguments (malformed calls raise, they never solve)."""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import torch

from e2eqp_cli.errors import ShapeError


@dataclass
class QPData:
    """One batch of QPs ``min ½zᵀHz + qᵀz s.t. Gz ≤ h, Ez = b`` (a policy's `build` returns one;
    `validate` returns the checked one the solver works on).

    Shapes: H (n, n) or (M, n, n); q (M, n); G (m, n) or (M, m, n); h (m,) or (M, m);
    E (p, n) or (M, p, n); b (p,) or (M, p). Absent constraints are None. Shared (unbatched)
    matrices keep their 2-D shape; after `validate`, h and b are (M, ·).
    """

    H: torch.Tensor
    q: torch.Tensor
    G: torch.Tensor | None = None
    h: torch.Tensor | None = None
    E: torch.Tensor | None = None
    b: torch.Tensor | None = None

    def as_args(self) -> tuple:
        """(H, q, G, h, E, b), the positional arguments of `solve_qp`."""
        return (self.H, self.q, self.G, self.h, self.E, self.b)

    @property
    def M(self) -> int:
        return self.q.shape[0]

    @property
    def n(self) -> int:
        return self.q.shape[1]

    @property
    def m(self) -> int:
        return 0 if self.G is None else self.G.shape[-2]

    @property
    def p(self) -> int:
        return 0 if self.E is None else self.E.shape[-2]

    def subset(self, idx: torch.Tensor) -> QPData:
        """The members `idx` (a long tensor) of the batch; shared matrices stay shared."""

        def pick(x, batched_dim):
            if x is None:
                return None
            return x[idx] if x.dim() == batched_dim else x

        return QPData(pick(self.H, 3), self.q[idx], pick(self.G, 3), pick(self.h, 2),
                      pick(self.E, 3), pick(self.b, 2))


class _Memo:
    """What was derived from one tensor's values, reused while a call passes the same values.

    A hit is the same object, unmodified (a weak reference, so a freed tensor whose memory is
    reused is never mistaken for it, and its version counter, bumped by every in-place change),
    or, failing that, a tensor equal entrywise to a private copy of the values it was derived
    from (a policy that rebuilds the same H every step of a rollout). Holds only detached
    results: the autograd graph through the tensor is never cached. The solver's memos are all
    values_only (one torch.equal per call, far cheaper than what they save), so that a change
    that bypasses the version counter (through .data, as gradcheck perturbs) is never missed.
    """

    def __init__(self, values_only=False):
        # values_only: no identity shortcut, every call compares the values (for inputs that are
        # changed in place behind the version counter, e.g. through .data, as gradcheck does)
        self.values_only = values_only
        self.ref, self.version, self.value, self.copy = None, None, None, None

    def _remember(self, x):
        try:
            self.ref, self.version = weakref.ref(x), x._version
        except TypeError:
            self.ref = None

    def get(self, x, make):
        if (not self.values_only and self.ref is not None and self.ref() is x
                and self.version == x._version):
            return self.value
        xd = x.detach()
        c = self.copy
        if (c is not None and c.shape == xd.shape and c.dtype == xd.dtype and c.device == xd.device
                and torch.equal(c, xd)):
            self._remember(x)
            return self.value
        value = make(xd)
        self.value, self.copy = value, xd.clone()
        self._remember(x)
        return value


_H_CHECKED, _G_CHECKED = _Memo(values_only=True), _Memo(values_only=True)


def value_key(x):
    """(shape, dtype, bytes) of x's values, or None for None: a memo key compared on every call, so
    an in-place change (also through .data) is always seen, with no torch op on a hit (a torch op
    costs 20–50 µs when this box's caches are cold, a numpy method a few: bench/RESULTS.md, Round
    14). The fast entries' memos (`_fast`, `_fast_dual`) use it."""
    if x is None:
        return None
    xn = x.numpy(force=True)
    return xn.shape, xn.dtype.char, xn.tobytes()


def _shape(x: torch.Tensor) -> str:
    return str(tuple(x.shape))


def _check_dense(name: str, x: torch.Tensor) -> None:
    if x.layout != torch.strided:
        raise ShapeError(f"{name}: expected a dense tensor, got layout {x.layout} (convert it with .to_dense())")


def _check_tensor(name: str, x, ref: torch.Tensor) -> None:
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    _check_dense(name, x)
    if x.dtype != ref.dtype:
        raise ShapeError(f"{name}: dtype {x.dtype} does not match q's dtype {ref.dtype}")
    if x.device != ref.device:
        raise ShapeError(f"{name}: device {x.device} does not match q's device {ref.device}")


def _check_finite(name: str, x: torch.Tensor) -> None:
    # a finite sum means every entry is finite (a NaN or inf entry makes the sum NaN or inf);
    # a non-finite sum (an entry, or an overflow) takes the entrywise check
    if math.isfinite(float(x.detach().sum())):
        return
    if not bool(torch.isfinite(x).all()):
        from e2eqp_cli.errors import NonFiniteError

        raise NonFiniteError(f"{name}: contains NaN or inf (shape {_shape(x)})")


def _matrix(name: str, A, rows: str, M: int, n: int) -> torch.Tensor:
    """Check a constraint matrix: (r, n) or (M, r, n)."""
    ok = (A.dim() == 2 and A.shape[1] == n) or (A.dim() == 3 and A.shape[0] == M and A.shape[2] == n)
    if not ok:
        extra = f" with M={M} (from q)" if A.dim() == 3 and A.shape[2] == n else ""
        raise ShapeError(f"{name}: expected (M, {rows}, {n}) or ({rows}, {n}){extra}, got {_shape(A)}")
    return A


def _vector(name: str, v, mat: str, r: int, M: int) -> torch.Tensor:
    """Check a right-hand side: (M, r) or (r,); return it as (M, r)."""
    if v.dim() == 1 and v.shape[0] == r:
        return v.expand(M, r)
    if v.dim() == 2 and v.shape == (M, r):
        return v
    raise ShapeError(f"{name}: expected (M, {r}) or ({r},) with M={M} (from q) and {r} rows of {mat}, got {_shape(v)}")


def _check_h(H: torch.Tensor) -> bool:
    _check_finite("H", H)
    scale = H.abs().amax()
    asym = (H - H.transpose(-1, -2)).abs().amax()
    rtol = 1e-8 if H.dtype == torch.float64 else 1e-5
    if bool(asym > rtol * (1 + scale)):
        raise ValueError(f"H: expected a symmetric matrix, got max |H - Hᵀ| = {float(asym):.3g} (shape {_shape(H)})")
    return True


def validate(H, q, G, h, E, b, warm_start) -> QPData:
    """Check shapes, dtypes, symmetry and finiteness; broadcast h and b to (M, ·)."""
    if not isinstance(q, torch.Tensor):
        raise ShapeError(f"q: expected a torch.Tensor of shape (M, n), got {type(q).__name__}")
    if q.dim() != 2:
        raise ShapeError(f"q: expected (M, n), got {_shape(q)}")
    if q.dtype not in (torch.float32, torch.float64):
        raise ShapeError(f"q: expected a float32 or float64 tensor, got {q.dtype} "
                         "(float16 and bfloat16 are not supported: cast to float32)")
    _check_dense("q", q)
    M, n = q.shape
    if n == 0:
        raise ShapeError(f"q: expected (M, n) with n >= 1, got {_shape(q)}")
    _check_tensor("H", H, q)
    if not ((H.dim() == 2 and H.shape == (n, n)) or (H.dim() == 3 and H.shape == (M, n, n))):
        raise ShapeError(f"H: expected (M, {n}, {n}) or ({n}, {n}) with M={M} (from q), got {_shape(H)}")
    for name, x in (("G", G), ("h", h), ("E", E), ("b", b)):
        if x is not None:
            _check_tensor(name, x, q)
    if (G is None) != (h is None):
        raise ShapeError("G and h: give both or neither" + (f" (G is {_shape(G)}, h is None)" if h is None else f" (h is {_shape(h)}, G is None)"))
    if (E is None) != (b is None):
        raise ShapeError("E and b: give both or neither" + (f" (E is {_shape(E)}, b is None)" if b is None else f" (b is {_shape(b)}, E is None)"))
    if G is not None:
        _matrix("G", G, "m", M, n)
        h = _vector("h", h, "G", G.shape[-2], M)
        if G.shape[-2] == 0:
            G = h = None
    if E is not None:
        _matrix("E", E, "p", M, n)
        b = _vector("b", b, "E", E.shape[-2], M)
        if E.shape[-2] == 0:
            E = b = None
    # H and G are often the same tensors call after call (a rollout): their checks are memoized
    _H_CHECKED.get(H, _check_h)
    if G is not None:
        _G_CHECKED.get(G, lambda x: _check_finite("G", x))
    for name, x in (("q", q), ("h", h), ("E", E), ("b", b)):
        if x is not None:
            _check_finite(name, x)
    if warm_start is not None:
        m = 0 if G is None else G.shape[-2]
        if not isinstance(warm_start, torch.Tensor) or warm_start.dtype != torch.bool:
            raise ShapeError(f"warm_start: expected a bool tensor of shape (M, m) = ({M}, {m}) (an info.active), got "
                             f"{type(warm_start).__name__ if not isinstance(warm_start, torch.Tensor) else warm_start.dtype}")
        if warm_start.shape != (M, m):
            raise ShapeError(f"warm_start: expected (M, m) = ({M}, {m}), got {_shape(warm_start)}")
    return QPData(H, q, G, h, E, b)
