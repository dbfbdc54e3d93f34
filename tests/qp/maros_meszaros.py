"""Loader of the small Maros–Mészáros problems in tests/assets/maros_meszaros/ (data, licence and
README travel with the repository)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import scipy.io
import torch

DATA = Path(__file__).resolve().parent.parent / "assets" / "maros_meszaros"


def reference_objectives() -> dict[str, float]:
    """The published optimal objectives, read from the README table."""
    out = {}
    for line in (DATA / "README.md").read_text().splitlines():
        m = re.match(r"\|\s*([A-Z0-9_]+)\s*\|\s*\d+\s*\|\s*\d+\s*\|\s*([-+0-9.eE]+)\s*\|", line)
        if m:
            out[m.group(1)] = float(m.group(2))
    return out


def load(name: str):
    """Return (H, q, G, h, E, b, r) as float64 tensors (batch of one), objective offset r."""
    mat = scipy.io.loadmat(DATA / f"{name}.mat")
    P = np.asarray(mat["P"].todense(), dtype=float)
    A = np.asarray(mat["A"].todense(), dtype=float)
    q = np.asarray(mat["q"], dtype=float).ravel()
    lo = np.asarray(mat["l"], dtype=float).ravel()
    up = np.asarray(mat["u"], dtype=float).ravel()
    r = float(np.asarray(mat["r"]).ravel()[0]) if "r" in mat else 0.0
    big = 1e19
    eq = (np.abs(up - lo) < 1e-10) & (np.abs(up) < big)
    has_u = (up < big) & ~eq
    has_l = (lo > -big) & ~eq
    G = np.vstack([A[has_u], -A[has_l]])
    h = np.concatenate([up[has_u], -lo[has_l]])
    E, b = A[eq], up[eq]
    t = lambda x: torch.as_tensor(x, dtype=torch.float64)
    return t(P), t(q)[None], t(G), t(h), t(E), t(b), r
