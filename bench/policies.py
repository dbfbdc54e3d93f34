"""Benchmark of policy evaluation (build → solve_qp → readout) per structure (run by hand).

    PYTHONPATH=. python bench/policies.py [--batches 128 1000] [--reps 5]

Representative sizes: projection / mlp 4 states → 64 hidden → 1 input; mpc 6 states, 3 inputs,
N = 20, input bounds and soft state bounds on 2 states (learned Q, R, P); linear_gain 6 × 3;
deepc on a 3-state 2-input LTI, T_ini = 3, N = 10, 150 samples, input bounds; cvxpy the
one-step test problem of tests/assets. Medians of forward and forward+backward (a scalar loss of
the actions, gradients w.r.t. θ), float64, fresh observations without warm start, plus the
median build() time alone and the QP sizes.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "policies"))
from policy_helpers import LinPlant, random_lti  # noqa: E402

from e2eqp_cli.config import schema as S  # noqa: E402
from e2eqp_cli.policies import make_policy  # noqa: E402

f64 = torch.float64


def policies():
    cart = LinPlant(np.eye(4), np.ones((4, 1)), state_names=["p", "p_dot", "theta", "theta_dot"])
    feats = ["p", "p_dot", "sin(theta)", "cos(theta)", "theta_dot"]
    six = random_lti(6, 3, seed=0)
    three = random_lti(3, 2, seed=5)
    yield "projection (h=64)", make_policy(S.ProjectionPolicy(structure="projection", hidden=64, features=feats), cart), 4
    yield "mlp (h=64)", make_policy(S.MLPPolicy(structure="mlp", hidden=64, features=feats), cart), 4
    bounds = {"lo": [-0.5] * 3, "hi": [0.5] * 3}
    sb = {"states": ["x0", "x1"], "lo": [-1.0, -1.0], "hi": [1.0, 1.0]}
    yield "mpc 6x3 N=20 (bounds)", make_policy(
        S.MPCPolicy(structure="mpc", horizon=20, input_bounds=bounds, state_bounds=sb), six), 6
    yield "mpc 6x3 N=20 (bounds, learned A,B)", make_policy(
        S.MPCPolicy(structure="mpc", horizon=20, input_bounds=bounds, state_bounds=sb,
                    model={"learn": ["A", "B"]}), six), 6
    yield "linear_gain 6x3", make_policy(S.LinearGainPolicy(structure="linear_gain", K=np.ones((3, 6)).tolist()), six), 6
    yield "deepc 3x2 T_ini=3 N=10", make_policy(
        S.DeePCPolicy(structure="deepc", T_ini=3, horizon=10, data={"length": 150},
                      input_bounds={"lo": [-0.3, -0.3], "hi": [0.3, 0.3]}), three, obs_kind="history"), 15
    yield "cvxpy one_step", make_policy(
        S.CvxpyPolicy(structure="cvxpy", problem="qp_problems.py:one_step", theta=["Fq", "fr"], observation=["x"]),
        LinPlant(np.eye(3), np.zeros((3, 2))), base_dir=ROOT / "tests" / "assets"), 3


def timed(fn, reps):
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", type=int, nargs="+", default=[128, 1000])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (1 on a loaded machine)")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, float64, median of {a.reps}")
    print(f"{'structure':38s} {'sizes (n, m, p)':16s} {'M':>5s} {'build ms':>9s} {'fwd ms':>9s} {'fwd+bwd ms':>11s} {'iters':>6s}")
    for name, pol, _ in policies():
        n_obs = pol.n_obs
        for M in a.batches:
            obs = 0.5 * torch.randn(M, n_obs, dtype=f64)
            size = "-"
            if hasattr(pol, "build") and pol.structure not in ("mlp",):
                d = pol.build(obs)
                size = f"({d.q.shape[1]}, {0 if d.G is None else d.G.shape[-2]}, {0 if d.E is None else d.E.shape[-2]})"
                tb = timed(lambda pol=pol, obs=obs: pol.build(obs), a.reps) * 1e3
            else:
                tb = float("nan")
            out = {}

            def fwd(pol=pol, obs=obs, out=out):
                with torch.no_grad():
                    out["u"], out["info"] = pol(obs)

            def fwd_bwd(pol=pol, obs=obs):
                u, _ = pol(obs)
                ps = list(pol.learnable().values())
                if ps:
                    torch.autograd.grad(u.square().sum(), ps)

            fwd()
            tf = timed(fwd, a.reps) * 1e3
            tfb = timed(fwd_bwd, a.reps) * 1e3
            info = out["info"]
            it = f"{float(info.iterations.double().mean()):.1f}" if info is not None else "-"
            print(f"{name:38s} {size:16s} {M:5d} {tb:9.2f} {tf:9.2f} {tfb:11.2f} {it:>6s}", flush=True)


if __name__ == "__main__":
    main()
