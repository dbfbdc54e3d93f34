"""Generic discrete-time LTI plant: x⁺ = A x + g·B u + Bw w, y = C x.

``g`` (``input_gain``, default 1) is the one randomizable parameter: it scales the input
matrix per rollout, the usual model of actuator-effectiveness uncertainty.
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import torch
from pydantic import Field, model_validator

from e2eqp_cli.plants.base import ParamValues, Plant, PlantParams, Tensor


class LTIMatrices(NamedTuple):
    """Nominal matrices of x⁺ = A x + B u + Bw w, y = C x (float64)."""

    A: Tensor
    B: Tensor
    Bw: Tensor
    C: Tensor

Matrix = list[list[float]]


def _check_matrix(name: str, M: Matrix, rows: int | None, cols: int | None, rows_what: str, cols_what: str):
    if rows is not None and len(M) != rows:
        raise ValueError(f"{name} has {len(M)} rows; expected {rows} ({rows_what})")
    lengths = {len(r) for r in M}
    if len(lengths) > 1:
        raise ValueError(f"{name} is ragged: its rows have {sorted(lengths)} entries; all rows must have the same length")
    ncols = lengths.pop() if lengths else 0
    if cols is not None and ncols != cols:
        raise ValueError(f"{name} has {ncols} columns; expected {cols} ({cols_what})")
    return ncols


class LTIParams(PlantParams):
    A: Matrix = Field(description="state matrix A (nx × nx), list of rows, dimensionless per control period")
    B: Matrix = Field(description="input matrix B (nx × nu), list of rows")
    Bw: Matrix | None = Field(None, description="disturbance matrix Bw (nx × nw), list of rows; none = no disturbance (nw = 0)")
    C: Matrix | None = Field(None, description="output matrix C (ny × nx), list of rows; none = identity (y = x)")
    dt: float = Field(gt=0, description="control period in s (> 0); labels time, the matrices are already discrete")
    input_gain: float = Field(1.0, gt=0, description="scale g of B (dimensionless, > 0), 1.0 nominal; randomizable")

    @model_validator(mode="after")
    def _shapes(self):
        if len(self.A) == 0:
            raise ValueError("A must be a non-empty square matrix, got []")
        nx = len(self.A)
        _check_matrix("A", self.A, nx, nx, "", "A must be square: nx = its number of rows")
        nu = _check_matrix("B", self.B, nx, None, "nx, the number of rows of A", "")
        if nu == 0:
            raise ValueError("B has 0 columns; expected nu >= 1 inputs")
        if self.Bw is not None:
            _check_matrix("Bw", self.Bw, nx, None, "nx, the number of rows of A", "")
        if self.C is not None:
            if len(self.C) == 0:
                raise ValueError("C has 0 rows; expected ny >= 1 outputs (or leave C out for y = x)")
            _check_matrix("C", self.C, None, nx, "", "nx, the number of rows of A")
        return self


class LTI(Plant):
    """x⁺ = A x + g B u + Bw w; y = C x. States x0..x{nx-1}, inputs u0.., disturbances w0.., outputs y0.."""

    name = "lti"
    Params = LTIParams
    randomizable: ClassVar[tuple[str, ...]] = ("input_gain",)

    def __init__(self, params=None):
        super().__init__(params)
        P = self.params
        self._A = torch.tensor(P.A, dtype=torch.float64)
        nx = self._A.shape[0]
        self._B = torch.tensor(P.B, dtype=torch.float64)
        self._Bw = torch.tensor(P.Bw, dtype=torch.float64).reshape(nx, -1) if P.Bw is not None else torch.zeros(nx, 0, dtype=torch.float64)
        self._C = torch.tensor(P.C, dtype=torch.float64) if P.C is not None else torch.eye(nx, dtype=torch.float64)
        self.state_names = tuple(f"x{i}" for i in range(nx))
        self.input_names = tuple(f"u{i}" for i in range(self._B.shape[1]))
        self.disturbance_names = tuple(f"w{i}" for i in range(self._Bw.shape[1]))
        self.output_names = tuple(f"y{i}" for i in range(self._C.shape[0]))

    @property
    def matrices(self) -> LTIMatrices:
        """Nominal (A, B, Bw, C), float64 (B at input_gain from params)."""
        return LTIMatrices(self._A, self.params.input_gain * self._B, self._Bw, self._C)

    def _step(self, x: Tensor, u: Tensor, w: Tensor, P: ParamValues) -> Tensor:
        A, B, Bw = (m.to(x) for m in (self._A, self._B, self._Bw))
        return x @ A.T + P["input_gain"][:, None] * (u @ B.T) + w @ Bw.T

    def output(self, x: Tensor) -> Tensor:
        self._check_x(x)
        return x @ self._C.to(x).T

    def operating_points(self):
        return {"origin": lambda: (torch.zeros(self.nx, dtype=torch.float64), torch.zeros(self.nu, dtype=torch.float64))}
