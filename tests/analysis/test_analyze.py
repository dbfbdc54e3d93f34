"""`e2eqp analyze`: the linear law read off a policy, closed-loop norms against independent
references (the Riccati recursion of the MPC's own weights, brute-force impulse response and
frequency grids), the family worst case against the robust experiment's DI-specific code."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.signal
from typer.testing import CliRunner

from e2eqp_cli import baselines
from e2eqp_cli.analyze import (
    family_worst_hinf,
    gain_numbers,
    linear_analysis,
    readable_parameters,
)
from e2eqp_cli.assemble import build_experiment
from e2eqp_cli.cli import app
from e2eqp_cli.config import load_spec

ROOT = Path(__file__).resolve().parents[2]
SPECS = ROOT / "specs"
ASSETS = ROOT / "tests" / "assets"
runner = CliRunner()


def _exp(path, overrides=()):
    return build_experiment(load_spec(path, list(overrides)))


def test_unconstrained_mpc_gain_is_the_riccati_recursion_of_its_weights():
    exp = _exp(SPECS / "di_h2.yaml", ["policy.cost.Q=[2.0, 0.5]", "policy.cost.R=0.3", "policy.cost.P=[4.0, 1.5]"])
    lin = linear_analysis(exp)
    assert lin["applicable"]
    A, B, Bw = baselines.double_integrator(1.0, 0.0, 0.1)
    K_ref = baselines.finite_horizon_gain(A, B, np.diag([2.0, 0.5]), np.array([[0.3]]), np.diag([4.0, 1.5]), 10)
    K = np.asarray(lin["controllers"]["learned"]["K"])
    np.testing.assert_allclose(K, K_ref, rtol=1e-7, atol=1e-9)
    assert lin["linear_law"]["radius"] == 10.0  # no bounds: the law is global


def _impulse_h2(K, A, B, Bw, Qe, Re, n=4000):
    """H2 norm as the energy of the closed loop's impulse response (scipy.signal)."""
    Acl = A - B @ K
    C = np.vstack([np.sqrt(np.diag(Qe)) * np.eye(len(A)), -np.sqrt(Re) @ K])
    _, (h,) = scipy.signal.dimpulse((Acl, Bw, C, np.zeros((C.shape[0], 1)), 1.0), n=n)
    return math.sqrt((h**2).sum())


def test_norms_match_brute_force_references():
    A, B, Bw = baselines.double_integrator(1.0, 0.0, 0.1)
    Qe, Re = np.diag([1.0, 2.0]), np.array([[0.5]])
    K = np.array([[1.2, 2.3]])
    g = gain_numbers(K, A, B, Bw, Qe, Re)
    assert g["h2_norm"] == pytest.approx(_impulse_h2(K, A, B, Bw, Qe, Re), rel=1e-6)
    om = np.linspace(0, np.pi, 200001)
    Acl = A - B @ K
    C = np.vstack([np.sqrt(Qe), -np.sqrt(Re) @ K])
    z = np.exp(1j * om)
    G = np.stack([C @ np.linalg.solve(zi * np.eye(2) - Acl, Bw) for zi in z[::50]])
    assert g["hinf_norm"] == pytest.approx(np.abs(G).reshape(len(G), -1).__pow__(2).sum(1).max() ** 0.5, rel=1e-4)
    assert g["spectral_radius"] == pytest.approx(np.abs(np.linalg.eigvals(Acl)).max())


def test_learned_vs_baselines_on_the_h2_spec_at_the_lqr_weights():
    # MPC with Q = Q_e, R = R_e and P = the DARE solution is exactly the LQR law
    exp = _exp(SPECS / "di_h2.yaml", ["policy.cost.P=dare"])
    lin = linear_analysis(exp)
    c = lin["controllers"]
    np.testing.assert_allclose(c["learned"]["K"], c["H2"]["K"], rtol=1e-7)
    assert c["learned"]["h2_norm"] == pytest.approx(c["H2"]["h2_norm"], rel=1e-9)
    assert c["Hinf"]["hinf_norm"] == pytest.approx(c["Hinf"]["gamma_min"], rel=1e-6)
    assert c["H2"]["h2_vs_optimum"] == 0.0


def test_bounded_mpc_reports_the_region_where_the_law_holds():
    # |u| <= 1 in the spec; with these weights K ≈ [1.60, 3.12]
    exp = _exp(ASSETS / "di_mpc.yaml", ["policy.cost.Q=[1.0, 1.0]", "policy.cost.R=0.1", "policy.cost.P=[1.0, 1.0]"])
    lin = linear_analysis(exp)
    assert lin["applicable"]
    A, B, _ = baselines.double_integrator(1.0, 0.0, 0.1)
    K_ref = baselines.finite_horizon_gain(A, B, np.eye(2), np.array([[0.1]]), np.eye(2), 10)
    np.testing.assert_allclose(lin["controllers"]["learned"]["K"], K_ref, rtol=1e-5)
    law = lin["linear_law"]
    # the bound |u| = 1 is first reached at ‖δx‖∞ = 1/Σ|K_i| ≈ 0.21: the law holds at 0.1, not at 1
    r_active = 1.0 / np.abs(K_ref).sum()
    assert 0.1 < r_active < 1.0
    assert law["radius"] == 0.1
    assert law["relative_error"][law["scales"].index(1.0)] > 1e-2
    # a quadratic loss with R = 0.01: the baselines use Q, R
    assert "quadratic" in lin["weights_note"]


def test_linear_gain_policy_reads_back_its_gain():
    exp = _exp(ASSETS / "di_mpc.yaml", ["policy={structure: linear_gain, K: [[0.7, 1.9]]}"])
    lin = linear_analysis(exp)
    np.testing.assert_allclose(lin["controllers"]["learned"]["K"], [[0.7, 1.9]], rtol=1e-12)


def test_family_worst_case_matches_the_robust_experiment():
    from e2eqp_cli.experiments import robust

    ls = load_spec(ASSETS / "di_lmi_gain.yaml")
    exp = build_experiment(ls)
    K = np.array([[3.2, 9.9]])
    Qe, Re = np.eye(2), np.eye(1)
    _, _, Bw = baselines.double_integrator()
    wc, grid = family_worst_hinf({"k": K}, exp.plant, np.zeros(2), np.zeros(1), ls.spec.plant.randomize, Bw, Qe, Re, n=15)
    ref = robust.family_worst_hinf(K, (0.7, 1.3), (0.0, 0.5), 0.1, Qe, Re, n=15)
    assert grid["points"] == 15 * 15
    assert wc["k"]["value"] == pytest.approx(ref["value"], rel=1e-9)
    assert wc["k"]["params"] == pytest.approx({"input_gain": ref["b"], "damping": ref["c"]})
    lin = linear_analysis(exp, family_points=9)
    c = lin["controllers"]
    # the policy *is* the LMI gain: same gain, the LMI certificate bounds its true worst case
    np.testing.assert_allclose(c["learned"]["K"], c["LMI"]["K"], rtol=1e-9)
    assert c["LMI"]["worst_case_hinf"]["value"] <= c["LMI"]["gamma_cert"] * (1 + 1e-6)


def test_nonlinear_plant_is_refused_with_a_reason():
    exp = _exp(SPECS / "cartpole_projection.yaml")
    lin = linear_analysis(exp)
    assert not lin["applicable"] and "not linear" in lin["reason"]


def test_readable_parameters_are_the_weights_not_their_logs():
    exp = _exp(SPECS / "di_h2.yaml", ["policy.cost.Q=[2.0, 0.5]", "policy.cost.R=0.3"])
    with __import__("torch").no_grad():
        exp.policy.Qw.log_diag.add_(math.log(3.0))  # as if training had moved it
    rp = readable_parameters(exp)
    assert rp["policy.Q"]["diag"] == pytest.approx([6.0, 1.5])
    assert rp["policy.R"]["diag"] == pytest.approx([0.3])
    assert rp["policy.Q"]["learned"] and not rp["policy.A"]["learned"]


def test_readable_parameters_of_deepc_lambdas():
    ls = load_spec(SPECS / "deepc_double_integrator.yaml")
    exp = build_experiment(ls)
    rp = readable_parameters(exp)
    assert rp["policy.lambda_g"]["value"] == pytest.approx(ls.spec.policy.lambda_g)


def test_cli_analyze_writes_analysis_json(tmp_path):
    out = str(tmp_path / "runs")
    res = runner.invoke(app, ["train", str(SPECS / "di_h2.yaml"), "--out", out, "-q", "--set", "train.iterations=1",
                              "--set", "objective.horizon=40", "--set", "objective.loss.discard=10",
                              "--set", "disturbance.n_frequencies=4"])
    assert res.exit_code == 0, res.output
    run = next((tmp_path / "runs" / "di_h2").iterdir())
    res = runner.invoke(app, ["analyze", str(run)], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    assert "K_H2 (LQR)" in res.output and "‖T‖₂" in res.output
    rep = json.loads((run / "analysis.json").read_text())
    assert rep["linear"]["controllers"]["H2"]["h2_norm"] == pytest.approx(0.434769, rel=1e-5)
    # the spec as the target: its newest run
    res = runner.invoke(app, ["analyze", str(SPECS / "di_h2.yaml"), "--out", out])
    assert res.exit_code == 0, res.output


def test_cli_analyze_bad_target(tmp_path):
    res = runner.invoke(app, ["analyze", str(tmp_path / "nope")])
    assert res.exit_code == 2 and "no such run directory" in res.output
    res = runner.invoke(app, ["analyze", str(SPECS / "di_h2.yaml"), "--out", str(tmp_path)])
    assert res.exit_code == 2 and "train it first" in res.output
