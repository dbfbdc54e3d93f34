"""Write and read the exported policy as JSON or NPZ, and evaluate it in plain numpy.

JSON: ``{"meta": {...}, "arrays": {name: {"shape": [...], "data": [row-major floats]}}}``, ±inf
written as the strings "inf" / "-inf" (JSON has no infinity). NPZ: the same arrays, and `meta`
as a JSON string. Both hold exactly the float64 values (JSON floats are written with repr, which
round-trips).

`NumpyPolicy` evaluates a loaded export on its solve form (`project`, the algorithm of
`examples/read_policy.py`): what `check.json` reports for the json/npz targets.
`dual_active_set` solves the QP as trained (H, G, E) with Goldfarb–Idnani steps on exact KKT
solves (a second numpy solver, checked against Clarabel in the tests).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np


def _enc(a: np.ndarray) -> dict:
    flat = [("inf" if v > 0 else "-inf") if math.isinf(v) else float(v) for v in np.asarray(a, float).reshape(-1)]
    return {"shape": list(np.shape(a)), "data": flat}


def write_json(export: dict, path: Path) -> Path:
    doc = {"meta": export["meta"], "arrays": {k: _enc(v) for k, v in export["arrays"].items()}}
    Path(path).write_text(json.dumps(doc, indent=1) + "\n")
    return Path(path)


def write_npz(export: dict, path: Path) -> Path:
    np.savez(path, meta=np.array(json.dumps(export["meta"])), **export["arrays"])
    return Path(path)


def load(path: Path) -> dict:
    """{"meta", "arrays"} from a policy.json or policy.npz."""
    path = Path(path)
    if path.suffix == ".npz":
        with np.load(path) as f:
            return {"meta": json.loads(str(f["meta"])), "arrays": {k: f[k] for k in f.files if k != "meta"}}
    doc = json.loads(path.read_text())
    arrs = {k: np.asarray(v["data"], dtype=float).reshape(v["shape"]) for k, v in doc["arrays"].items()}
    return {"meta": doc["meta"], "arrays": arrs}


# ------------------------------------------------------------------------------ solver
SOLVED, MAX_ITER, INFEASIBLE = 0, 1, 2


def dual_active_set(H, q, G=None, h=None, E=None, b=None, *, Hinv=None, tol=1e-12, max_iter=None):
    """min ½zᵀHz + qᵀz s.t. Gz ≤ h, Ez = b (H positive definite), exactly.

    Goldfarb–Idnani: start at the equality-constrained minimizer, repeatedly take the most
    violated inequality p and raise its multiplier λ_p along the KKT direction of the current
    active set, dropping an active constraint whose multiplier reaches zero first (partial step),
    until p is satisfied with equality. Every step is an exact KKT solve. Returns (z, status, iters)."""
    n = q.shape[0]
    G = np.zeros((0, n)) if G is None else G
    h = np.zeros(0) if h is None else h
    E = np.zeros((0, n)) if E is None else E
    b = np.zeros(0) if b is None else b
    p_eq, m = E.shape[0], G.shape[0]
    Hinv = np.linalg.inv(H) if Hinv is None else Hinv
    max_iter = max_iter or 4 * (n + m) + 10
    act: list[int] = []

    def kkt(rhs_top, rhs_bot):
        N = np.vstack([E, G[act]]) if act else E
        k = N.shape[0]
        K = np.block([[H, N.T], [N, np.zeros((k, k))]])
        r = np.concatenate([rhs_top, rhs_bot])
        s = np.linalg.solve(K, r)
        s += np.linalg.solve(K, r - K @ s)  # one step of iterative refinement
        return s[:n], s[n:]

    z, mu = kkt(-q, b)
    scale = 1 + np.abs(h)
    it = 0
    while True:
        viol = G @ z - h if m else np.zeros(0)
        if act:
            viol[act] = -np.inf
        r = viol / scale[: viol.shape[0]]
        if m == 0 or r.max() <= tol:
            return z, SOLVED, it
        p = int(np.argmax(r))
        lam_p = 0.0
        gHg = G[p] @ Hinv @ G[p]
        while True:
            it += 1
            if it > max_iter:
                return z, MAX_ITER, it
            dz, dmu = kkt(-G[p], np.zeros(p_eq + len(act)))
            gpd = G[p] @ dz
            t2 = -(G[p] @ z - h[p]) / gpd if gpd < -1e-13 * gHg else math.inf
            t1, k1 = math.inf, -1
            for j in range(len(act)):
                if dmu[p_eq + j] < 0 and -mu[p_eq + j] / dmu[p_eq + j] < t1:
                    t1, k1 = -mu[p_eq + j] / dmu[p_eq + j], j
            t = min(t1, t2)
            if math.isinf(t):
                return z, INFEASIBLE, it
            z = z + t * dz
            mu = mu + t * dmu
            lam_p += t
            if t2 <= t1:
                act.append(p)
                mu = np.concatenate([mu, [lam_p]])
                break
            del act[k1]
            mu = np.delete(mu, p_eq + k1)


def project(w0, M, c, *, tol=1e-12, max_iter=None):
    """argmin |w − w0|² s.t. M w ≤ c (rows of M of unit norm): `dual_active_set` for H = I, as in
    `examples/read_policy.py` (the solve form), with a status instead of an exception; the answer
    is the exact projection onto the final active set. Returns (w, status, iterations)."""
    m = c.shape[0]
    w, act, lam = w0.copy(), [], np.zeros(0)
    max_iter = max_iter or 10 * m + 10
    it = 0
    while True:
        v = (M @ w - c) / (1 + np.abs(c))
        v[act] = -np.inf
        if m == 0 or v.max() <= tol:
            if not act:
                return w0.copy(), SOLVED, it
            Ma = M[act]
            return w0 - np.linalg.lstsq(Ma, Ma @ w0 - c[act], rcond=None)[0], SOLVED, it
        p, lp = int(np.argmax(v)), 0.0
        while True:
            it += 1
            if it > max_iter:
                return w, MAX_ITER, it
            r = np.linalg.lstsq(M[act].T, M[p], rcond=None)[0] if act else np.zeros(0)
            dw = M[act].T @ r - M[p]
            t2 = (c[p] - M[p] @ w) / (M[p] @ dw) if dw @ dw > 1e-24 else math.inf
            t1, j = min([(lam[i] / r[i], i) for i in range(len(act)) if r[i] > 0], default=(math.inf, -1))
            if math.isinf(t1) and math.isinf(t2):
                return w, INFEASIBLE, it
            t = min(t1, t2)
            w, lam, lp = w + t * dw, lam - t * r, lp + t
            if t2 <= t1:
                act, lam = act + [p], np.append(lam, lp)
                break
            del act[j]
            lam = np.delete(lam, j)


class NumpyPolicy:
    """An exported policy evaluated in numpy on its solve form (`project`): `policy(obs)`, and
    `init(meas)` / `step(meas)` for the controller with its estimator (measurement in, input out)."""

    def __init__(self, export: dict):
        self.meta, self.a = export["meta"], export["arrays"]
        self.kind = np.array(self.meta["features"]["kind"])
        self.idx = np.array(self.meta["features"]["index"], dtype=int)
        self.state = None

    def features(self, obs):
        v = obs[self.idx]
        return np.where(self.kind == "sin", np.sin(v), np.where(self.kind == "cos", np.cos(v), v))

    def solve(self, obs):
        """(w, status, iterations, φ) of the solve form at an observation."""
        a = self.a
        phi = self.features(np.asarray(obs, float))
        return (*project(a["w0"] + a["Fw"] @ phi, a["M"], a["c0"] + a["Fc"] @ phi), phi)

    def policy(self, obs):
        """(u, status): on a failed QP, u is the readout of z = 0 (as the torch rollout's fallback)."""
        a = self.a
        w, status, _, phi = self.solve(obs)
        if status != SOLVED:
            return a["u_fallback"].copy(), status
        return np.clip(a["R"] @ w + a["r0"] + a["Fr"] @ phi, a["lo"], a["hi"]), status

    def init(self, meas):
        self.state = self.a["S0"] @ np.asarray(meas, float) + self.a["s0"]

    def step(self, meas):
        """u_t from the measurement at t (the plant state when the run has no estimator, else y_t)."""
        a, y = self.a, np.asarray(meas, float)
        u, st = self.policy(a["Os"] @ self.state + a["Oy"] @ y)
        self.state = a["As"] @ self.state + a["Ay"] @ y + a["Au"] @ u + a["a"]
        return u, st
