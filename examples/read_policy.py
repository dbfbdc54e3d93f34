"""Run an `e2eqp export --to json|npz` policy with numpy alone (no e2eqp, no torch).

    python read_policy.py policy.json 0.1 0.0 ...      # u for one observation

    φ = features(obs);  z = argmin ½zᵀHz + qᵀz s.t. Gz ≤ h, Ez = b  with q, h, b = v0 + F φ;
    u = clip(C z + d (+ Fd φ), lo, hi);  `Policy.init(meas)` / `Policy.step(meas)`: with the estimator.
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


def qp(H, q, G, h, E, b, tol=1e-12):
    """Dual active-set method (Goldfarb–Idnani) on exact KKT solves; H positive definite."""
    n, act = len(q), []

    def kkt(top, bot):
        N = np.vstack([E, G[act]])
        K, r = np.block([[H, N.T], [N, np.zeros((len(N), len(N)))]]), np.concatenate([top, bot])
        s = np.linalg.solve(K, r)
        s += np.linalg.solve(K, r - K @ s)  # one step of iterative refinement
        return s[:n], s[n:]

    z, mu = kkt(-q, b)
    for _ in range(4 * (n + len(h)) + 10):
        v = (G @ z - h) / (1 + np.abs(h))
        v[act] = -np.inf
        if len(v) == 0 or v.max() <= tol:
            return z
        p, lam = int(np.argmax(v)), 0.0
        gHg = G[p] @ np.linalg.solve(H, G[p])
        while True:  # raise λ_p; drop an active constraint whose multiplier reaches 0 first
            dz, dmu = kkt(-G[p], np.zeros(len(mu)))
            gd = G[p] @ dz
            t2 = (h[p] - G[p] @ z) / gd if gd < -1e-13 * gHg else np.inf
            blk = [(-mu[len(b) + j] / dmu[len(b) + j], j) for j in range(len(act)) if dmu[len(b) + j] < 0]
            t1, j1 = min(blk) if blk else (np.inf, -1)
            if min(t1, t2) == np.inf:
                raise RuntimeError("infeasible QP")
            t = min(t1, t2)
            z, mu, lam = z + t * dz, mu + t * dmu, lam + t
            if t2 <= t1:
                act, mu = act + [p], np.append(mu, lam)
                break
            del act[j1]
            mu = np.delete(mu, len(b) + j1)
    raise RuntimeError("QP: iteration limit reached")


class Policy:
    def __init__(self, path):
        self.meta, self.a = load(path)
        n = self.a["H"].shape[0]
        self.G, self.E = self.a.get("G", np.zeros((0, n))), self.a.get("E", np.zeros((0, n)))

    def __call__(self, obs):
        a, f = self.a, self.meta["features"]
        x, k = np.asarray(obs, float)[f["index"]], np.array(f["kind"])
        phi = np.where(k == "sin", np.sin(x), np.where(k == "cos", np.cos(x), x))
        h = a["h0"] + a["Fh"] @ phi if "G" in a else np.zeros(0)
        b = a["b0"] + a["Fb"] @ phi if "E" in a else np.zeros(0)
        z = qp(a["H"], a["q0"] + a["Fq"] @ phi, self.G, h, self.E, b)
        d = a["d"] + a["Fd"] @ phi if "Fd" in a else a["d"]
        return np.clip(a["C"] @ z + d, a["lo"], a["hi"])

    def init(self, meas):  # the first measurement: the plant state (no estimator) or y₀
        a, e = self.a, self.meta["estimator"]
        if e["kind"] == "luenberger":
            self.s = a["est_K0"] @ (meas - a["est_y_op"])
        elif e["kind"] == "history":
            self.s = [np.tile(a["est_u_init"], (e["T_ini"], 1)), np.tile(meas, (e["T_ini"], 1))]

    def step(self, meas):  # u_t from the measurement at t, then the estimator update
        a, kind = self.a, self.meta["estimator"]["kind"]
        if kind == "none":
            return self(meas)
        if kind == "luenberger":
            u = self(self.s)
            innov = meas - a["est_y_op"] - a["est_C"] @ self.s
            self.s = a["est_A"] @ self.s + a["est_B"] @ (u - a["est_u_op"]) + a["est_L"] @ innov
            return u
        self.s[1] = np.vstack([self.s[1][1:], meas])
        u = self(np.concatenate([self.s[0].ravel(), self.s[1].ravel()]))
        self.s[0] = np.vstack([self.s[0][1:], u])
        return u


if __name__ == "__main__":
    print(Policy(sys.argv[1])([float(v) for v in sys.argv[2:]]))
