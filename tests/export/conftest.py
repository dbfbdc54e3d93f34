"""Tiny trained runs of every structure (a few iterations, small fleets, short horizons), made
once per test session; the export tests read them back from their run directories."""

from __future__ import annotations

from pathlib import Path

import pytest

from e2eqp_cli.config import load_spec
from e2eqp_cli.train import run_training

ROOT = Path(__file__).resolve().parents[2]
SPECS, ASSETS = ROOT / "specs", ROOT / "tests" / "assets"

SHORT = ["log.rollouts=0", "eval.fleet=4"]
CVXPY_SPEC = """name: di_cvxpy
seed: 0
plant: {{kind: double_integrator, params: {{dt: 0.1}}}}
initial_state:
  states: {{position: {{uniform: [-2, 2]}}, velocity: {{uniform: [-1, 1]}}}}
policy:
  structure: cvxpy
  problem: {problem}:box_lookahead
  theta: [Fq, fr]
  observation: [x]
objective: {{horizon: 20, loss: {{kind: quadratic, Q: [1.0, 0.1], R: 0.01}}}}
train: {{iterations: 2, rollouts: 4, lr: 0.05}}
eval: {{fleet: 4, horizon: 30}}
log: {{rollouts: 0}}
"""
CVXPY_PROBLEM = '''import cvxpy as cp
import numpy as np

A = np.array([[1.0, 0.1], [0.0, 1.0]])
B = np.array([[0.005], [0.1]])


def box_lookahead():
    """Two-step lookahead with |u| <= 1 and a coupling u0 + u1 <= 0.8 (equalities: the dynamics)."""
    x = cp.Parameter(2, name="x")
    Fq = cp.Parameter((2, 2), name="Fq", value=np.diag([3.0, 1.0]))
    fr = cp.Parameter(2, name="fr", value=np.array([0.2, 0.2]))
    u0, u1 = cp.Variable(1, name="u0"), cp.Variable(1, name="u1")
    x1, x2 = cp.Variable(2, name="x1"), cp.Variable(2, name="x2")
    cost = cp.sum_squares(Fq @ x1) + cp.sum_squares(Fq @ x2) + cp.sum_squares(cp.multiply(fr[:1], u0))
    cost = cost + cp.sum_squares(cp.multiply(fr[1:], u1))
    cons = [x1 == A @ x + B @ u0, x2 == A @ x1 + B @ u1, u0 <= 1, u0 >= -1, u1 <= 1, u1 >= -1, u0 + u1 <= 0.8]
    return cp.Problem(cp.Minimize(cost), cons), {"x": x, "Fq": Fq, "fr": fr}, u0
'''

RUNS = {
    # MPC + learned Luenberger observer (offset-free, input bounds)
    "quadrotor": (SPECS / "quadrotor_learned.yaml", ["train.iterations=1", "train.rollouts=2", "objective.horizon=15",
                                                     "policy.horizon=5", "eval.horizon=40"]),
    # MPC with thrust/gimbal bounds on the lander
    "lander": (SPECS / "lander_dr.yaml", ["train.iterations=1", "train.plants=2", "train.rollouts=1",
                                          "objective.horizon=15", "policy.horizon=4", "eval.horizon=60"]),
    # projection QP with sin/cos features and clipped output
    "projection": (SPECS / "cartpole_projection.yaml", ["train.iterations=2", "train.rollouts=8", "train.curriculum=null",
                                                        "objective.horizon=10", "policy.hidden=8", "eval.horizon=60"]),
    "mlp": (SPECS / "cartpole_relu.yaml", ["train.iterations=2", "train.rollouts=8", "train.curriculum=null",
                                           "objective.horizon=10", "policy.hidden=8", "eval.horizon=60"]),
    # DeePC (history estimator, equality constraints) with input bounds
    "deepc": (SPECS / "deepc_double_integrator.yaml", ["train.iterations=1", "train.rollouts=4", "objective.horizon=15",
                                                       "policy.input_bounds={lo: [-0.6], hi: [0.6]}", "eval.horizon=40"]),
    "linear_gain": (ASSETS / "di_lmi_gain.yaml", ["train.iterations=1", "train.rollouts=4", "objective.horizon=10"]),
}


@pytest.fixture(scope="session")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("export_runs")
    cache: dict[str, Path] = {}

    def get(name: str) -> Path:
        if name not in cache:
            if name == "cvxpy":
                (root / "box_problem.py").write_text(CVXPY_PROBLEM)
                (root / "di_cvxpy.yaml").write_text(CVXPY_SPEC.format(problem=(root / "box_problem.py").as_posix()))
                spec, over = root / "di_cvxpy.yaml", []
            else:
                spec, over = RUNS[name]
            res = run_training(load_spec(spec, [*over, *SHORT]), root / "runs")
            cache[name] = res.run_dir
        return cache[name]

    return get
