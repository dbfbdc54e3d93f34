"""C99 text of constant data for `export --to c`: array literals, y (+)= A x as dense or CSR code,
the CSR rows of a constraint matrix."""

from __future__ import annotations

import numpy as np


def lit(v: float) -> str:
    return repr(float(v)) if float(v) != int(v) or abs(v) >= 1e15 else f"{float(v):.1f}"


def arr(name: str, v, ctype: str = "e2eqp_real") -> str:
    v = np.asarray(v).reshape(-1)
    if v.size == 0:
        return f"static const {ctype} {name}[1] = {{0}};\n"
    if ctype == "int":
        body = ", ".join(str(int(x)) for x in v)
    else:
        body = ", ".join(lit(x) for x in v)
    lines, line = [], ""
    for tok in body.split(", "):
        if len(line) + len(tok) > 110:
            lines.append(line)
            line = ""
        line += tok + ", "
    lines.append(line)
    return f"static const {ctype} {name}[{v.size}] = {{\n  " + "\n  ".join(lines).rstrip(", ") + "\n};\n"


def matvec(fname: str, A: np.ndarray, accumulate: bool) -> str:
    """`static void fname(const e2eqp_real *x, e2eqp_real *y)`: y (+)= A x, dense or CSR."""
    A = np.asarray(A, float)
    r, c = A.shape
    nnz = int(np.count_nonzero(A))
    op = "+=" if accumulate else "="
    if r == 0:
        return f"static void {fname}(const e2eqp_real *x, e2eqp_real *y) {{ (void)x; (void)y; }}\n"
    if nnz > 0.5 * r * c:
        return (arr(f"{fname}_A", A)
                + f"static void {fname}(const e2eqp_real *x, e2eqp_real *y) {{\n"
                f"  int i, j;\n  for (i = 0; i < {r}; ++i) {{\n    e2eqp_real s = 0;\n"
                f"    for (j = 0; j < {c}; ++j) s += {fname}_A[i * {c} + j] * x[j];\n"
                f"    y[i] {op} s;\n  }}\n}}\n")
    ptr, col, val = [0], [], []
    for i in range(r):
        nz = np.nonzero(A[i])[0]
        col += nz.tolist()
        val += A[i, nz].tolist()
        ptr.append(len(col))
    return (arr(f"{fname}_p", ptr, "int") + arr(f"{fname}_c", col, "int") + arr(f"{fname}_v", val)
            + f"static void {fname}(const e2eqp_real *x, e2eqp_real *y) {{\n"
            f"  int i, k;\n  for (i = 0; i < {r}; ++i) {{\n    e2eqp_real s = 0;\n"
            f"    for (k = {fname}_p[i]; k < {fname}_p[i + 1]; ++k) s += {fname}_v[k] * x[{fname}_c[k]];\n"
            f"    y[i] {op} s;\n  }}\n}}\n"
            )


def csr_rows(name: str, A: np.ndarray) -> str:
    """CSR arrays of the constraint rows (the solver reads single rows)."""
    ptr, col, val = [0], [], []
    for i in range(A.shape[0]):
        nz = np.nonzero(A[i])[0]
        col += nz.tolist()
        val += A[i, nz].tolist()
        ptr.append(len(col))
    return arr(f"{name}_p", ptr, "int") + arr(f"{name}_c", col, "int") + arr(f"{name}_v", val)
