"""Run an `e2eqp export --to json|npz` policy with numpy alone: `python read_policy.py policy.json OBS...`

The solve form (the trained QP, with the change of variables the exporter made so that H = I):
    φ = features(obs)      φ_i = obs[j], sin obs[j] or cos obs[j]   (j = features.index[i])
    w = argmin |w - (w0 + Fw φ)|²  s.t.  M w ≤ c0 + Fc φ       (projection onto a polyhedron)
    u = clip(R w + r0 + Fr φ, lo, hi)
The estimator, a linear system from the measurement y to obs (sizes 0 when there is none):
    s = S0 y + s0 at the first measurement;  each step: obs = Os s + Oy y, then s ← As s + Ay y + Au u + a
"""
import json
import sys

import numpy as np


def load(path):
    if str(path).endswith(".npz"):
        f = np.load(path)
        return json.loads(str(f["meta"])), {k: f[k] for k in f.files if k != "meta"}
    doc = json.load(open(path))
    return doc["meta"], {k: np.asarray(v["data"], float).reshape(v["shape"]) for k, v in doc["arrays"].items()}


def project(w0, M, c, tol=1e-12):
    """argmin |w - w0|² s.t. M w ≤ c (rows of M of unit norm), exactly: the dual active-set method of
    Goldfarb and Idnani for H = I. Take the most violated constraint p and raise its multiplier
    until it holds, keeping the active ones tight and dropping one whose multiplier reaches 0."""
    w, act, lam = w0.copy(), [], np.zeros(0)
    for _ in range(10 * len(c) + 10):
        v = (M @ w - c) / (1 + np.abs(c))
        v[act] = -np.inf
        if len(c) == 0 or v.max() <= tol:  # done: the exact KKT point of the final active set
            Ma = M[act]
            return w0 - np.linalg.lstsq(Ma, Ma @ w0 - c[act], rcond=None)[0] if act else w0
        p, lp = int(np.argmax(v)), 0.0
        while True:
            r = np.linalg.lstsq(M[act].T, M[p], rcond=None)[0] if act else np.zeros(0)
            dw = M[act].T @ r - M[p]  # decreases m_p·w, keeps the active constraints tight
            t2 = (c[p] - M[p] @ w) / (M[p] @ dw) if dw @ dw > 1e-24 else np.inf  # p becomes tight
            t1, j = min([(lam[i] / r[i], i) for i in range(len(act)) if r[i] > 0], default=(np.inf, -1))
            if t1 == t2 == np.inf:
                raise RuntimeError("infeasible QP")
            t = min(t1, t2)
            w, lam, lp = w + t * dw, lam - t * r, lp + t
            if t2 <= t1:
                act, lam = act + [p], np.append(lam, lp)
                break
            del act[j]  # its multiplier reached 0 first
            lam = np.delete(lam, j)
    raise RuntimeError("QP: iteration limit reached")


class Policy:
    def __init__(self, path):
        self.meta, self.a = load(path)

    def __call__(self, obs):
        a, f = self.a, self.meta["features"]
        x, k = np.asarray(obs, float)[f["index"]], np.array(f["kind"])
        phi = np.where(k == "sin", np.sin(x), np.where(k == "cos", np.cos(x), x))
        w = project(a["w0"] + a["Fw"] @ phi, a["M"], a["c0"] + a["Fc"] @ phi)
        return np.clip(a["R"] @ w + a["r0"] + a["Fr"] @ phi, a["lo"], a["hi"])

    def init(self, y):  # the first measurement (the plant state when the run has no estimator)
        self.s = self.a["S0"] @ y + self.a["s0"]

    def step(self, y):  # u_t from the measurement y_t; then the estimator's update
        a = self.a
        u = self(a["Os"] @ self.s + a["Oy"] @ y)
        self.s = a["As"] @ self.s + a["Ay"] @ y + a["Au"] @ u + a["a"]
        return u


if __name__ == "__main__":
    print(Policy(sys.argv[1])([float(v) for v in sys.argv[2:]]))
