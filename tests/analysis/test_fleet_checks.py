"""Fleet health in `e2eqp eval`: diverging rollouts are counted (and warned about), saturation
of a bounded linear gain is measured."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from e2eqp_cli.baselines import double_integrator
from e2eqp_cli.cli import app
from e2eqp_cli.compare import diverged, read_per_vehicle, saturated_fraction

ROOT = Path(__file__).resolve().parents[2]
runner = CliRunner(mix_stderr=False) if "mix_stderr" in CliRunner.__init__.__code__.co_varnames else CliRunner()


def test_diverged_rollouts_are_the_unstable_plants(tmp_path):
    spec = ROOT / "tests" / "assets" / "di_gain_family.yaml"
    res = runner.invoke(app, ["eval", str(spec), "--out", str(tmp_path), "--untrained"])
    assert res.exit_code == 0, res.output
    out = res.output + (res.stderr if hasattr(res, "stderr") and res.stderr_bytes is not None else "")
    from e2eqp_cli.runs import RunDir

    ev_path = RunDir(tmp_path / "di_gain_family").eval_json
    ev = json.loads(ev_path.read_text())
    v = read_per_vehicle(ev_path.with_suffix(".csv"))
    K = np.array([[20.0, 14.0]])
    rho = np.array([np.abs(np.linalg.eigvals(double_integrator(b, 0.0, 0.1)[0] - double_integrator(b, 0.0, 0.1)[1] @ K)).max()
                    for b in v["p.input_gain"]])
    # every clearly unstable closed loop (ρ > 1.05: growth > 1e6 in 300 steps) is flagged, no stable one is
    assert np.all(v["diverged"][rho > 1.05] == 1.0)
    assert np.all(v["diverged"][rho < 1.0] == 0.0)
    assert ev["diverged_rollouts"] == int(v["diverged"].sum()) > 0
    assert f"{ev['diverged_rollouts']} of 200 rollouts diverged" in out


def test_divergence_scale_for_rollouts_that_start_at_the_reference():
    T, B = 50, 4
    x = np.zeros((T + 1, B, 2))
    x[:, :, 0] = np.sin(np.arange(T + 1))[:, None] * 0.1  # bounded, disturbance-driven
    x[:, 3, 0] = 1.3 ** np.arange(T + 1) * 1e-3  # grows 1e5-fold
    assert diverged(x).tolist() == [False, False, False, True]
    x[5, 1, 1] = np.nan
    assert diverged(x).tolist() == [False, True, False, True]


def test_saturated_fraction():
    u = np.array([[[2.0], [0.0]], [[1.0], [-2.0]], [[-2.0], [0.5]], [[0.0], [0.0]]])  # (T=4, B=2, nu=1)
    np.testing.assert_allclose(saturated_fraction(u, np.array([-2.0]), np.array([2.0])), [0.5, 0.25])


def test_saturated_lqr_baseline_obeys_the_actuator_limit(tmp_path):
    from e2eqp_cli.evaluate import run_evaluation

    spec = ROOT / "specs" / "msd_lqr_saturated.yaml"
    sat = run_evaluation(spec, tmp_path / "a", untrained=True, fleet=50, overrides=["log.rollouts=0"])
    free = run_evaluation(spec, tmp_path / "b", untrained=True, fleet=50, overrides=["log.rollouts=0", "policy.input_bounds=null"])
    assert sat.summary["experiment"]["constraints_held_fraction"] == 1.0
    assert sat.summary["metrics"]["saturated_fraction"]["max"] > 0  # the limit is reached: saturation is reported
    assert free.summary["metrics"]["input_bound_violation"]["max"] > 1.0  # unbounded LQR exceeds 2 N
    # both the MPC and the LQR see the same seeded fleet
    mpc = run_evaluation(ROOT / "specs" / "msd_mpc_bounded.yaml", tmp_path / "c", untrained=True, fleet=50,
                         overrides=["log.rollouts=0"])
    assert np.array_equal(read_per_vehicle(Path(mpc.path).with_suffix(".csv"))["x0.position"],
                          read_per_vehicle(Path(sat.path).with_suffix(".csv"))["x0.position"])
